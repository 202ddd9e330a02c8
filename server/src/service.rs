//! The zenoh side of a server: its liveliness token, its one queryable, and the dispatcher thread
//! that routes each query to the server itself (info, make) or to an instance's worker.

use crate::host::{Host, Job};
use fowm_client::SessionOptions;
use fowm_proto::{decode, encode, Error, Keys, MakeReply, MakeRequest, Route, ServerInfo, ServerOp, PROTOCOL_VERSION};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use zenoh::query::Query;
use zenoh::Wait;

/// What a server needs to start.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub session: SessionOptions,
    pub namespace: String,
    /// The server's name in the namespace (a single key chunk).
    pub name: String,
}

/// A running server; [`Server::shutdown`] (or drop) stops it.
pub struct Server {
    name: String,
    keys: Keys,
    host: Arc<Host>,
    stop: Arc<AtomicBool>,
    dispatcher: Option<JoinHandle<()>>,
    session: zenoh::Session,
}

impl Server {
    /// Opens the session, declares the queryable and the liveliness token, and starts serving.
    pub fn start(config: &ServerConfig) -> Result<Self, Error> {
        let keys = Keys::new(&config.namespace)?;
        if !fowm_proto::keys::is_plain_chunk(&config.name) {
            return Err(Error::bad_request(format!(
                "server name {:?} must be a non-empty key chunk without '/', '*', '$', '#' or '?'",
                config.name
            )));
        }
        let session = config.session.open()?;
        let zenoh_err = |what: &str, e: zenoh::Error| Error::internal(format!("cannot declare the {what}: {e}"));
        let queryable = session
            .declare_queryable(keys.server_prefix_all(&config.name))
            .wait()
            .map_err(|e| zenoh_err("queryable", e))?;
        let token = session
            .liveliness()
            .declare_token(keys.alive(&config.name))
            .wait()
            .map_err(|e| zenoh_err("liveliness token", e))?;
        let host = Arc::new(Host::new());
        let stop = Arc::new(AtomicBool::new(false));
        let dispatcher = {
            let (keys, name, host, stop) = (keys.clone(), config.name.clone(), host.clone(), stop.clone());
            std::thread::Builder::new()
                .name("dispatcher".into())
                .spawn(move || {
                    let _token = token;
                    let router = Router { keys, name, host };
                    while !stop.load(Ordering::Relaxed) {
                        match queryable.recv_timeout(Duration::from_millis(100)) {
                            Ok(Some(query)) => router.route(query),
                            Ok(None) => {}
                            Err(_) => break,
                        }
                    }
                })
                .map_err(|e| Error::internal(format!("cannot start the dispatcher thread: {e}")))?
        };
        tracing::info!(server = config.name, namespace = config.namespace, "serving ({})", config.session);
        Ok(Self { name: config.name.clone(), keys, host, stop, dispatcher: Some(dispatcher), session })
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

    /// Stops taking queries, closes every instance and the session.
    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(dispatcher) = self.dispatcher.take() {
            let _ = dispatcher.join();
            self.host.shutdown();
            let _ = self.session.close().wait();
            tracing::info!(server = self.name, "stopped");
        }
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
}

impl Router {
    fn route(&self, query: Query) {
        let body = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        match self.keys.route(&self.name, query.key_expr().as_str()) {
            Ok(Route::Server(op)) => {
                let result = self.serve(op, &body);
                reply(&query, result);
            }
            Ok(Route::Env(id, op)) => {
                self.host.dispatch(id, Job { op, body, reply: Box::new(move |result| reply(&query, result)) });
            }
            Err(e) => reply(&query, Err(e)),
        }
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
            ServerOp::Make => {
                let request: MakeRequest = decode(body, "make request")?;
                let (env_id, spec) = self.host.make(&request.task, &request.options)?;
                Ok(encode(&MakeReply { env_id, spec }))
            }
        }
    }
}

/// Sends a reply body, or an error reply with the error's code and message.
fn reply(query: &Query, result: Result<Vec<u8>, Error>) {
    let sent = match result {
        Ok(body) => query.reply(query.key_expr().clone(), body).wait(),
        Err(error) => query.reply_err(encode(&error)).wait(),
    };
    if let Err(e) = sent {
        tracing::warn!(key = query.key_expr().as_str(), "reply failed: {e}");
    }
}
