//! `Client`: a zenoh session in a namespace that finds servers and makes remote envs.

use crate::session::SessionOptions;
use fowm_proto::{
    decode, encode, BatchItem, BatchOutcome, BatchReply, Error, ErrorCode, Keys, ServerInfo,
    ServerOp, ServerStatus, DEFAULT_NAMESPACE,
};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The default time a request waits for its reply.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A server found by [`Client::list`]: its info, and its status or why there is none.
pub type ServerListing = (ServerInfo, Result<ServerStatus, Error>);

/// A connection to the fowm servers of one namespace.
///
/// It declares a liveliness token `{ns}/client/{id}` for as long as it (or a clone) lives, and the
/// envs it makes name it as their owner: when the client goes away, even by a crash, the servers
/// close its envs.
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
    id: String,
    _token: Arc<zenoh::liveliness::LivelinessToken>,
}

impl Client {
    /// Opens a session with `options` in `namespace`.
    pub fn open(options: &SessionOptions, namespace: &str) -> Result<Self, Error> {
        let keys = Keys::new(namespace)?;
        let session = options.open()?;
        let id = session.zid().to_string();
        let token = session.liveliness().declare_token(keys.client(&id)).wait().map_err(|e| {
            Error::new(
                ErrorCode::Unavailable,
                format!("cannot declare the client's liveliness token: {e}"),
            )
        })?;
        Ok(Self { session, keys, timeout: DEFAULT_TIMEOUT, id, _token: Arc::new(token) })
    }

    /// A client-mode session connected to `endpoint` in the default namespace.
    pub fn connect(endpoint: &str) -> Result<Self, Error> {
        Self::open(&SessionOptions::connect_to(endpoint), DEFAULT_NAMESPACE)
    }

    /// The same client with another request timeout.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// This client's id (its zenoh session id), the owner of the envs it makes.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Names of the servers alive in the namespace, sorted.
    pub fn servers(&self) -> Result<Vec<String>, Error> {
        let replies = self
            .session
            .liveliness()
            .get(self.keys.alive_any())
            .timeout(self.timeout)
            .wait()
            .map_err(|e| {
                Error::new(ErrorCode::Unavailable, format!("liveliness query failed: {e}"))
            })?;
        let mut servers: Vec<String> = replies
            .iter()
            .filter_map(|reply| reply.into_result().ok())
            .filter_map(|sample| {
                self.keys.server_of_alive_key(sample.key_expr().as_str()).map(str::to_owned)
            })
            .collect();
        servers.sort();
        servers.dedup();
        Ok(servers)
    }

    /// Waits up to the timeout for at least one server and returns the first by name.
    pub fn any_server(&self) -> Result<String, Error> {
        let deadline = Instant::now() + self.timeout;
        loop {
            if let Some(first) = self.servers()?.into_iter().next() {
                return Ok(first);
            }
            if Instant::now() >= deadline {
                return Err(Error::new(
                    ErrorCode::Unavailable,
                    format!(
                        "no fowm server in namespace {:?} answered within {:?}",
                        self.keys.namespace(),
                        self.timeout
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The server's name, version and tasks.
    pub fn info(&self, server: &str) -> Result<ServerInfo, Error> {
        self.request(
            &self.keys.server_op(server, ServerOp::Info),
            &fowm_proto::Empty {},
            "info reply",
        )
    }

    /// The server's uptime, counters and instances.
    pub fn status(&self, server: &str) -> Result<ServerStatus, Error> {
        self.request(
            &self.keys.server_op(server, ServerOp::Status),
            &fowm_proto::Empty {},
            "status reply",
        )
    }

    /// Every server alive in the namespace with its info, and its status (or why there is none).
    pub fn list(&self) -> Result<Vec<ServerListing>, Error> {
        self.servers()?
            .into_iter()
            .map(|server| Ok((self.info(&server)?, self.status(&server))))
            .collect()
    }

    /// Runs resets and steps of distinct instances of `server` in one round trip; one result per
    /// item, in order.
    pub fn batch(
        &self,
        server: &str,
        items: Vec<BatchItem>,
    ) -> Result<Vec<Result<BatchOutcome, Error>>, Error> {
        let n = items.len();
        let request = fowm_proto::BatchRequest { items };
        let reply: BatchReply =
            self.request(&self.keys.server_op(server, ServerOp::Batch), &request, "batch reply")?;
        if reply.results.len() != n {
            return Err(Error::internal(format!(
                "the batch reply holds {} results for {n} items",
                reply.results.len()
            )));
        }
        Ok(reply.results.into_iter().map(fowm_proto::BatchResult::into_result).collect())
    }

    /// Sends a request to `key` and ignores any reply.
    pub(crate) fn send<Req: Serialize>(&self, key: &str, body: &Req) {
        let _ = self.session.get(key).payload(encode(body)).timeout(self.timeout).wait();
    }

    /// Sends one request to `key` and decodes its reply; error replies become `Err`.
    pub(crate) fn request<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        key: &str,
        body: &Req,
        what: &str,
    ) -> Result<Rep, Error> {
        let started = Instant::now();
        let replies = self
            .session
            .get(key)
            .payload(encode(body))
            // One queryable answers each key: deliver its reply at once rather than holding it
            // until the query's final message.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(self.timeout)
            .wait()
            .map_err(|e| {
                Error::new(ErrorCode::Unavailable, format!("query to {key} failed: {e}"))
            })?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => decode(&sample.payload().to_bytes(), what).map_err(|e| {
                    Error::internal(format!(
                        "the server's {what} could not be decoded: {}",
                        e.message
                    ))
                }),
                Err(err) => Err(decode::<Error>(&err.payload().to_bytes(), "error reply")
                    .unwrap_or_else(|e| {
                        Error::internal(format!(
                            "the server's error reply could not be decoded: {}",
                            e.message
                        ))
                    })),
            },
            Err(_) if started.elapsed() >= self.timeout => Err(Error::new(
                ErrorCode::Timeout,
                format!("no reply from {key} within {:?}", self.timeout),
            )),
            Err(_) => Err(Error::new(ErrorCode::Unavailable, format!("no server answers {key}"))),
        }
    }
}
