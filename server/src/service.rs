//! The zenoh side of a server: its liveliness token (which names its session id, the only replier
//! clients accept), its one complete queryable (whose callback routes each query to an instance's
//! worker, or to the server-ops thread for info, status and make), and the reaper thread that
//! closes instances that are idle or whose client is gone.
//!
//! Env operations, `batch` and `make` need a [`Caller`] in their zenoh attachment: the client's
//! key, or its public key and signature (fowm_proto::signing), which own the envs it makes, and
//! its timeout, after which queued work for it is dropped. `status` without one lists no envs;
//! `info` needs none. The server seals every reply to a signed request with its identity key,
//! and refuses a signed `make` or `label` whose number is stale or not above that signer's last.

use crate::host::{Host, HostLimits, Job, ReplyFn, Requester};
use fowm_client::freshness::Freshness;
use fowm_client::signing::identity_of;
use fowm_client::{SessionOptions, SigningKey};
use fowm_proto::MAX_MAKES_IN_FLIGHT;
use fowm_proto::{
    decode, encode, Caller, Error, ErrorCode, Identity, Keys, MakeReply, MakeRequest, PublicKey,
    Route, ServerInfo, ServerOp, ServerStatus, Signature, MAX_REQUEST_BYTES, PROTOCOL_VERSION,
};
use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::query::Query;
use zenoh::Wait;

/// What a server needs to start.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub session: SessionOptions,
    pub namespace: String,
    /// The server's name in the namespace (a single key chunk).
    pub name: String,
    pub limits: HostLimits,
    /// Who sees every client's envs in `status` and sets operator labels: a secret key, or
    /// (signed, nothing secret on the wire) a public key.
    pub admin: Option<Identity>,
    /// The key that seals this server's replies to signed requests (clients pin its public
    /// key); none: a new one for this run.
    pub identity: Option<SigningKey>,
    /// How long shutdown waits for running env work before it leaves it.
    pub shutdown_deadline: Duration,
}

impl ServerConfig {
    /// A server named `name` in `namespace` with the default limits.
    pub fn new(session: SessionOptions, namespace: &str, name: &str) -> Self {
        Self {
            session,
            namespace: namespace.to_owned(),
            name: name.to_owned(),
            limits: HostLimits::default(),
            admin: None,
            identity: None,
            shutdown_deadline: Duration::from_secs(10),
        }
    }

    /// The session options with the server's zenoh limits: the largest message it receives
    /// (requests are small) and the sessions it accepts.
    fn session(&self) -> SessionOptions {
        let mut session = self.session.clone();
        let received = fowm_client::REQUESTS_ONLY_RX_BYTES;
        session.settings.extend([
            ("transport/link/rx/max_message_size".to_owned(), received.to_string()),
            ("transport/unicast/max_sessions".to_owned(), self.limits.max_sessions.to_string()),
        ]);
        session.settings.extend(fowm_client::listener_settings());
        session
    }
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
    shutdown_deadline: Duration,
    identity: PublicKey,
}

/// Queries answered, and how many with an error.
#[derive(Default)]
struct QueryCounters {
    requests: AtomicU64,
    errors: AtomicU64,
}

/// A query for the server itself (info, status, make), served on the server-ops thread so that it
/// never holds up env queries; a `make` is passed on to a thread of its own, so that a slow one
/// holds up neither `info` nor `status`.
struct ServerJob {
    op: ServerOp,
    body: Vec<u8>,
    caller: Option<Verified>,
    reply: Replier,
}

