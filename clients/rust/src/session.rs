//! Opening zenoh sessions: the options servers and clients share (mode, endpoints, scouting).

use fowm_proto::{Error, ErrorCode};
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

/// The zenoh role of a process.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Mode {
    #[default]
    Peer,
    Client,
    Router,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            "router" => Ok(Mode::Router),
            other => Err(format!("unknown zenoh mode {other:?}: expected peer, client or router")),
        }
    }
}

/// How to join the zenoh network.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SessionOptions {
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Find peers by UDP multicast (off by default: endpoints are explicit).
    pub multicast_scouting: bool,
    /// A native zenoh configuration file (JSON5) to start from: TLS, user/password authentication,
    /// access control. Mode, scouting and any endpoints given here are applied over it.
    pub zenoh_config: Option<PathBuf>,
    /// zenoh settings applied last, as (key, JSON5 value): the server's transport limits.
    pub settings: Vec<(String, String)>,
}

/// The zenoh settings every fowm listener uses against connections that never authenticate
/// ([`fowm_proto::ACCEPT_TIMEOUT_MS`], [`fowm_proto::ACCEPT_PENDING`]).
pub fn listener_settings() -> Vec<(String, String)> {
    vec![
        ("transport/unicast/accept_timeout".into(), fowm_proto::ACCEPT_TIMEOUT_MS.to_string()),
        ("transport/unicast/accept_pending".into(), fowm_proto::ACCEPT_PENDING.to_string()),
    ]
}

/// The largest message a session that only answers requests receives: twice the largest
/// request body, and room for its attachment and framing. zenoh refuses bigger ones in its
/// transport, before they are held in memory.
pub const REQUESTS_ONLY_RX_BYTES: usize = 2 * fowm_proto::MAX_REQUEST_BYTES + 64 * 1024;

impl SessionOptions {
    /// A client-mode session that connects to `endpoint`.
    pub fn connect_to(endpoint: &str) -> Self {
        Self { mode: Mode::Client, connect: vec![endpoint.to_owned()], ..Self::default() }
    }

    /// The zenoh configuration these options describe.
    pub fn to_config(&self) -> Result<zenoh::Config, Error> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| {
                Error::bad_request(format!("cannot use zenoh config file {}: {e}", path.display()))
            })?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| {
                Error::bad_request(format!("invalid zenoh setting {key} = {value}: {e}"))
            })
        };
        set(&mut config, "mode", json(&self.mode.as_str()))?;
        set(&mut config, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        for endpoint in self.listen.iter().chain(&self.connect) {
            if !endpoint.contains('/') {
                return Err(Error::bad_request(format!(
                    "endpoint {endpoint:?} must be PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"
                )));
            }
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", json(&self.listen))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", json(&self.connect))?;
        }
        for (key, value) in &self.settings {
            set(&mut config, key, value.clone())?;
        }
        Ok(config)
    }

    /// The endpoints a session with these options listens on: the given ones, else the zenoh
    /// config file's, zenoh's defaults for the mode included (a router or a peer without
    /// endpoints of its own listens on every address).
    pub fn listen_endpoints(&self) -> Result<Vec<String>, Error> {
        if self.mode == Mode::Client {
            return Ok(Vec::new());
        }
        let config = self.to_config()?;
        let text = config.get_json("listen/endpoints").map_err(|e| {
            Error::internal(format!("cannot read the zenoh config's listen endpoints: {e}"))
        })?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::internal(format!("the zenoh config's listen endpoints: {e}")))?;
        // Either a list, or one list per mode.
        let list = value.get(self.mode.as_str()).unwrap_or(&value);
        Ok(list
            .as_array()
            .map(|items| items.iter().filter_map(|e| e.as_str().map(str::to_owned)).collect())
            .unwrap_or_default())
    }

    /// The zenoh account these options authenticate as (`transport/auth/usrpwd/user`), if any.
    pub fn account(&self) -> Result<Option<String>, Error> {
        let config = self.to_config()?;
        let Ok(text) = config.get_json("transport/auth/usrpwd/user") else { return Ok(None) };
        let user: Option<String> = serde_json::from_str(&text).map_err(|e| {
            Error::bad_request(format!("the zenoh config's transport/auth/usrpwd/user: {e}"))
        })?;
        Ok(user.filter(|user| !user.is_empty()))
    }

    /// Whether the zenoh config turns access control on.
    pub fn access_control_enabled(&self) -> Result<bool, Error> {
        let config = self.to_config()?;
        Ok(config.get_json("access_control/enabled").is_ok_and(|v| v.trim() == "true"))
    }

    /// Refuses, unless `insecure`, to listen on an endpoint other machines can reach without
    /// access control in the zenoh config (as Redis's protected mode): anyone who reached it
    /// could serve, drive and close envs. Loopback and Unix sockets are always allowed.
    pub fn check_exposure(&self, insecure: bool) -> Result<(), Error> {
        if insecure {
            return Ok(());
        }
        let exposed: Vec<String> =
            self.listen_endpoints()?.into_iter().filter(|e| !is_local_endpoint(e)).collect();
        if exposed.is_empty() || self.access_control_enabled()? {
            return Ok(());
        }
        Err(Error::bad_request(format!(
            "refusing to listen on {} without access control: any machine that reaches it could \
             serve, drive and close envs (docs/server.md, \"Security model\"). Listen on \
             loopback, give a --zenoh-config with access_control enabled, or pass --insecure",
            exposed.join(" ")
        )))
    }

    /// Opens a session with these options.
    pub fn open(&self) -> Result<zenoh::Session, Error> {
        use zenoh::Wait;
        let config = self.to_config()?;
        zenoh::open(config).wait().map_err(|e| {
            let e = without_source_locations(&e.to_string());
            Error::new(ErrorCode::Unavailable, format!("cannot open a zenoh session ({self}): {e}"))
        })
    }
}

