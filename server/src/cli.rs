//! The `fowm-server` command line, and the TOML file (`--config`) that can hold the same settings.

use crate::host::HostLimits;
use crate::service::ServerConfig;
use clap::Parser;
use fowm_client::signing;
use fowm_client::{Mode, SessionOptions, SigningKey};
pub use fowm_common::logging::LogFormat;
use fowm_proto::Identity;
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
    /// zenoh_config, max_envs, max_envs_per_client, memory_budget_mib, client_memory_mib,
    /// idle_timeout_s, reap_grace_s, admin_key_file, identity_file, shutdown_deadline_s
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
    /// The most env instances one client holds at once (one account, for requests sent as a
    /// zenoh account: docs/server.md) [default: 64]
    #[arg(long, value_name = "N")]
    pub max_envs_per_client: Option<usize>,
    /// The memory all env instances may take, as estimated from their make options
    /// (about 8 MiB + 3 × image_size² × (frame_stack + 2) bytes each) [default: 8192]
    #[arg(long, value_name = "MIB")]
    pub memory_budget_mib: Option<u64>,
    /// The memory one client's (or account's) env instances may take [default: 2048]
    #[arg(long, value_name = "MIB")]
    pub client_memory_mib: Option<u64>,
    /// Close instances without a request for this many seconds; 0: never [default: 3600]
    #[arg(long, value_name = "SECONDS")]
    pub idle_timeout: Option<f64>,
    /// Close a client's instances once its liveliness token has been gone this long [default: 5]
    #[arg(long, value_name = "SECONDS")]
    pub reap_grace: Option<f64>,
    /// The admin's key file: its holder sees every client's envs in status and sets operator
    /// labels. A public key (`fowm-server keygen`'s ADMIN.pub: the admin signs, nothing secret
    /// crosses the wire), or 32 hex digits (a secret every admin request carries)
    #[arg(long, value_name = "FILE")]
    pub admin_key_file: Option<PathBuf>,
    /// This server's identity key, which seals its replies to signed requests (clients pin its
    /// public key); created (mode 0600) if missing [default: a new key each run]
    #[arg(long, value_name = "FILE")]
    pub identity_file: Option<PathBuf>,
    /// Listen beyond loopback without access control in the zenoh config (refused otherwise:
    /// any machine that reaches the port could serve, drive and close envs)
    #[arg(long)]
    pub insecure: bool,
    /// Seconds shutdown waits for running env work; a second signal exits at once [default: 10]
    #[arg(long, value_name = "SECONDS")]
    pub shutdown_deadline: Option<f64>,
    /// The robot deployment (TOML): allowed controllers and cameras, safety limits, start
    /// positions, vision calibration (docs/real-robot.md) [default: a twin on this machine]
    #[arg(long, value_name = "FILE")]
    pub robot_config: Option<PathBuf>,
    /// Read operator reward labels from this terminal (1/success, 0.5/grasped, 0/fail per line)
    #[arg(long)]
    pub operator_terminal: bool,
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
    /// Serve the xArm controller twin (commands, report streams, side channel) on loopback
    Twin(crate::twin::TwinArgs),
    /// Send the operator's reward label to a server's `operator`-rewarded envs
    Label(LabelArgs),
    /// Look through a robot camera with the vision reward's eyes (frame, masks, decision)
    Calibrate(crate::calibrate::CalibrateArgs),
    /// Make an Ed25519 key pair: FILE (secret, mode 0600) and FILE.pub, for a server's identity
    /// (--identity-file) or its admin (the server takes FILE.pub, the admin's tools FILE)
    Keygen(KeygenArgs),
    /// Print the wire's constants and the task table as the Python module fowm/_wire.py
    PythonConstants,
}