/// A request's caller, the identity its key or signature proves, and whose quotas it uses.
#[derive(Clone)]
struct Verified {
    caller: Caller,
    requester: Requester,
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
        config.limits.validate()?;
        let session = config.session().open()?;
        let name_check = Duration::from_secs(1);
        if let Some(holder) =
            fowm_client::name_holder(&session, &keys.alive_of(&config.name), name_check)?
        {
            return Err(Error::bad_request(format!(
                "a server named {:?} already serves namespace {:?} (zenoh session {holder}): give \
                 this one another --name, or stop that one (a server that has just died keeps its \
                 name until its zenoh lease ends, about 10 s)",
                config.name, config.namespace
            )));
        }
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
            admin: config.admin,
            identity: config.identity.clone().unwrap_or_else(SigningKey::generate),
            freshness: Freshness::default(),
            max_reply_bytes: config.limits.max_message_bytes,
        });
        let server_thread = {
            let (router, stop) = (router.clone(), stop.clone());
            spawn(
                "server-ops",
                Box::new(move || {
                    let makes = Arc::new(AtomicUsize::new(0));
                    let serve = |job: ServerJob| {
                        if job.op == ServerOp::Make {
                            return make_on_a_thread_of_its_own(&router, &makes, job);
                        }
                        let result = router.serve(job.op, &job.body, job.caller.as_ref());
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
                .complete(true)
                .callback(move |query| router.route(query))
                .wait()
                .map_err(|e| zenoh_err("queryable", e))?
        };
        let token = session
            .liveliness()
            .declare_token(keys.alive(&config.name, &session.zid().to_string()))
            .wait()
            .map_err(|e| zenoh_err("liveliness token", e))?;
        let reaper = {
            let (session, keys, host, stop) =
                (session.clone(), keys.clone(), host.clone(), stop.clone());
            let every = (config.limits.reap_grace / 4)
                .clamp(Duration::from_millis(50), Duration::from_secs(1));
            spawn("reaper", Box::new(move || reap_until(&stop, &session, &keys, &host, every)))?
        };
        tracing::info!(
            server = config.name,
            namespace = config.namespace,
            identity = %router.identity.public(),
            "serving ({})",
            config.session
        );
        Ok(Self {
            identity: router.identity.public(),
            name: config.name.clone(),
            keys,
            host,
            stop,
            token: Some(token),
            queryable: Some(queryable),
            threads: vec![server_thread, reaper],
            session,
            shutdown_deadline: config.shutdown_deadline,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The public key that seals this server's replies (what clients pin).
    pub fn identity(&self) -> PublicKey {
        self.identity
    }

    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The hosted instances.
    pub fn host(&self) -> &Host {
        &self.host
    }

    /// Leaves the network's server list, stops taking queries, answers every query already
    /// received, closes every instance (waiting for running env work up to the shutdown
    /// deadline), then the session.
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
        self.host.shutdown(self.shutdown_deadline);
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
    admin: Option<Identity>,
    identity: SigningKey,
    /// Signed `make`s and `label`s seen lately, against replays.
    freshness: Freshness,
    max_reply_bytes: usize,
}

/// Runs a `make` on a thread of its own, within [`MAX_MAKES_IN_FLIGHT`].
fn make_on_a_thread_of_its_own(router: &Arc<Router>, makes: &Arc<AtomicUsize>, job: ServerJob) {
    if makes.fetch_add(1, Ordering::SeqCst) >= MAX_MAKES_IN_FLIGHT {
        makes.fetch_sub(1, Ordering::SeqCst);
        let message = format!("{MAX_MAKES_IN_FLIGHT} makes are in progress: try again shortly");
        return job.reply.send(Err(Error::new(ErrorCode::Busy, message)));
    }
    /// Gives the make's place back when dropped (after replying, or if no thread started).
    struct Place(Arc<AtomicUsize>);
    impl Drop for Place {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::SeqCst);
        }
    }
    let (router, place) = (router.clone(), Place(makes.clone()));
    let spawned = std::thread::Builder::new().name("make".into()).spawn(move || {
        let _place = place;
        let result = router.serve(job.op, &job.body, job.caller.as_ref());
        job.reply.send(result);
    });
    if let Err(e) = spawned {
        tracing::error!("cannot start a make thread: {e}");
    }
}

impl Router {
    fn route(&self, query: Query) {
        let caller = fowm_client::caller_of(&query);
        // A reply to a signed request is sealed, even when the request is refused.
        let seal = caller.as_ref().ok().and_then(|c| c.as_ref()?.signature);
        let reply = self.replier(query, seal);
        let size = reply.query.payload().map_or(0, |p| p.len());
        if size > MAX_REQUEST_BYTES {
            return reply.send(Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "the request body has {size} bytes, more than the {MAX_REQUEST_BYTES} this \
                     server accepts"
                ),
            )));
        }
        let body = reply.query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let key_expr = reply.query.key_expr().as_str().to_owned();
        let addressed = self.keys.route(&self.name, &key_expr);
        let account = addressed.as_ref().ok().and_then(|a| a.account);
        let verified = caller.and_then(|caller| {
            caller
                .map(|caller| {
                    let identity = identity_of(&caller, &key_expr, &body)?;
                    Ok(Verified { caller, requester: Requester::new(identity, account) })
                })
                .transpose()
        });
        let caller = match verified {
            Ok(caller) => caller,
            Err(e) => return reply.send(Err(e)),
        };
        let route = addressed.map(|a| a.route);
        let needs_caller = |caller: Option<Verified>| {
            caller.ok_or_else(|| {
                Error::bad_request(
                    "the request carries no caller attachment {key, timeout_ms}: see \
                     docs/protocol.md",
                )
            })
        };
        let deadline = |caller: &Caller| {
            Instant::now().checked_add(Duration::from_millis(
                caller.timeout_ms.min(fowm_proto::MAX_TIMEOUT_MS),
            ))
        };
        match route {
            Ok(Route::Server(ServerOp::Batch)) => match needs_caller(caller) {
                Ok(v) => self.host.dispatch_batch(
                    &v.requester,
                    &body,
                    reply.boxed(),
                    deadline(&v.caller),
                    v.caller.request,
                ),
                Err(e) => reply.send(Err(e)),
            },
            Ok(Route::Server(op)) => {
                // Checked on arrival, in the order requests came: a make refused `busy` later
                // has used its number all the same.
                if let (ServerOp::Make | ServerOp::Label, Some(v)) = (op, &caller) {
                    if let Err(e) = self.check_fresh(v) {
                        return reply.send(Err(e));
                    }
                }
                if let Err(mpsc::SendError(job)) =
                    self.server_ops.send(ServerJob { op, body, caller, reply })
                {
                    job.reply.send(Err(Error::new(
                        ErrorCode::Unavailable,
                        "the server is shutting down",
                    )));
                }
            }
            Ok(Route::Env(id, op)) => match needs_caller(caller) {
                Ok(v) => {
                    let (reply, deadline) = (reply.boxed(), deadline(&v.caller));
                    let job = Job { op, body, reply, deadline, request: v.caller.request };
                    self.host.dispatch(&v.requester, id, job)
                }
                Err(e) => reply.send(Err(e)),
            },
            Err(e) => reply.send(Err(e)),
        }
    }

    fn replier(&self, query: Query, request_signature: Option<Signature>) -> Replier {
        Replier {
            query,
            counters: self.counters.clone(),
            max_bytes: self.max_reply_bytes,
            seal: request_signature.map(|s| (self.identity.clone(), s)),
        }
    }

    /// Whether `caller` is the server's admin.
    fn is_admin(&self, caller: Option<&Verified>) -> bool {
        matches!((caller, &self.admin), (Some(c), Some(a)) if c.requester.identity.matches(a))
    }

    /// Refuses a signed caller's `make`, `label` or admin `status` that is stale or seen before
    /// (a replay).
    fn check_fresh(&self, caller: &Verified) -> Result<(), Error> {
        match caller.requester.identity {
            Identity::Signer(signer) => self.freshness.check(&signer, caller.caller.request),
            Identity::Key(_) => Ok(()),
        }
    }

    fn serve(
        &self,
        op: ServerOp,
        body: &[u8],
        caller: Option<&Verified>,
    ) -> Result<Vec<u8>, Error> {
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
                let admin = self.is_admin(caller);
                if let (true, Some(caller)) = (admin, caller) {
                    // The admin's view is every client's envs: a sniffed one is not shown again.
                    self.check_fresh(caller)?;
                }
                Ok(encode(&ServerStatus {
                    server: self.name.clone(),
                    version: PROTOCOL_VERSION.to_owned(),
                    uptime_s: self.started.elapsed().as_secs_f64(),
                    requests: self.counters.requests.load(Ordering::Relaxed),
                    errors: self.counters.errors.load(Ordering::Relaxed),
                    steps: self.host.total_steps(),
                    reaped: self.host.total_reaped(),
                    hosted: self.host.len() as u64,
                    max_envs: limits.max_envs as u64,
                    idle_timeout_s: limits.idle_timeout.map_or(0.0, |t| t.as_secs_f64()),
                    envs: self.host.status(caller.map(|c| &c.requester.identity), admin),
                }))
            }
            ServerOp::Label => {
                let request: fowm_proto::LabelRequest = decode(body, "label request")?;
                if !self.is_admin(caller) {
                    return Err(Error::bad_request(
                        "labels need the server's admin key (--admin-key-file)",
                    ));
                }
                let arm = fowm_envs::real::reward::OperatorBoard::label(
                    request.controller.as_deref(),
                    request.label,
                )?;
                tracing::info!(label = request.label, arm, "operator label");
                Ok(encode(&fowm_proto::Empty {}))
            }
            ServerOp::Make => {
                let request: MakeRequest = decode(body, "make request")?;
                let caller = caller.ok_or_else(|| {
                    Error::bad_request("make needs a caller attachment {key, timeout_ms}")
                })?;
                if let Some(owner) = &request.owner {
                    if !fowm_proto::keys::is_plain_chunk(owner) {
                        return Err(Error::bad_request(format!(
                            "owner {owner:?} must be a plain key chunk"
                        )));
                    }
                }
                let owner = request.owner.as_deref();
                let (env_id, spec) = self.host.make(
                    &request.task,
                    &request.options,
                    owner,
                    caller.requester.clone(),
                )?;
                Ok(encode(&MakeReply { env_id, spec }))
            }
            ServerOp::Batch => unreachable!("batches go to the host"),
        }
    }
}

