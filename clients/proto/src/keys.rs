//! Key expressions: where each server, env instance and operation lives in the zenoh key space.
//!
//! ```text
//! {ns}/alive/{server}/{zid}               liveliness token of a running server (zid: its session)
//! {ns}/client/{client}                    liveliness token of a client (its envs live as long)
//! {ns}/srv/{server}/{server_op}           info, status, make, batch
//! {ns}/srv/{server}/env/{env_id}/{env_op} reset, step, spec, render, expert, estop, close
//! {ns}/srv/{server}/by/{account}/...      the same, sent as the zenoh account `account`
//! ```
//! A request under `by/{account}` counts against that account's quotas (envs, memory, queued
//! work, render turns) instead of its own identity's: where the router's access control lets
//! each account query only its own `by/{account}` keys, every key pair of one account shares one
//! account's quotas. Without access control the account is whatever the client says.
//! A server answers everything under `{ns}/srv/{server}/**` with one complete queryable, so that a
//! request for an env id it does not host still gets an `unknown_env` error reply instead of
//! silence. Its token names its zenoh session id, and clients accept replies from that session
//! only. Env ids are 128-bit random handles ([`EnvId`]).

use crate::error::Error;
use crate::ids::EnvId;

/// The default namespace prefix.
pub const DEFAULT_NAMESPACE: &str = "fowm";

/// Operations a server answers itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServerOp {
    Info,
    Status,
    Make,
    Batch,
    /// The operator's reward label (admin key only).
    Label,
}

/// Operations on one env instance.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EnvOp {
    Reset,
    Step,
    Spec,
    Render,
    Expert,
    /// Stops a robot's arm and ends its episode.
    Estop,
    Close,
}

impl ServerOp {
    pub fn as_str(self) -> &'static str {
        match self {
            ServerOp::Info => "info",
            ServerOp::Status => "status",
            ServerOp::Make => "make",
            ServerOp::Batch => "batch",
            ServerOp::Label => "label",
        }
    }
}

impl EnvOp {
    pub fn as_str(self) -> &'static str {
        match self {
            EnvOp::Reset => "reset",
            EnvOp::Step => "step",
            EnvOp::Spec => "spec",
            EnvOp::Render => "render",
            EnvOp::Expert => "expert",
            EnvOp::Estop => "estop",
            EnvOp::Close => "close",
        }
    }
}

/// What a key under a server's prefix addresses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    Server(ServerOp),
    Env(EnvId, EnvOp),
}

/// Key expressions of one namespace.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    namespace: String,
    /// The account requests are sent as (`by/{account}`), if any.
    account: Option<String>,
}

/// A request key decoded: what it addresses, and the account it is sent as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Addressed<'a> {
    pub route: Route,
    pub account: Option<&'a str>,
}

impl Keys {
    /// Keys under `namespace`, which may hold several `/`-separated chunks but no wildcards.
    pub fn new(namespace: &str) -> Result<Self, Error> {
        let valid = !namespace.is_empty() && namespace.split('/').all(is_plain_chunk);
        if !valid {
            return Err(Error::bad_request(format!(
                "namespace {namespace:?} must be non-empty '/'-separated chunks without '*', '$', '#' or '?'"
            )));
        }
        Ok(Self { namespace: namespace.to_owned(), account: None })
    }

    /// These keys, with requests to servers sent as `account` (`{ns}/srv/{server}/by/{account}/...`).
    pub fn with_account(mut self, account: &str) -> Result<Self, Error> {
        if !is_plain_chunk(account) {
            return Err(Error::bad_request(format!(
                "account {account:?} must be a non-empty key chunk without '/', '*', '$', '#' or '?'"
            )));
        }
        self.account = Some(account.to_owned());
        Ok(self)
    }

    pub fn namespace(&self) -> &str {
        &self.namespace
    }

    /// The account requests are sent as, if any.
    pub fn account(&self) -> Option<&str> {
        self.account.as_deref()
    }

    /// `{ns}/srv/{server}`, then `/by/{account}` where requests are sent as an account.
    fn request_prefix(&self, server: &str) -> String {
        match &self.account {
            Some(account) => format!("{}/srv/{server}/by/{account}", self.namespace),
            None => format!("{}/srv/{server}", self.namespace),
        }
    }

    /// The liveliness token a server declares; `zid` is its zenoh session id.
    pub fn alive(&self, server: &str, zid: &str) -> String {
        format!("{}/alive/{server}/{zid}", self.namespace)
    }