/// `fowm-server keygen`: a new identity key pair.
#[derive(Debug, Clone, clap::Args)]
pub struct KeygenArgs {
    /// Where to write the secret key (its public key goes to FILE.pub); never overwritten
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// Writes a new key pair as `args` say; the summary names both files and the public key.
pub fn keygen(args: &KeygenArgs) -> Result<String, String> {
    let key = fowm_client::SigningKey::generate();
    key.write_new(&args.out)?;
    let public = fowm_client::signing::public_path_of(&args.out);
    Ok(format!(
        "wrote {} (secret, mode 0600) and {} (public key {})",
        args.out.display(),
        public.display(),
        key.public()
    ))
}

/// `fowm-server label`: one operator label.
#[derive(Debug, Clone, clap::Args)]
pub struct LabelArgs {
    /// 1 (or success), 0.5 (grasped), 0 (fail)
    pub label: String,
    /// The server to label for
    #[arg(long)]
    pub server: String,
    /// The arm whose episode it labels (host:port); needed when the server has several
    #[arg(long, value_name = "HOST:PORT")]
    pub controller: Option<String>,
    #[command(flatten)]
    pub network: ListArgs,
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
    /// The admin's key file: the secret key `fowm-server keygen` wrote (requests are signed with
    /// it), or the 32 hex digits of a secret admin key (`label` needs it; `list` takes none)
    #[arg(long, value_name = "FILE")]
    pub admin_key_file: Option<PathBuf>,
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
    max_envs_per_client: Option<usize>,
    memory_budget_mib: Option<u64>,
    client_memory_mib: Option<u64>,
    idle_timeout_s: Option<f64>,
    reap_grace_s: Option<f64>,
    admin_key_file: Option<PathBuf>,
    identity_file: Option<PathBuf>,
    shutdown_deadline_s: Option<f64>,
    robot_config: Option<PathBuf>,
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
        let seconds = |flag: Option<f64>, in_file_value: Option<f64>, default: f64, name: &str| {
            let value = flag.or(in_file_value).unwrap_or(default);
            match value.is_finite() && value >= 0.0 {
                true => Ok(value),
                false => {
                    Err(format!("{} = {value} must be a number of seconds >= 0", in_file(name)))
                }
            }
        };
        let idle_timeout_s =
            seconds(self.idle_timeout, file.idle_timeout_s, 3600.0, "idle timeout")?;
        let reap_grace_s = seconds(self.reap_grace, file.reap_grace_s, 5.0, "reap grace")?;
        let deadline_s =
            seconds(self.shutdown_deadline, file.shutdown_deadline_s, 10.0, "shutdown deadline")?;
        let defaults = HostLimits::default();
        let mib = |flag: Option<u64>, in_file_value: Option<u64>, default: u64| {
            flag.or(in_file_value).map_or(default, |m| m.saturating_mul(1 << 20))
        };
        let limits = HostLimits {
            max_envs: self.max_envs.or(file.max_envs).unwrap_or(defaults.max_envs),
            max_envs_per_client: self
                .max_envs_per_client
                .or(file.max_envs_per_client)
                .unwrap_or(defaults.max_envs_per_client),
            memory_budget: mib(
                self.memory_budget_mib,
                file.memory_budget_mib,
                defaults.memory_budget,
            ),
            client_memory_budget: mib(
                self.client_memory_mib,
                file.client_memory_mib,
                defaults.client_memory_budget,
            ),
            idle_timeout: (idle_timeout_s > 0.0).then(|| Duration::from_secs_f64(idle_timeout_s)),
            reap_grace: Duration::from_secs_f64(reap_grace_s),
            ..defaults
        };
        limits.validate().map_err(|e| in_file(&e.message))?;
        let base = self.config.as_deref().and_then(Path::parent).unwrap_or(Path::new(""));
        let admin_key_file = self
            .admin_key_file
            .clone()
            .or_else(|| file.admin_key_file.as_ref().map(|p| base.join(p)));
        let admin = admin_key_file.as_deref().map(read_admin).transpose()?;
        let identity_file = self
            .identity_file
            .clone()
            .or_else(|| file.identity_file.as_ref().map(|p| base.join(p)));
        let identity = identity_file
            .as_deref()
            .map(|path| SigningKey::read_or_create(path, "the server's identity key"))
            .transpose()?;
        let robot_config =
            self.robot_config.clone().or_else(|| file.robot_config.as_ref().map(|p| base.join(p)));
        if let Some(path) = &robot_config {
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("cannot read the robot config {}: {e}", path.display()))?;
            let robot = fowm_envs::real::RobotConfig::from_toml(&text)
                .map_err(|e| format!("{}: {}", path.display(), e.message))?;
            fowm_envs::real::configure(robot).map_err(|e| e.message)?;
        }
        let session = SessionOptions {
            mode,
            listen,
            connect: pick(&self.connect, &file.connect),
            multicast_scouting: self.multicast_scouting || file.multicast_scouting.unwrap_or(false),
            zenoh_config,
            settings: Vec::new(),
        };
        session.check_exposure(self.insecure).map_err(|e| e.message)?;
        Ok(ServerConfig {
            session,
            namespace: self
                .namespace
                .clone()
                .or(file.namespace)
                .unwrap_or_else(|| fowm_proto::DEFAULT_NAMESPACE.to_owned()),
            name: self.name.clone().or(file.name).unwrap_or_else(default_name),
            limits,
            admin,
            identity,
            shutdown_deadline: Duration::from_secs_f64(deadline_s),
        })
    }
}

