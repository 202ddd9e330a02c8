//! The zenoh side of a server: its liveliness token, its one queryable (whose callback routes each
//! query to an instance's worker, or to the server-ops thread for info, status and make), and the
//! reaper thread that closes instances that are idle or whose client went away.

use crate::host::{Host, HostLimits, Job, ReplyFn};
use fowm_client::SessionOptions;
use fowm_proto::{
    decode, encode, Error, ErrorCode, Keys, MakeReply, MakeRequest, Route, ServerInfo, ServerOp,
    ServerStatus, MAX_REQUEST_BYTES, PROTOCOL_VERSION,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::query::Query;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// What a server needs to start.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub session: SessionOptions,
    pub namespace: String,
    /// The server's name in the namespace (a single key chunk).
    pub name: String,
    pub limits: HostLimits,
}

/// A running server; [`Server::shutdown`] (or drop) stops it.
pub struct Server {
    name: String,
    keys: Keys,
    host: Arc<Host>,
    stop: Arc<AtomicBool>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    queryable: Option<zenoh::query::Queryable<()>>,
    threads: Vec<JoinHandle<()>>,
    session: zenoh::Session,
}

/// Queries answered, and how many with an error.
#[derive(Default)]
struct QueryCounters {
    requests: AtomicU64,
    errors: AtomicU64,
}

/// A query for the server itself (info, status, make), served on the server-ops thread so that a
/// slow `make` never holds up env queries.
struct ServerJob {
    op: ServerOp,
    body: Vec<u8>,
    reply: Replier,
}