impl fmt::Display for SessionOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "mode {}", self.mode)?;
        if !self.listen.is_empty() {
            write!(f, ", listen {}", self.listen.join(" "))?;
        }
        if !self.connect.is_empty() {
            write!(f, ", connect {}", self.connect.join(" "))?;
        }
        if let Some(path) = &self.zenoh_config {
            write!(f, ", zenoh config {}", path.display())?;
        }
        Ok(())
    }
}

/// Whether only this machine can reach `endpoint`: a Unix socket, or an IP transport on a
/// loopback address (or `localhost`).
pub fn is_local_endpoint(endpoint: &str) -> bool {
    let Some((protocol, address)) = endpoint.split_once('/') else { return false };
    if protocol.starts_with("unixsock") {
        return true;
    }
    let address = address.split('#').next().unwrap_or(address);
    let host = address.rsplit_once(':').map_or(address, |(host, _)| host);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// `value` as JSON text (what zenoh's `insert_json5` takes).
fn json(value: &impl serde::Serialize) -> String {
    serde_json::to_string(value).expect("strings and lists of strings serialise")
}

/// `text` without the source locations zenoh's errors carry (` at /…/src/x.rs:447.`): they
/// tell a user nothing.
pub fn without_source_locations(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find(" at ") {
        let after = &rest[at + 4..];
        let token_end = after.find(char::is_whitespace).unwrap_or(after.len());
        let location = after[..token_end].find(".rs:").map(|i| {
            let digits = after[i + 4..].bytes().take_while(u8::is_ascii_digit).count();
            let end = i + 4 + digits;
            end + usize::from(digits > 0 && after[end..].starts_with('.'))
        });
        match location {
            Some(end) => {
                out.push_str(&rest[..at]);
                rest = &after[end..];
            }
            None => {
                out.push_str(&rest[..at + 4]);
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out.trim_end().to_owned()
}

#[cfg(test)]
mod tests {
    #[test]
    fn zenoh_source_locations_are_taken_out_of_its_errors() {
        let zenoh = "Unable to connect to any of [Single(tcp/127.0.0.1:7999)]!  at \
                     /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-1.10.2/src/\
                     net/runtime/orchestrator.rs:447.";
        assert_eq!(
            super::without_source_locations(zenoh),
            "Unable to connect to any of [Single(tcp/127.0.0.1:7999)]!"
        );
        let nested = "[127.0.0.1:7999: Connection refused (os error 111) at /x/src/tcp.rs:105.] \
                      at /x/src/tcp.rs:133. at /y/unicast.rs:287.";
        assert_eq!(
            super::without_source_locations(nested),
            "[127.0.0.1:7999: Connection refused (os error 111)]"
        );
        let plain = "look at the server at tcp/host:7447";
        assert_eq!(super::without_source_locations(plain), plain, "no location: unchanged");
    }

    use super::*;

    #[test]
    fn bad_endpoints_and_modes_are_named() {
        let opts = SessionOptions { connect: vec!["localhost".into()], ..Default::default() };
        let err = opts.to_config().unwrap_err();
        assert!(err.message.contains("\"localhost\""), "{}", err.message);
        assert!("bridge".parse::<Mode>().unwrap_err().contains("bridge"));
        assert!(SessionOptions::connect_to("tcp/127.0.0.1:7447").to_config().is_ok());
        let missing = SessionOptions {
            zenoh_config: Some("/nonexistent/z.json5".into()),
            ..Default::default()
        };
        let err = missing.to_config().unwrap_err();
        assert!(err.message.contains("/nonexistent/z.json5"), "{}", err.message);
    }

    #[test]
    fn only_loopback_and_unix_sockets_are_local() {
        for local in
            ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447", "udp/127.0.0.2:1"]
        {
            assert!(is_local_endpoint(local), "{local}");
        }
        assert!(is_local_endpoint("unixsock-stream//tmp/fowm/fowm.sock"));
        for exposed in ["tcp/0.0.0.0:7447", "tcp/[::]:0", "tls/robot-pc:7447", "tcp/192.168.1.2:1"]
        {
            assert!(!is_local_endpoint(exposed), "{exposed}");
        }
    }

    #[test]
    fn listening_beyond_loopback_needs_access_control_or_insecure() {
        let exposed = SessionOptions { listen: vec!["tcp/0.0.0.0:0".into()], ..Default::default() };
        let err = exposed.check_exposure(false).unwrap_err();
        assert!(err.message.contains("refusing to listen on tcp/0.0.0.0:0"), "{err}");
        assert!(err.message.contains("--insecure"), "{err}");
        exposed.check_exposure(true).unwrap();
        // A peer or router without endpoints of its own takes zenoh's: every address.
        let router = SessionOptions { mode: Mode::Router, ..Default::default() };
        assert!(router.check_exposure(false).is_err(), "{:?}", router.listen_endpoints());
        let client = SessionOptions { mode: Mode::Client, ..Default::default() };
        client.check_exposure(false).unwrap();
        // With access control on, the listener is the config's to guard.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("acl.json5");
        let acl = "{ access_control: { enabled: true, default_permission: \"deny\", rules: [], \
                   subjects: [], policies: [] } }";
        std::fs::write(&path, acl).unwrap();
        let guarded = SessionOptions { zenoh_config: Some(path), ..exposed };
        guarded.check_exposure(false).unwrap();
    }
}
