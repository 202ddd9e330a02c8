//! The `fowm-server` command line, and the TOML file (`--config`) that can hold the same settings.

use crate::host::HostLimits;
use crate::service::ServerConfig;
use clap::Parser;
pub use fowm_client::logging::LogFormat;
use fowm_client::{Mode, SessionOptions};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The endpoint a server listens on when none is given.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Host fowm environments over zenoh.
#[derive(Debug, Parser)]
#[command(name = "fowm-server", version, args_conflicts_with_subcommands = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub serve: ServeArgs,
}

/// How to serve. Flags override the `--config` file; the file overrides the defaults.
#[derive(Debug, Default, clap::Args)]
pub struct ServeArgs {
    /// TOML file with any of: mode, listen, connect, namespace, name, multicast_scouting,
    /// zenoh_config, max_envs, idle_timeout_s
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Endpoint to listen on (repeatable) [default: tcp/127.0.0.1:7447, unless --mode client or
    /// --zenoh-config]
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. a zenoh router (repeatable)
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// zenoh mode: peer, client or router [default: peer]
    #[arg(long, value_parser = parse_mode)]
    pub mode: Option<Mode>,
    /// Key-expression prefix, so that several deployments can share a zenoh network [default: fowm]
    #[arg(long, value_name = "PREFIX")]
    pub namespace: Option<String>,
    /// This server's name in the namespace [default: HOSTNAME-PID]
    #[arg(long)]
    pub name: Option<String>,
    /// Find peers by UDP multicast scouting
    #[arg(long)]
    pub multicast_scouting: bool,
    /// A native zenoh config file (JSON5) to start from: TLS, user/password auth, access control
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// The most env instances this server hosts at once [default: 256]
    #[arg(long, value_name = "N")]
    pub max_envs: Option<usize>,
    /// Close instances without a request for this many seconds; 0: never [default: 3600]
    #[arg(long, value_name = "SECONDS")]
    pub idle_timeout: Option<f64>,
    /// Log lines on stderr as text or as one JSON object each (levels: FOWM_LOG, e.g. debug)
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// Subcommands; without one, the server serves.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Render a task's first frame (.png) or a scripted-expert episode (.gif)
    Render(crate::snapshot::RenderArgs),
    /// List the fowm servers on the network, with their tasks and load
    List(ListArgs),
}

/// Where to look for servers.
#[derive(Debug, Clone, clap::Args)]
pub struct ListArgs {
    /// Endpoint to connect to (a server or a router; repeatable) [default: tcp/127.0.0.1:7447]
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Namespace to list
    #[arg(long, default_value = fowm_proto::DEFAULT_NAMESPACE, value_name = "PREFIX")]
    pub namespace: String,
    /// A native zenoh config file (JSON5), e.g. with credentials
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Seconds to wait for answers
    #[arg(long, default_value_t = 2.0)]
    pub timeout: f64,
}

/// The `--config` file: the same settings as the flags.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    mode: Option<String>,
    listen: Option<Vec<String>>,
    connect: Option<Vec<String>>,
    namespace: Option<String>,
    name: Option<String>,
    multicast_scouting: Option<bool>,
    zenoh_config: Option<PathBuf>,
    max_envs: Option<usize>,
    idle_timeout_s: Option<f64>,
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    s.parse()
}

impl ServeArgs {
    /// The server configuration the flags and the `--config` file describe.
    pub fn config(&self) -> Result<ServerConfig, String> {
        let file = match &self.config {
            Some(path) => read_file_config(path)?,
            None => FileConfig::default(),
        };
        let in_file = |what: &str| match &self.config {
            Some(path) => format!("{what} in {}", path.display()),
            None => what.to_owned(),
        };
        let mode = match (self.mode, &file.mode) {
            (Some(mode), _) => mode,
            (None, Some(text)) => text.parse().map_err(|e| format!("{}: {e}", in_file("mode")))?,
            (None, None) => Mode::Peer,
        };
        // A relative zenoh_config in the file is relative to the file.
        let zenoh_config = self.zenoh_config.clone().or_else(|| {
            let base = self.config.as_deref().and_then(Path::parent).unwrap_or(Path::new(""));
            file.zenoh_config.as_ref().map(|p| base.join(p))
        });
        let pick = |flags: &Vec<String>, from_file: &Option<Vec<String>>| {
            if flags.is_empty() {
                from_file.clone().unwrap_or_default()
            } else {
                flags.clone()
            }
        };
        let mut listen = pick(&self.listen, &file.listen);
        if listen.is_empty() && mode != Mode::Client && zenoh_config.is_none() {
            listen = vec![DEFAULT_LISTEN.to_owned()];
        }
        let idle_timeout_s = self.idle_timeout.or(file.idle_timeout_s).unwrap_or(3600.0);
        if !(idle_timeout_s.is_finite() && idle_timeout_s >= 0.0) {
            return Err(format!(
                "{} = {idle_timeout_s} must be a number of seconds >= 0",
                in_file("idle timeout")
            ));
        }
        let max_envs = self.max_envs.or(file.max_envs).unwrap_or(HostLimits::default().max_envs);
        if max_envs == 0 {
            return Err(format!("{} must be at least 1", in_file("max_envs")));
        }
        Ok(ServerConfig {
            session: SessionOptions {
                mode,
                listen,
                connect: pick(&self.connect, &file.connect),
                multicast_scouting: self.multicast_scouting
                    || file.multicast_scouting.unwrap_or(false),
                zenoh_config,
            },
            namespace: self
                .namespace
                .clone()
                .or(file.namespace)
                .unwrap_or_else(|| fowm_proto::DEFAULT_NAMESPACE.to_owned()),
            name: self.name.clone().or(file.name).unwrap_or_else(default_name),
            limits: HostLimits {
                max_envs,
                idle_timeout: (idle_timeout_s > 0.0)
                    .then(|| Duration::from_secs_f64(idle_timeout_s)),
            },
        })
    }
}