    /// Matches every server's liveliness token.
    pub fn alive_any(&self) -> String {
        format!("{}/alive/*/*", self.namespace)
    }

    /// Matches the liveliness tokens that claim the name `server`.
    pub fn alive_of(&self, server: &str) -> String {
        format!("{}/alive/{server}/*", self.namespace)
    }

    /// The server name and session id in a liveliness token key of this namespace.
    pub fn server_of_alive_key<'a>(&self, key: &'a str) -> Option<(&'a str, &'a str)> {
        let rest = key.strip_prefix(&self.namespace)?.strip_prefix("/alive/")?;
        let (server, zid) = rest.split_once('/')?;
        (is_plain_chunk(server) && is_plain_chunk(zid)).then_some((server, zid))
    }

    /// The liveliness token a client declares; `client` is its zenoh session id.
    pub fn client(&self, client: &str) -> String {
        format!("{}/client/{client}", self.namespace)
    }

    /// Matches every client's liveliness token.
    pub fn client_any(&self) -> String {
        format!("{}/client/*", self.namespace)
    }

    /// The client id encoded in a client liveliness key, if the key is one of this namespace.
    pub fn client_of_key<'a>(&self, key: &'a str) -> Option<&'a str> {
        key.strip_prefix(&self.namespace)?.strip_prefix("/client/").filter(|s| is_plain_chunk(s))
    }

    /// An agent service's operation.
    pub fn agent_op(&self, agent: &str, op: crate::AgentOp) -> String {
        format!("{}/agent/{agent}/{}", self.namespace, op.as_str())
    }

    /// Everything an agent service answers.
    pub fn agent_all(&self, agent: &str) -> String {
        format!("{}/agent/{agent}/*", self.namespace)
    }

    /// The liveliness token an agent service declares; `zid` is its zenoh session id.
    pub fn agent_alive(&self, agent: &str, zid: &str) -> String {
        format!("{}/agent-alive/{agent}/{zid}", self.namespace)
    }

    /// Matches the liveliness tokens that claim the agent name `agent`.
    pub fn agent_alive_of(&self, agent: &str) -> String {
        format!("{}/agent-alive/{agent}/*", self.namespace)
    }

    /// The agent name and session id in an agent liveliness token key of this namespace.
    pub fn agent_of_alive_key<'a>(&self, key: &'a str) -> Option<(&'a str, &'a str)> {
        let rest = key.strip_prefix(&self.namespace)?.strip_prefix("/agent-alive/")?;
        let (agent, zid) = rest.split_once('/')?;
        (is_plain_chunk(agent) && is_plain_chunk(zid)).then_some((agent, zid))
    }

    /// The agent operation a key of `agent` names.
    pub fn agent_route(&self, agent: &str, key: &str) -> Result<crate::AgentOp, Error> {
        let prefix = format!("{}/agent/{agent}/", self.namespace);
        let op = key.strip_prefix(&prefix).ok_or_else(|| {
            Error::bad_request(format!("{key:?} is not a key of agent {agent:?}"))
        })?;
        crate::AgentOp::parse(op).ok_or_else(|| {
            Error::bad_request(format!(
                "unknown agent operation {op:?}: act, observe, status, save"
            ))
        })
    }

    /// Everything a server answers.
    pub fn server_prefix_all(&self, server: &str) -> String {
        format!("{}/srv/{server}/**", self.namespace)
    }

    pub fn server_op(&self, server: &str, op: ServerOp) -> String {
        format!("{}/{}", self.request_prefix(server), op.as_str())
    }

    pub fn env_op(&self, server: &str, env_id: EnvId, op: EnvOp) -> String {
        format!("{}/env/{env_id}/{}", self.request_prefix(server), op.as_str())
    }

    /// Decodes a key under `server`'s prefix into what it addresses and the account it is sent
    /// as (whatever account these keys send as).
    pub fn route<'k>(&self, server: &str, key: &'k str) -> Result<Addressed<'k>, Error> {
        let bad = || Error::bad_request(format!("no operation at key {key:?}"));
        let rest = key
            .strip_prefix(&self.namespace)
            .and_then(|k| k.strip_prefix("/srv/"))
            .and_then(|k| k.strip_prefix(server))
            .and_then(|k| k.strip_prefix('/'))
            .ok_or_else(bad)?;
        let mut chunks: Vec<&str> = rest.split('/').collect();
        let account = match chunks.as_slice() {
            ["by", account, _, ..] if is_plain_chunk(account) => Some(*account),
            ["by", ..] => return Err(bad()),
            _ => None,
        };
        if account.is_some() {
            chunks.drain(..2);
        }
        let route = match chunks.as_slice() {
            ["info"] => Ok(Route::Server(ServerOp::Info)),
            ["status"] => Ok(Route::Server(ServerOp::Status)),
            ["make"] => Ok(Route::Server(ServerOp::Make)),
            ["batch"] => Ok(Route::Server(ServerOp::Batch)),
            ["label"] => Ok(Route::Server(ServerOp::Label)),
            ["env", id, op] => {
                let id: EnvId = id.parse()?;
                let op = match *op {
                    "reset" => EnvOp::Reset,
                    "step" => EnvOp::Step,
                    "spec" => EnvOp::Spec,
                    "render" => EnvOp::Render,
                    "expert" => EnvOp::Expert,
                    "estop" => EnvOp::Estop,
                    "close" => EnvOp::Close,
                    other => {
                        return Err(Error::bad_request(format!("unknown env operation {other:?}")))
                    }
                };
                Ok(Route::Env(id, op))
            }
            _ => Err(bad()),
        }?;
        Ok(Addressed { route, account })
    }
}