impl Server {
    /// Opens the session, declares the queryable and the liveliness token, and starts serving.
    ///
    /// Queries are routed in zenoh's callback: env operations go straight to their instance's
    /// worker (one thread hop, as a raw queryable has), server operations to the server-ops thread.
    pub fn start(config: &ServerConfig) -> Result<Self, Error> {
        let keys = Keys::new(&config.namespace)?;
        if !fowm_proto::keys::is_plain_chunk(&config.name) {
            return Err(Error::bad_request(format!(
                "server name {:?} must be a non-empty key chunk without '/', '*', '$', '#' or '?'",
                config.name
            )));
        }
        if config.limits.max_envs == 0 {
            return Err(Error::bad_request("max_envs must be at least 1"));
        }
        let session = config.session.open()?;
        let zenoh_err = |what: &str, e: zenoh::Error| {
            Error::internal(format!("cannot declare the {what}: {e}"))
        };
        let host = Arc::new(Host::new(config.limits));
        let stop = Arc::new(AtomicBool::new(false));
        let spawn = |name: &str, body: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(name.into())
                .spawn(body)
                .map_err(|e| Error::internal(format!("cannot start the {name} thread: {e}")))
        };
        let (server_ops, server_queue) = mpsc::channel::<ServerJob>();
        let router = Arc::new(Router {
            keys: keys.clone(),
            name: config.name.clone(),
            host: host.clone(),
            started: Instant::now(),
            counters: Arc::default(),
            server_ops,
        });
        let server_thread = {
            let (router, stop) = (router.clone(), stop.clone());
            spawn(
                "server-ops",
                Box::new(move || {
                    let serve = |job: ServerJob| {
                        let result = router.serve(job.op, &job.body);
                        job.reply.send(result);
                    };
                    while !stop.load(Ordering::Relaxed) {
                        if let Ok(job) = server_queue.recv_timeout(Duration::from_millis(100)) {
                            serve(job);
                        }
                    }
                    // Shutting down: the queryable is gone; answer what already came.
                    server_queue.try_iter().for_each(serve);
                }),
            )?
        };
        let queryable = {
            let router = router.clone();
            session
                .declare_queryable(keys.server_prefix_all(&config.name))
                .callback(move |query| router.route(query))
                .wait()
                .map_err(|e| zenoh_err("queryable", e))?
        };
        let clients = session
            .liveliness()
            .declare_subscriber(keys.client_any())
            .wait()
            .map_err(|e| zenoh_err("client liveliness subscriber", e))?;
        let token = session
            .liveliness()
            .declare_token(keys.alive(&config.name))
            .wait()
            .map_err(|e| zenoh_err("liveliness token", e))?;
        let reaper = {
            let (keys, host, stop) = (keys.clone(), host.clone(), stop.clone());
            spawn(
                "reaper",
                Box::new(move || {
                    while !stop.load(Ordering::Relaxed) {
                        while let Ok(Some(sample)) =
                            clients.recv_timeout(Duration::from_millis(200))
                        {
                            if sample.kind() == SampleKind::Delete {
                                if let Some(client) = keys.client_of_key(sample.key_expr().as_str())
                                {
                                    host.reap_owner(client);
                                }
                            }
                        }
                        host.reap_idle();
                    }
                }),
            )?
        };
        tracing::info!(
            server = config.name,
            namespace = config.namespace,
            "serving ({})",
            config.session
        );
        Ok(Self {
            name: config.name.clone(),
            keys,
            host,
            stop,
            token: Some(token),
            queryable: Some(queryable),
            threads: vec![server_thread, reaper],
            session,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The hosted instances.
    pub fn host(&self) -> &Host {
        &self.host
    }

    /// Leaves the network's server list, stops taking queries, answers every query already
    /// received, closes every instance, then the session.
    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        let Some(queryable) = self.queryable.take() else { return };
        drop(self.token.take());
        if let Err(e) = queryable.undeclare().wait() {
            tracing::warn!("undeclaring the queryable: {e}");
        }
        self.stop.store(true, Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        self.host.shutdown();
        let _ = self.session.close().wait();
        tracing::info!(server = self.name, "stopped");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop_now();
    }
}

/// Routes queries under the server's prefix.
struct Router {
    keys: Keys,
    name: String,
    host: Arc<Host>,
    started: Instant,
    counters: Arc<QueryCounters>,
    server_ops: mpsc::Sender<ServerJob>,
}

impl Router {
    fn route(&self, query: Query) {
        let reply = self.replier(query);
        let body = reply.query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let route = self.keys.route(&self.name, reply.query.key_expr().as_str());
        if body.len() > MAX_REQUEST_BYTES {
            return reply.send(Err(Error::new(
                ErrorCode::TooLarge,
                format!("the request body has {} bytes, more than the {MAX_REQUEST_BYTES} this server accepts", body.len()),
            )));
        }
        match route {
            Ok(Route::Server(ServerOp::Batch)) => self.host.dispatch_batch(&body, reply.boxed()),
            Ok(Route::Server(op)) => {
                if let Err(mpsc::SendError(job)) =
                    self.server_ops.send(ServerJob { op, body, reply })
                {
                    job.reply.send(Err(Error::internal("the server is shutting down")));
                }
            }
            Ok(Route::Env(id, op)) => {
                self.host.dispatch(id, Job { op, body, reply: reply.boxed() })
            }
            Err(e) => reply.send(Err(e)),
        }
    }

    fn replier(&self, query: Query) -> Replier {
        Replier { query, counters: self.counters.clone() }
    }

    fn serve(&self, op: ServerOp, body: &[u8]) -> Result<Vec<u8>, Error> {
        match op {
            ServerOp::Info => {
                decode::<fowm_proto::Empty>(body, "info request")?;
                Ok(encode(&ServerInfo {
                    server: self.name.clone(),
                    version: PROTOCOL_VERSION.to_owned(),
                    tasks: fowm_envs::task_ids().into_iter().map(str::to_owned).collect(),
                }))
            }
            ServerOp::Status => {
                decode::<fowm_proto::Empty>(body, "status request")?;
                let limits = self.host.limits();
                Ok(encode(&ServerStatus {
                    server: self.name.clone(),
                    version: PROTOCOL_VERSION.to_owned(),
                    uptime_s: self.started.elapsed().as_secs_f64(),
                    requests: self.counters.requests.load(Ordering::Relaxed),
                    errors: self.counters.errors.load(Ordering::Relaxed),
                    steps: self.host.total_steps(),
                    reaped: self.host.total_reaped(),
                    max_envs: limits.max_envs as u64,
                    idle_timeout_s: limits.idle_timeout.map_or(0.0, |t| t.as_secs_f64()),
                    envs: self.host.status(),
                }))
            }
            ServerOp::Make => {
                let request: MakeRequest = decode(body, "make request")?;
                if let Some(owner) = &request.owner {
                    if !fowm_proto::keys::is_plain_chunk(owner) {
                        return Err(Error::bad_request(format!(
                            "owner {owner:?} must be a plain key chunk"
                        )));
                    }
                }
                let (env_id, spec) =
                    self.host.make(&request.task, &request.options, request.owner.as_deref())?;
                Ok(encode(&MakeReply { env_id, spec }))
            }
            ServerOp::Batch => unreachable!("batches go to the host"),
        }
    }
}

/// Answers one query, once: a reply body, or an error reply with the error's code and message.
struct Replier {
    query: Query,
    counters: Arc<QueryCounters>,
}

impl Replier {
    fn send(self, result: Result<Vec<u8>, Error>) {
        self.counters.requests.fetch_add(1, Ordering::Relaxed);
        let query = &self.query;
        let sent = match result {
            Ok(body) => query.reply(query.key_expr().clone(), body).wait(),
            Err(error) => {
                self.counters.errors.fetch_add(1, Ordering::Relaxed);
                query.reply_err(encode(&error)).wait()
            }
        };
        if let Err(e) = sent {
            tracing::warn!(key = query.key_expr().as_str(), "reply failed: {e}");
        }
    }

    fn boxed(self) -> ReplyFn {
        Box::new(move |result| self.send(result))
    }
}
