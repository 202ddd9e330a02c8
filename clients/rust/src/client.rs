//! `Client`: a zenoh session in a namespace that finds servers and makes remote envs.
//!
//! Requests are signed (fowm_proto::signing): each carries the client's public key, its timeout,
//! a rising number and the signature of all of them and the body, in the zenoh attachment
//! ([`Caller`]); the envs a client makes answer only to its key, and nothing secret crosses the
//! wire. A server seals its replies with its identity key. A server name is pinned to that key:
//! given ([`Client::pin`]), or on first use, from the session the server's liveliness token names
//! (`{ns}/alive/{server}/{zid}`); a reply without a valid seal of the pinned key (a rogue's) is
//! dropped and logged. [`Client::unsigned`] sends a secret key instead (servers before signing),
//! trusting replies by session alone.
//!
//! A request whose query ends with no reply at all before its timeout (the link to the router
//! dropped: see docs/server.md, "Known limits") is sent again, up to [`REPEATS`] times, when
//! repeating it is safe: env ops and batches carry a request number, and a server answers a
//! repeated number with the first reply without running it again; `info`, `status` and `label`
//! change nothing twice. `make`, `close` and agent requests are not repeated.

use crate::session::SessionOptions;
use crate::signing::{seal_verifies, SigningKey};
use fowm_proto::{
    decode, encode, BatchItem, BatchOutcome, BatchReply, Caller, ClientKey, EnvOp, Error,
    ErrorCode, Keys, PublicKey, ReplySeal, Route, SealedError, ServerInfo, ServerOp, ServerStatus,
    Signature, DEFAULT_NAMESPACE, MAX_REQUEST_BYTES,
};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::Wait;

/// The default time a request waits for its reply.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// How long [`Client::any_server`] waits for each candidate's `info`.
const PROBE_TIMEOUT: Duration = Duration::from_secs(1);

/// Marks an agent service's name where the client keeps servers' (no server name has a `/`).
const AGENT_PREFIX: &str = "agent/";

/// How many times a request that got no reply at all is sent again, when that is safe.
pub const REPEATS: u32 = 3;

/// The pause before the first repeat; it doubles for each next one.
const FIRST_REPEAT_PAUSE: Duration = Duration::from_millis(50);

/// A server found by [`Client::list`]: its info, and its status or why there is none.
pub type ServerListing = (ServerInfo, Result<ServerStatus, Error>);

/// A server whose token [`Client::list`] found but that did not answer `info`, and why.
pub type SilentServer = (String, Error);

/// A connection to the fowm servers of one namespace.
///
/// It declares a liveliness token `{ns}/client/{id}` for as long as it (or a clone) lives, and the
/// envs it makes name it as their owner: when the client goes away, even by a crash, the servers
/// close its envs (after their grace period).
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
    id: String,
    key: ClientKey,
    /// Signs every request; none: requests carry `key` instead.
    signer: Option<SigningKey>,
    /// The identity each server name is pinned to (given, or learnt from its session's replies).
    pins: Arc<Mutex<HashMap<String, Pin>>>,
    /// The known-servers file ([`crate::known_servers`]) that identities learnt are recorded in.
    known_servers: Option<std::path::PathBuf>,
    /// The session id each server name resolved to.
    server_sessions: Arc<Mutex<HashMap<String, String>>>,
    /// The last unsigned request number given out ([`Caller::first_request_number`] at first).
    requests: Arc<AtomicU64>,
    /// The last signed request number given out (at least the clock in microseconds).
    signed_requests: Arc<AtomicU64>,
    _token: Arc<zenoh::liveliness::LivelinessToken>,
}