/// Whether `chunk` is a non-empty key chunk without wildcard or reserved characters.
pub fn is_plain_chunk(chunk: &str) -> bool {
    !chunk.is_empty() && !chunk.contains(['*', '$', '#', '?', '/'])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn routes_round_trip() {
        let keys = Keys::new("lab/a").unwrap();
        let id: EnvId = "000000000000000000000000000000a7".parse().unwrap();
        let k = keys.env_op("s1", id, EnvOp::Step);
        assert_eq!(k, "lab/a/srv/s1/env/000000000000000000000000000000a7/step");
        assert_eq!(keys.route("s1", &k).unwrap().route, Route::Env(id, EnvOp::Step));
        assert_eq!(keys.route("s1", &k).unwrap().account, None);
        let k = keys.server_op("s1", ServerOp::Make);
        assert_eq!(keys.route("s1", &k).unwrap().route, Route::Server(ServerOp::Make));
        assert_eq!(keys.server_of_alive_key(&keys.alive("s1", "ab12")), Some(("s1", "ab12")));
        assert_eq!(keys.server_of_alive_key("lab/a/alive/s1"), None);
    }

    #[test]
    fn accounts_round_trip() {
        let keys = Keys::new("fowm").unwrap().with_account("alice").unwrap();
        let id: EnvId = "000000000000000000000000000000a7".parse().unwrap();
        let k = keys.env_op("lab", id, EnvOp::Step);
        assert_eq!(k, "fowm/srv/lab/by/alice/env/000000000000000000000000000000a7/step");
        let server_keys = Keys::new("fowm").unwrap();
        let addressed = server_keys.route("lab", &k).unwrap();
        assert_eq!(
            addressed,
            Addressed { route: Route::Env(id, EnvOp::Step), account: Some("alice") }
        );
        let k = keys.server_op("lab", ServerOp::Make);
        assert_eq!(k, "fowm/srv/lab/by/alice/make");
        assert_eq!(server_keys.route("lab", &k).unwrap().route, Route::Server(ServerOp::Make));
        for bad in ["", "a/b", "*", "a$"] {
            assert!(Keys::new("fowm").unwrap().with_account(bad).is_err(), "{bad:?}");
        }
        for key in ["fowm/srv/lab/by/alice", "fowm/srv/lab/by/*/make", "fowm/srv/lab/by//make"] {
            assert_eq!(
                server_keys.route("lab", key).unwrap_err().code,
                crate::ErrorCode::BadRequest
            );
        }
    }

    #[test]
    fn bad_keys_are_bad_requests() {
        let keys = Keys::new("fowm").unwrap();
        for key in [
            "fowm/srv/s/env/x/step",
            "fowm/srv/s/env/7/step",
            "fowm/srv/s/env/000000000000000000000000000000a7/jump",
            "fowm/srv/s/nope",
            "fowm/srv/s/env/1",
        ] {
            let err = keys.route("s", key).unwrap_err();
            assert_eq!(err.code, crate::ErrorCode::BadRequest, "{key}");
        }
        assert!(Keys::new("").is_err());
        assert!(Keys::new("a/*").is_err());
        assert!(Keys::new("a//b").is_err());
    }
}