/// The admin a server trusts, from `path`: a public key file (or the secret key file beside it)
/// for a signing admin, else 32 hex digits of a secret admin key.
pub fn read_admin(path: &Path) -> Result<Identity, String> {
    signing::read_trusted_identity(path, "the admin key")
}

/// `client` acting as the admin of the file `path`.
pub fn as_admin(client: fowm_client::Client, path: &Path) -> Result<fowm_client::Client, String> {
    signing::acting_as(client, path, "the admin key")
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

impl ListArgs {
    /// A client session as these flags say (with the admin key when one is given).
    fn client(&self) -> Result<fowm_client::Client, String> {
        let connect = if self.connect.is_empty() {
            vec![DEFAULT_LISTEN.to_owned()]
        } else {
            self.connect.clone()
        };
        let options = SessionOptions {
            mode: Mode::Client,
            connect,
            zenoh_config: self.zenoh_config.clone(),
            ..Default::default()
        };
        let client = fowm_client::Client::open(&options, &self.namespace)
            .map_err(|e| e.to_string())?
            .with_timeout(Duration::from_secs_f64(self.timeout));
        match &self.admin_key_file {
            Some(path) => as_admin(client, path),
            None => Ok(client),
        }
    }
}

/// `fowm-server list`: one line per server, its tasks and its load.
pub fn list(args: &ListArgs) -> Result<String, String> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        return Err(format!("--timeout {} must be a positive number of seconds", args.timeout));
    }
    if args.admin_key_file.is_some() {
        // Every announced server would get it, fake ones included, and the listing needs none.
        return Err("list sends no admin key (every announced server would receive it, fake ones \
                    included): leave out --admin-key-file"
            .into());
    }
    let client = args.client()?;
    let (servers, silent) = client.list().map_err(|e| e.to_string())?;
    if servers.is_empty() && silent.is_empty() {
        return Ok(format!("no fowm servers in namespace {:?}", args.namespace));
    }
    let mut out = String::new();
    for (info, status) in servers {
        let load = match status {
            Ok(s) => format!(
                "{} envs (max {}), {} steps, up {:.0} s",
                s.hosted, s.max_envs, s.steps, s.uptime_s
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
    for (server, e) in silent {
        out += &format!("{server}  not answering: {e}\n");
    }
    Ok(out.trim_end().to_owned())
}

/// `fowm-server label`: sends one label with the admin key.
pub fn label(args: &LabelArgs) -> Result<String, String> {
    let label =
        fowm_envs::real::reward::OperatorBoard::parse(&args.label).map_err(|e| e.message)?;
    if args.network.admin_key_file.is_none() {
        return Err("labels need the server's admin key: pass --admin-key-file".into());
    }
    let client = args.network.client()?;
    client.label(&args.server, label, args.controller.as_deref()).map_err(|e| e.to_string())?;
    Ok(format!("label {label} sent to {}", args.server))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_argument_has_help_text() {
        use clap::CommandFactory;
        fowm_common::cli::assert_every_argument_has_help(&Cli::command());
    }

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
        // The zenoh config file is read at once (its endpoints are checked before serving).
        let zenoh = "{ listen: { endpoints: [\"tcp/127.0.0.1:0\"] } }";
        std::fs::write(dir.path().join("z.json5"), zenoh).unwrap();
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
        let err = parse(&["--reap-grace", "nan"]).config().unwrap_err();
        assert!(err.contains("reap grace"), "{err}");
        std::fs::write(&path, "not-a-key\n").unwrap();
        let err = parse(&["--admin-key-file", path.to_str().unwrap()]).config().unwrap_err();
        assert!(err.contains("admin key file") && !err.contains("not-a-key"), "{err}");
        let err = parse(&["--config", "/nonexistent.toml"]).config().unwrap_err();
        assert!(err.contains("/nonexistent.toml"), "{err}");
    }
}