impl Client {
    /// Opens a session with `options` in `namespace`. A session that authenticates as a zenoh
    /// account (`transport/auth/usrpwd/user` in its zenoh config) sends its requests as that
    /// account ([`Keys::with_account`]): its quotas are the account's.
    pub fn open(options: &SessionOptions, namespace: &str) -> Result<Self, Error> {
        let keys = match options.account()? {
            Some(account) => Keys::new(namespace)?.with_account(&account)?,
            None => Keys::new(namespace)?,
        };
        let session = options.open()?;
        let id = session.zid().to_string();
        let token = session.liveliness().declare_token(keys.client(&id)).wait().map_err(|e| {
            Error::new(
                ErrorCode::Unavailable,
                format!("cannot declare the client's liveliness token: {e}"),
            )
        })?;
        Ok(Self {
            session,
            keys,
            timeout: DEFAULT_TIMEOUT,
            id,
            key: ClientKey::random(),
            signer: Some(SigningKey::generate()),
            pins: Arc::default(),
            known_servers: None,
            server_sessions: Arc::default(),
            requests: Arc::new(AtomicU64::new(Caller::first_request_number())),
            signed_requests: Arc::default(),
            _token: Arc::new(token),
        })
        .and_then(|client| match std::env::var_os(crate::known_servers::ENV_VAR) {
            Some(path) if !path.is_empty() => client.with_known_servers(path.as_ref()),
            _ => Ok(client),
        })
    }