fn read_file_config(path: &Path) -> Result<FileConfig, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read --config {}: {e}", path.display()))?;
    toml::from_str(&text).map_err(|e| format!("--config {}: {e}", path.display()))
}

/// `HOSTNAME-PID`, with characters that may not appear in a key chunk replaced by `_`.
pub fn default_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "fowm".to_owned());
    let host: String = host
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' })
        .collect();
    format!("{host}-{}", std::process::id())
}

/// `fowm-server list`: one line per server, its tasks and its load.
pub fn list(args: &ListArgs) -> Result<String, String> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        return Err(format!("--timeout {} must be a positive number of seconds", args.timeout));
    }
    let connect = if args.connect.is_empty() {
        vec![DEFAULT_LISTEN.to_owned()]
    } else {
        args.connect.clone()
    };
    let options = SessionOptions {
        mode: Mode::Client,
        connect,
        zenoh_config: args.zenoh_config.clone(),
        ..Default::default()
    };
    let client = fowm_client::Client::open(&options, &args.namespace)
        .map_err(|e| e.to_string())?
        .with_timeout(Duration::from_secs_f64(args.timeout));
    let servers = client.list().map_err(|e| e.to_string())?;
    if servers.is_empty() {
        return Ok(format!("no fowm servers in namespace {:?}", args.namespace));
    }
    let mut out = String::new();
    for (info, status) in servers {
        let load = match status {
            Ok(s) => format!(
                "{} envs (max {}), {} steps, up {:.0} s",
                s.envs.len(),
                s.max_envs,
                s.steps,
                s.uptime_s
            ),
            Err(e) => format!("status unavailable: {e}"),
        };
        out += &format!(
            "{}  protocol {}  {load}\n  tasks: {}\n",
            info.server,
            info.version,
            info.tasks.join(" ")
        );
    }
    Ok(out.trim_end().to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> ServeArgs {
        let mut argv = vec!["fowm-server"];
        argv.extend(args);
        Cli::try_parse_from(argv).unwrap().serve
    }

    #[test]
    fn flags_override_the_file_which_overrides_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("server.toml");
        std::fs::write(
            &path,
            "namespace = \"lab\"\nmax_envs = 4\nidle_timeout_s = 0\nzenoh_config = \"z.json5\"\n",
        )
        .unwrap();
        let config =
            parse(&["--config", path.to_str().unwrap(), "--max-envs", "8"]).config().unwrap();
        assert_eq!(config.namespace, "lab");
        assert_eq!(config.limits.max_envs, 8);
        assert_eq!(config.limits.idle_timeout, None);
        assert_eq!(
            config.session.zenoh_config.as_deref(),
            Some(dir.path().join("z.json5").as_path())
        );
        assert!(config.session.listen.is_empty(), "a zenoh config file brings its own endpoints");
        let defaults = parse(&[]).config().unwrap();
        assert_eq!(defaults.session.listen, vec![DEFAULT_LISTEN.to_owned()]);
        assert_eq!(defaults.limits, HostLimits::default());
    }

    #[test]
    fn bad_files_and_values_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("server.toml");
        std::fs::write(&path, "max_env = 4\n").unwrap();
        let err = parse(&["--config", path.to_str().unwrap()]).config().unwrap_err();
        assert!(err.contains("max_env") && err.contains("server.toml"), "{err}");
        std::fs::write(&path, "mode = \"bridge\"\n").unwrap();
        let err = parse(&["--config", path.to_str().unwrap()]).config().unwrap_err();
        assert!(err.contains("bridge") && err.contains("mode in"), "{err}");
        let err = parse(&["--idle-timeout=-1"]).config().unwrap_err();
        assert!(err.contains("idle timeout"), "{err}");
        let err = parse(&["--max-envs", "0"]).config().unwrap_err();
        assert!(err.contains("max_envs"), "{err}");
        let err = parse(&["--config", "/nonexistent.toml"]).config().unwrap_err();
        assert!(err.contains("/nonexistent.toml"), "{err}");
    }
}
