//! `Client`: a zenoh session in a namespace that finds servers and makes remote envs.

use crate::remote_env::RemoteEnv;
use crate::session::SessionOptions;
use fowm_proto::{
    decode, encode, EnvOptions, Error, ErrorCode, Keys, MakeReply, MakeRequest, ServerInfo, ServerOp, DEFAULT_NAMESPACE,
};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The default time a request waits for its reply.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A connection to the fowm servers of one namespace.
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
}

impl Client {
    /// Opens a session with `options` in `namespace`.
    pub fn open(options: &SessionOptions, namespace: &str) -> Result<Self, Error> {
        let keys = Keys::new(namespace)?;
        Ok(Self { session: options.open()?, keys, timeout: DEFAULT_TIMEOUT })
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

    /// Names of the servers alive in the namespace, sorted.
    pub fn servers(&self) -> Result<Vec<String>, Error> {
        let replies = self
            .session
            .liveliness()
            .get(self.keys.alive_any())
            .timeout(self.timeout)
            .wait()
            .map_err(|e| Error::new(ErrorCode::Unavailable, format!("liveliness query failed: {e}")))?;
        let mut servers: Vec<String> = replies
            .iter()
            .filter_map(|reply| reply.into_result().ok())
            .filter_map(|sample| self.keys.server_of_alive_key(sample.key_expr().as_str()).map(str::to_owned))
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
                    format!("no fowm server in namespace {:?} answered within {:?}", self.keys.namespace(), self.timeout),
                ));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The server's name, version and tasks.
    pub fn info(&self, server: &str) -> Result<ServerInfo, Error> {
        self.request(&self.keys.server_op(server, ServerOp::Info), &fowm_proto::Empty {}, "info reply")
    }

    /// Makes an env instance of `task` with the default options on `server` (or on any server).
    pub fn make(&self, server: Option<&str>, task: &str) -> Result<RemoteEnv, Error> {
        self.make_with(server, task, &EnvOptions::default())
    }

    /// Makes an env instance of `task` with `options` on `server` (or on any server when `None`).
    pub fn make_with(&self, server: Option<&str>, task: &str, options: &EnvOptions) -> Result<RemoteEnv, Error> {
        let server = match server {
            Some(s) => s.to_owned(),
            None => self.any_server()?,
        };
        let request = MakeRequest { task: task.to_owned(), options: options.clone() };
        let reply: MakeReply = self.request(&self.keys.server_op(&server, ServerOp::Make), &request, "make reply")?;
        Ok(RemoteEnv::new(self.clone(), server, reply.env_id, reply.spec))
    }

    /// Sends a request to `key` and ignores any reply.
    pub(crate) fn send<Req: Serialize>(&self, key: &str, body: &Req) {
        let _ = self.session.get(key).payload(encode(body)).timeout(self.timeout).wait();
    }

    /// Sends one request to `key` and decodes its reply; error replies become `Err`.
    pub(crate) fn request<Req: Serialize, Rep: DeserializeOwned>(&self, key: &str, body: &Req, what: &str) -> Result<Rep, Error> {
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
            .map_err(|e| Error::new(ErrorCode::Unavailable, format!("query to {key} failed: {e}")))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => decode(&sample.payload().to_bytes(), what).map_err(|e| {
                    Error::internal(format!("the server's {what} could not be decoded: {}", e.message))
                }),
                Err(err) => Err(decode::<Error>(&err.payload().to_bytes(), "error reply").unwrap_or_else(|e| {
                    Error::internal(format!("the server's error reply could not be decoded: {}", e.message))
                })),
            },
            Err(_) if started.elapsed() >= self.timeout => {
                Err(Error::new(ErrorCode::Timeout, format!("no reply from {key} within {:?}", self.timeout)))
            }
            Err(_) => Err(Error::new(ErrorCode::Unavailable, format!("no server answers {key}"))),
        }
    }
}