    /// The same client pinning every server the known-servers file `path` names in its namespace
    /// (as [`Client::pin`]), and recording there each identity it learns on first use (as SSH's
    /// known_hosts); `$FOWM_KNOWN_SERVERS` gives every client of a process one at open.
    pub fn with_known_servers(mut self, path: &std::path::Path) -> Result<Self, Error> {
        let pins =
            crate::known_servers::read(path, self.keys.namespace()).map_err(Error::bad_request)?;
        for (server, identity) in pins {
            self.pin(&server, identity);
        }
        self.known_servers = Some(path.to_owned());
        Ok(self)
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

    /// This client's secret key, which its requests carry when it is [`Client::unsigned`] (never
    /// log it).
    pub fn key(&self) -> ClientKey {
        self.key
    }

    /// The same client, unsigned, acting with the secret `key` (e.g. a server's 32-hex-digit
    /// admin key); envs made before answer only to the identity they were made with.
    pub fn with_key(mut self, key: ClientKey) -> Self {
        self.key = key;
        self.signer = None;
        self
    }

    /// The same client signing with `key` (e.g. the admin's, from `fowm-server keygen`); envs
    /// made before answer only to the identity they were made with.
    pub fn with_signing_key(mut self, key: SigningKey) -> Self {
        self.signer = Some(key);
        self
    }

    /// The same client sending its secret key instead of signing (for servers that predate
    /// signed requests); it trusts replies by their session alone.
    pub fn unsigned(mut self) -> Self {
        self.signer = None;
        self
    }

    /// The public key this client signs with (the owner of the envs it makes), if it signs.
    pub fn signer(&self) -> Option<PublicKey> {
        self.signer.as_ref().map(SigningKey::public)
    }

    /// Trusts replies of `server` (an agent service: `agent/NAME`) only under the seal of
    /// `identity`, from whichever session they come: a rogue that claimed the name first is
    /// refused, and so is a restart of the server with another identity.
    pub fn pin(&self, server: &str, identity: PublicKey) {
        self.lock_pins().insert(server.to_owned(), Pin::Given(identity));
    }

    /// The identity `server` is pinned to, if any: given, or learnt from the replies of the
    /// session its token names (a restart, a new session, may bring a new one).
    pub fn pinned(&self, server: &str) -> Option<PublicKey> {
        self.lock_pins().get(server).map(|pin| match pin {
            Pin::Given(key) | Pin::Learnt(key, _) => *key,
        })
    }

    /// Records `server`'s identity learnt on first use in the known-servers file; the identity
    /// the file pins it to then (another process may have recorded another first), none without
    /// a file or when it cannot be written.
    fn record_known(&self, server: &str, identity: &PublicKey) -> Option<PublicKey> {
        let path = self.known_servers.as_ref()?;
        let name = crate::known_servers::entry_name(self.keys.namespace(), server);
        match crate::known_servers::record(path, &name, identity) {
            Ok(filed) => {
                tracing::info!(server, identity = %filed, file = %path.display(), "known server");
                Some(filed)
            }
            Err(e) => {
                tracing::warn!(server, "{e}");
                None
            }
        }
    }

    fn lock_pins(&self) -> std::sync::MutexGuard<'_, HashMap<String, Pin>> {
        self.pins.lock().unwrap_or_else(|p| p.into_inner())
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

    /// The (name, session id) of every server liveliness token matching `key` (agent services'
    /// tokens for an [`AGENT_PREFIX`]ed key).
    fn server_tokens(&self, key: &str) -> Result<Vec<(String, String)>, Error> {
        let agents = key.starts_with(&format!("{}/agent-alive/", self.keys.namespace()));
        let replies =
            self.session.liveliness().get(key).timeout(self.timeout).wait().map_err(|e| {
                Error::new(ErrorCode::Unavailable, format!("liveliness query failed: {e}"))
            })?;
        let mut tokens: Vec<(String, String)> = replies
            .iter()
            .filter_map(|reply| reply.into_result().ok())
            .filter_map(|sample| {
                let key = sample.key_expr().as_str();
                let (name, zid) = if agents {
                    self.keys.agent_of_alive_key(key)?
                } else {
                    self.keys.server_of_alive_key(key)?
                };
                Some((name.to_owned(), zid.to_owned()))
            })
            .collect();
        tokens.sort();
        tokens.dedup();
        Ok(tokens)
    }

    /// Names of the servers alive in the namespace, sorted.
    pub fn servers(&self) -> Result<Vec<String>, Error> {
        let mut names: Vec<String> =
            self.server_tokens(&self.keys.alive_any())?.into_iter().map(|(name, _)| name).collect();
        names.dedup();
        Ok(names)
    }

    /// The session id that `server`'s liveliness token names, looked up now; an error if there
    /// is none, or if several sessions claim the name.
    fn resolve(&self, server: &str) -> Result<String, Error> {
        let tokens = match server.strip_prefix(AGENT_PREFIX) {
            Some(agent) => self.server_tokens(&self.keys.agent_alive_of(agent))?,
            None => self.server_tokens(&self.keys.alive_of(server))?,
        };
        let zid = match tokens.as_slice() {
            [] => {
                return Err(Error::new(
                    ErrorCode::Unavailable,
                    format!(
                        "no fowm {} named {:?} in namespace {:?}",
                        if server.starts_with(AGENT_PREFIX) { "agent" } else { "server" },
                        server.strip_prefix(AGENT_PREFIX).unwrap_or(server),
                        self.keys.namespace()
                    ),
                ))
            }
            [(_, zid)] => zid.clone(),
            claims => {
                let zids: Vec<&str> = claims.iter().map(|(_, z)| z.as_str()).collect();
                return Err(Error::new(
                    ErrorCode::Unavailable,
                    format!(
                        "{} sessions claim the server name {server:?} ({}): another process is \
                         posing as the server; configure access control (docs/server.md)",
                        zids.len(),
                        zids.join(", ")
                    ),
                ));
            }
        };
        self.lock_sessions().insert(server.to_owned(), zid.clone());
        Ok(zid)
    }

    /// The session id `server` resolved to (looked up on first use).
    fn session_of(&self, server: &str) -> Result<String, Error> {
        let cached = self.lock_sessions().get(server).cloned();
        match cached {
            Some(zid) => Ok(zid),
            None => self.resolve(server),
        }
    }

    fn lock_sessions(&self) -> std::sync::MutexGuard<'_, HashMap<String, String>> {
        self.server_sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Sends one request to an agent service's `key` (see [`crate::AgentClient`]), trusting only
    /// the session its liveliness token names.
    pub(crate) fn request_agent<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        agent: &str,
        key: &str,
        body: &Req,
        what: &str,
    ) -> Result<Rep, Error> {
        self.request(&format!("{AGENT_PREFIX}{agent}"), key, body, what)
    }