/// Until `stop`: every `every`, notes which clients hold a liveliness token and closes the
/// instances of clients gone longer than the grace, then the idle ones. A failed liveliness
/// query closes nothing.
fn reap_until(
    stop: &AtomicBool,
    session: &zenoh::Session,
    keys: &Keys,
    host: &Host,
    every: Duration,
) {
    // Whether the session has had a router, and is cut off from it now.
    let (mut had_router, mut cut_off) = (false, false);
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        let routers = session.info().routers_zid().wait().count();
        had_router |= routers > 0;
        if had_router && routers == 0 {
            // A router outage: no client can be seen, so none is counted absent.
            if !cut_off {
                tracing::warn!("cut off from the router: reaping waits until it is back");
            }
            cut_off = true;
        } else {
            if cut_off {
                tracing::info!("the router is back: every client's reap grace starts again");
                host.restart_grace();
                cut_off = false;
            }
            if let Some(alive) = alive_clients(session, keys, every.max(Duration::from_millis(500)))
            {
                host.reap_absent_owners(&alive);
            }
        }
        host.reap_idle();
        while started.elapsed() < every && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// The ids of the clients whose liveliness tokens answer within `timeout`; `None` if the query
/// fails.
fn alive_clients(
    session: &zenoh::Session,
    keys: &Keys,
    timeout: Duration,
) -> Option<HashSet<String>> {
    let replies = session.liveliness().get(keys.client_any()).timeout(timeout).wait().ok()?;
    let mut alive = HashSet::new();
    let until = Instant::now() + timeout;
    while let Ok(Some(reply)) =
        replies.recv_timeout(until.saturating_duration_since(Instant::now()))
    {
        if let Ok(sample) = reply.result() {
            if let Some(client) = keys.client_of_key(sample.key_expr().as_str()) {
                alive.insert(client.to_owned());
            }
        }
    }
    Some(alive)
}

/// Answers one query, once: a reply body, or an error reply with the error's code and message.
struct Replier {
    query: Query,
    counters: Arc<QueryCounters>,
    /// A larger reply is answered `too_large` instead (zenoh would drop it silently).
    max_bytes: usize,
    /// For a signed request: the server's key and the request's signature, to seal the reply.
    seal: Option<(SigningKey, Signature)>,
}

impl Replier {
    fn send(self, result: Result<Vec<u8>, Error>) {
        self.counters.requests.fetch_add(1, Ordering::Relaxed);
        let result = match result {
            Ok(body) if body.len() > self.max_bytes => Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "the reply would have {} MiB, more than this server's {} MiB messages",
                    body.len() >> 20,
                    self.max_bytes >> 20
                ),
            )),
            other => other,
        };
        if result.is_err() {
            self.counters.errors.fetch_add(1, Ordering::Relaxed);
        }
        let seal = self.seal.as_ref().map(|(key, request)| (key, request));
        fowm_client::send_reply(&self.query, seal, result);
    }

    fn boxed(self) -> ReplyFn {
        Box::new(move |result| self.send(result))
    }
}