    /// The first server by name that answers `info` within a second: tokens that do not answer
    /// (or whose name several sessions claim) are passed over. Waits up to the timeout for one.
    pub fn any_server(&self) -> Result<String, Error> {
        let deadline = Instant::now() + self.timeout;
        let probe = self.clone().with_timeout(PROBE_TIMEOUT.min(self.timeout));
        let mut passed_over = Vec::new();
        loop {
            for server in self.servers()? {
                match probe.info(&server) {
                    Ok(_) => return Ok(server),
                    Err(e) => passed_over.push(format!("{server}: {}", e.message)),
                }
            }
            if Instant::now() >= deadline {
                let tried = match passed_over.is_empty() {
                    true => String::new(),
                    false => format!(" (passed over: {})", passed_over.join("; ")),
                };
                return Err(Error::new(
                    ErrorCode::Unavailable,
                    format!(
                        "no fowm server in namespace {:?} answered within {:?}{tried}: is one \
                         running, in this namespace? (`fowm-server list` shows the servers it \
                         reaches)",
                        self.keys.namespace(),
                        self.timeout
                    ),
                ));
            }
            passed_over.clear();
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The server's name, version and tasks.
    pub fn info(&self, server: &str) -> Result<ServerInfo, Error> {
        self.request(
            server,
            &self.keys.server_op(server, ServerOp::Info),
            &fowm_proto::Empty {},
            "info reply",
        )
    }

    /// The server's uptime and counters, and this client's instances on it.
    pub fn status(&self, server: &str) -> Result<ServerStatus, Error> {
        let key = self.keys.server_op(server, ServerOp::Status);
        self.request(server, &key, &fowm_proto::Empty {}, "status reply")
    }

    /// Sets the operator's reward label (0, 0.5 or 1) on `server`, for the episode on arm
    /// `controller` (none: the server's one arm labelled by the operator); needs the server's
    /// admin key ([`Client::with_key`]).
    pub fn label(&self, server: &str, label: f64, controller: Option<&str>) -> Result<(), Error> {
        let key = self.keys.server_op(server, ServerOp::Label);
        let controller = controller.map(str::to_owned);
        self.request::<_, fowm_proto::Empty>(
            server,
            &key,
            &fowm_proto::LabelRequest { label, controller },
            "label reply",
        )
        .map(drop)
    }

    /// Every server alive in the namespace that answers `info`, with its status (or why there
    /// is none); a server that does not answer is left out, with the reason in the second list.
    pub fn list(&self) -> Result<(Vec<ServerListing>, Vec<SilentServer>), Error> {
        let (mut listed, mut silent) = (Vec::new(), Vec::new());
        for server in self.servers()? {
            match self.info(&server) {
                Ok(info) => listed.push((info, self.status(&server))),
                Err(e) => silent.push((server, e)),
            }
        }
        Ok((listed, silent))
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
        let key = self.keys.server_op(server, ServerOp::Batch);
        let reply: BatchReply = self.request(server, &key, &request, "batch reply")?;
        if reply.results.len() != n {
            return Err(Error::internal(format!(
                "the batch reply holds {} results for {n} items",
                reply.results.len()
            )));
        }
        Ok(reply.results.into_iter().map(fowm_proto::BatchResult::into_result).collect())
    }

    /// The attachment of a request to `key` with `body`, and its signature when this client
    /// signs. An unsigned request is numbered `request` (0: unnumbered); a signed one always
    /// is, by `request` or, for 0, by a new number.
    fn caller(&self, key: &str, body: &[u8], request: u64) -> (Vec<u8>, Option<Signature>) {
        let timeout_ms = (self.timeout.as_millis() as u64).max(1);
        match &self.signer {
            None => (encode(&Caller { request, ..Caller::new(self.key, timeout_ms) }), None),
            Some(signer) => {
                let number = if request == 0 { self.next_number() } else { request };
                let caller = signer.sign_request(key, timeout_ms, number, body);
                (encode(&caller), caller.signature)
            }
        }
    }

    /// The next request number: one above the last, and for a signed client never below its
    /// clock in microseconds (servers refuse a signed `make` whose number is stale).
    fn next_number(&self) -> u64 {
        let (counter, floor) = match self.signer {
            Some(_) => (
                &self.signed_requests,
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_micros() as u64),
            ),
            None => (&self.requests, 0),
        };
        let next = |n: u64| n.wrapping_add(1).max(floor).max(1);
        let previous = counter
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| Some(next(n)))
            .expect("the update always succeeds");
        next(previous)
    }

    /// Whether a request to `key` of `server` that got no reply may be sent again, and whether
    /// it carries a request number for that.
    fn repeat_policy(&self, server: &str, key: &str) -> Repeat {
        match self.keys.route(server, key).map(|addressed| addressed.route) {
            Ok(Route::Env(_, EnvOp::Close)) | Ok(Route::Server(ServerOp::Make)) | Err(_) => {
                Repeat::Never
            }
            Ok(Route::Env(..)) | Ok(Route::Server(ServerOp::Batch)) => Repeat::Numbered,
            Ok(Route::Server(ServerOp::Info | ServerOp::Status | ServerOp::Label)) => {
                Repeat::Unchanged
            }
        }
    }

    /// The encoded `body`, or `too_large` beyond what servers accept.
    fn encode_request<Req: Serialize>(key: &str, body: &Req) -> Result<Vec<u8>, Error> {
        let bytes = encode(body);
        if bytes.len() > MAX_REQUEST_BYTES {
            return Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "the request to {key} has {} bytes, more than the {MAX_REQUEST_BYTES} servers \
                     accept",
                    bytes.len()
                ),
            ));
        }
        Ok(bytes)
    }

    /// Sends a request to `key` and ignores any reply.
    pub(crate) fn send<Req: Serialize>(&self, key: &str, body: &Req) {
        let Ok(body) = Self::encode_request(key, body) else { return };
        let (attachment, _) = self.caller(key, &body, 0);
        let _ = self
            .session
            .get(key)
            .payload(body)
            .attachment(attachment)
            .target(zenoh::query::QueryTarget::All)
            .timeout(self.timeout)
            .wait();
    }

    /// Sends one request to `key` of `server` and decodes its reply; error replies become `Err`.
    /// Replies from other sessions than the server's are dropped; if a server of that name
    /// restarted (a new session id on its token), its replies are accepted from then on.
    /// A request that got no reply at all is sent again when that is safe (see the module's
    /// doc), until [`REPEATS`] repeats or the timeout.
    pub(crate) fn request<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        server: &str,
        key: &str,
        body: &Req,
        what: &str,
    ) -> Result<Rep, Error> {
        // Encoded once; each send shares the bytes (a ZBytes clone copies no data).
        let bytes = Self::encode_request(key, body)?;
        let policy = self.repeat_policy(server, key);
        let number = match policy {
            Repeat::Numbered => self.next_number(),
            Repeat::Unchanged | Repeat::Never => 0,
        };
        let (mut attachment, mut signature) = self.caller(key, &bytes, number);
        let body = ZBytes::from(bytes);
        let started = Instant::now();
        let (mut sent, mut pause) = (0, FIRST_REPEAT_PAUSE);
        loop {
            sent += 1;
            let sending = Sending { body: &body, attachment: ZBytes::from(attachment), signature };
            if let Some(reply) = self.request_once(server, key, &sending, what, started)? {
                return Ok(reply);
            }
            let may_repeat = policy != Repeat::Never
                && sent <= REPEATS
                && started.elapsed() + pause < self.timeout;
            if !may_repeat {
                let times = if sent > 1 { format!(" (sent {sent} times)") } else { String::new() };
                return Err(Error::new(
                    ErrorCode::Unavailable,
                    format!("no server answers {key}{times}"),
                ));
            }
            tracing::debug!(key, sent, "no reply at all; sending it again");
            std::thread::sleep(pause);
            pause *= 2;
            // A numbered request goes again as it was; an unchanged one (a signed `label`
            // must not repeat its number) is signed again.
            (attachment, signature) = match policy {
                Repeat::Numbered => (sending.attachment.to_bytes().into_owned(), signature),
                Repeat::Unchanged | Repeat::Never => self.caller(key, &sending.body.to_bytes(), 0),
            };
        }
    }

    /// Sends one request and decodes its reply; `Ok(None)` when the query ended with no reply
    /// at all before the timeout. A signed request's reply is taken if it carries a valid seal
    /// of the server's pinned identity (pinned now, from the server's session, if none is);
    /// an unsigned one's if it comes from the server's session.
    fn request_once<Rep: DeserializeOwned>(
        &self,
        server: &str,
        key: &str,
        sending: &Sending<'_>,
        what: &str,
        started: Instant,
    ) -> Result<Option<Rep>, Error> {
        let pin = sending.signature.and_then(|_| self.lock_pins().get(server).cloned());
        // A server pinned by hand is known by its seal, whichever session answers; others by
        // the session their token names.
        let expected = match pin {
            Some(Pin::Given(_)) => None,
            _ => Some(self.session_of(server)?),
        };
        let left = self.timeout.saturating_sub(started.elapsed()).max(Duration::from_millis(1));
        let replies = self
            .session
            .get(key)
            .payload(sending.body.clone())
            .attachment(sending.attachment.clone())
            // Every queryable on the key gets it, so that a rogue's nearer one cannot hide the
            // server's; only the server's reply is taken.
            .target(zenoh::query::QueryTarget::All)
            // Deliver the reply at once rather than at the query's final message.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(left)
            .wait()
            .map_err(|e| {
                Error::new(ErrorCode::Unavailable, format!("query to {key} failed: {e}"))
            })?;
        let (mut ignored, mut unsealed) = (0, 0);
        while let Ok(reply) = replies.recv() {
            let replier = reply.replier_id().map(|id| id.zid().to_string());
            // zenoh ends a query that ran out of time with an error reply "Timeout", which may
            // name the server's session or a silent one as its replier.
            if let Err(err) = reply.result() {
                if &*err.payload().to_bytes() == b"Timeout" {
                    if replier.is_none() || replier == expected {
                        return Err(timeout(key, self.timeout));
                    }
                    continue;
                }
            }
            let Some(zid) = replier else {
                match reply.result() {
                    Err(err) => return Err(local_failure(key, &err.payload().to_bytes())),
                    Ok(_) => continue,
                }
            };
            // A session other than the cached one is the server's only if its token says so
            // now (the server restarted).
            let servers_session = || match &expected {
                Some(e) => zid == *e || self.resolve(server).ok().as_ref() == Some(&zid),
                None => false,
            };
            let outcome = match sending.signature {
                None if servers_session() => Some(reply_outcome(&reply)),
                None => None,
                Some(signature) => match unseal(&reply, &signature) {
                    Err(why) => {
                        unsealed += 1;
                        tracing::warn!(key, replier = zid, "ignored a reply: {why}");
                        continue;
                    }
                    Ok((identity, outcome)) => {
                        let trusted = match &pin {
                            Some(Pin::Given(given)) => *given == identity,
                            // One session keeps one identity; a new session of the server's
                            // (a restart) may bring another.
                            Some(Pin::Learnt(learnt, session)) => {
                                servers_session() && (*learnt == identity || *session != zid)
                            }
                            None => servers_session(),
                        };
                        if !trusted {
                            tracing::warn!(
                                key,
                                replier = zid,
                                %identity,
                                "ignored a reply sealed by another identity than the server's"
                            );
                            ignored += 1;
                            continue;
                        }
                        // Recorded in a known-servers file, it is pinned as the file pins it; a
                        // file that another process filled first pins its identity instead.
                        let filed = pin.is_none().then(|| self.record_known(server, &identity));
                        if let Some(other) = filed.flatten().filter(|filed| *filed != identity) {
                            tracing::warn!(key, replier = zid, %identity, %other, "ignored a reply: the known-servers file pins another identity");
                            self.lock_pins().insert(server.to_owned(), Pin::Given(other));
                            ignored += 1;
                            continue;
                        }
                        let learnt = match filed.flatten() {
                            Some(_) => Pin::Given(identity),
                            None => Pin::Learnt(identity, zid.clone()),
                        };
                        let mut pins = self.lock_pins();
                        // A pin given meanwhile stays.
                        if !matches!(pins.get(server), Some(Pin::Given(_))) {
                            pins.insert(server.to_owned(), learnt);
                        }
                        Some(outcome)
                    }
                },
            };
            match outcome {
                Some(Ok(body)) => {
                    return decode(&body, what).map(Some).map_err(|e| {
                        Error::internal(format!(
                            "the server's {what} could not be decoded: {}",
                            e.message
                        ))
                    })
                }
                Some(Err(error)) => {
                    return Err(decode::<Error>(&error, "error reply").unwrap_or_else(|e| {
                        Error::internal(format!(
                            "the server's error reply could not be decoded: {}",
                            e.message
                        ))
                    }))
                }
                None => {
                    ignored += 1;
                    tracing::warn!(
                        key,
                        replier = zid,
                        server_session = expected,
                        "ignored a reply from another session than the server's"
                    );
                }
            }
        }
        Err(match (started.elapsed() >= self.timeout, ignored, unsealed) {
            (true, _, _) => timeout(key, self.timeout),
            (false, 0, 0) => return Ok(None),
            (false, 0, n) => Error::new(
                ErrorCode::Unavailable,
                format!(
                    "{n} replies to {key} carried no valid seal and were ignored (a server that \
                     predates signed requests needs an unsigned client)"
                ),
            ),
            (false, n, _) => Error::new(
                ErrorCode::Unavailable,
                format!("{n} replies to {key} came from others than {server:?} and were ignored"),
            ),
        })
    }
}

/// The identity a server name is pinned to.
#[derive(Clone, Debug, PartialEq)]
enum Pin {
    /// Given by hand ([`Client::pin`]): only its seal is taken, from any session.
    Given(PublicKey),
    /// Learnt from the replies of the session the server's token named (its id here).
    Learnt(PublicKey, String),
}

/// One request as sent: its body, its attachment and, when signed, its signature.
struct Sending<'a> {
    body: &'a ZBytes,
    attachment: ZBytes,
    signature: Option<Signature>,
}

/// A reply's body (`Ok`) or its error's encoded bytes (`Err`).
type Outcome = Result<Vec<u8>, Vec<u8>>;

/// A reply's body (`Ok`) or its error's encoded bytes (`Err`), unsealed.
fn reply_outcome(reply: &zenoh::query::Reply) -> Outcome {
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(err) => Err(err.payload().to_bytes().into_owned()),
    }
}

/// The identity that sealed `reply` to the request signed `request`, and the reply's body or
/// error bytes; why not, if its seal is missing or does not verify.
fn unseal(
    reply: &zenoh::query::Reply,
    request: &Signature,
) -> Result<(PublicKey, Outcome), String> {
    let (seal, outcome) = match reply.result() {
        Ok(sample) => {
            let attachment = sample.attachment().ok_or("it carries no seal")?;
            let seal = decode::<ReplySeal>(&attachment.to_bytes(), "seal")
                .map_err(|e| format!("its seal is malformed: {}", e.message))?;
            (seal, Ok(sample.payload().to_bytes().into_owned()))
        }
        Err(err) => {
            let sealed = decode::<SealedError>(&err.payload().to_bytes(), "sealed error")
                .map_err(|_| "its error carries no seal".to_owned())?;
            (sealed.seal, Err(sealed.error))
        }
    };
    let (ok, body) = match &outcome {
        Ok(body) => (true, body),
        Err(error) => (false, error),
    };
    match seal_verifies(&seal, &seal.server, request, ok, body) {
        true => Ok((seal.server, outcome)),
        false => Err(format!("its seal by {} does not verify", seal.server)),
    }
}

/// Whether a request that got no reply may be sent again ([`Client::repeat_policy`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Repeat {
    /// It carries a request number: the server answers a repeat with the first reply.
    Numbered,
    /// Running it twice changes nothing.
    Unchanged,
    Never,
}

fn timeout(key: &str, after: Duration) -> Error {
    Error::new(ErrorCode::Timeout, format!("no reply from {key} within {after:?}"))
}

/// The error of a reply zenoh made locally (no replier) other than its timeout.
fn local_failure(key: &str, payload: &[u8]) -> Error {
    Error::new(
        ErrorCode::Unavailable,
        format!("the query to {key} failed: {}", String::from_utf8_lossy(payload)),
    )
}

/// The key in the file `path` (32 hex digits, surrounding whitespace allowed), for `what` (e.g.
/// "the admin key"); the error names the file and never repeats its content.
pub fn read_key_file(path: &std::path::Path, what: &str) -> Result<ClientKey, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {what} file {}: {e}", path.display()))?;
    text.trim().parse().map_err(|e: Error| {
        format!("{what} file {}: {}", path.display(), e.message.replace(text.trim(), "…"))
    })
}

/// The zenoh session id in the first liveliness token on `tokens` (the key expression of one
/// server's or agent's name) that answers within `timeout`: whoever claims that name already. A
/// second service of one name would make clients refuse both, so services check before they start.
pub fn name_holder(
    session: &zenoh::Session,
    tokens: &str,
    timeout: Duration,
) -> Result<Option<String>, Error> {
    let replies =
        session.liveliness().get(tokens).timeout(timeout).wait().map_err(|e| {
            Error::new(ErrorCode::Unavailable, format!("liveliness query failed: {e}"))
        })?;
    let holder = replies.iter().filter_map(|reply| reply.into_result().ok()).find_map(|sample| {
        sample.key_expr().as_str().rsplit_once('/').map(|(_, zid)| zid.to_owned())
    });
    Ok(holder)
}

/// Answers `query` with `result` (a reply body, or the error to reply with), sealed with `seal`'s
/// key for the request it signed (servers and the agent service reply so); a failed send is
/// logged.
pub fn send_reply(
    query: &zenoh::query::Query,
    seal: Option<(&SigningKey, &Signature)>,
    result: Result<Vec<u8>, Error>,
) {
    let key = query.key_expr();
    let sent = match (result, seal) {
        (Ok(body), None) => query.reply(key.clone(), body).wait(),
        (Ok(body), Some((signer, request))) => {
            let seal = encode(&signer.seal(request, true, &body));
            query.reply(key.clone(), body).attachment(seal).wait()
        }
        (Err(error), None) => query.reply_err(encode(&error)).wait(),
        (Err(error), Some((signer, request))) => {
            let error = encode(&error);
            let seal = signer.seal(request, false, &error);
            query.reply_err(encode(&SealedError { error, seal })).wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(key = key.as_str(), "reply failed: {e}");
    }
}

/// The caller a request's attachment names, if it carries one; its size is checked before it is
/// copied (servers and the agent service read it so).
pub fn caller_of(query: &zenoh::query::Query) -> Result<Option<Caller>, Error> {
    let Some(attachment) = query.attachment() else { return Ok(None) };
    if attachment.len() > fowm_proto::MAX_ATTACHMENT_BYTES {
        return Err(Error::new(
            ErrorCode::TooLarge,
            format!(
                "the attachment has {} bytes, more than {}",
                attachment.len(),
                fowm_proto::MAX_ATTACHMENT_BYTES
            ),
        ));
    }
    decode::<Caller>(&attachment.to_bytes(), "caller attachment").map(Some)
}
