//! The `fowm-server` command line.

use crate::service::ServerConfig;
use clap::Parser;
use fowm_client::{Mode, SessionOptions};

/// The endpoint a server listens on when none is given.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Host fowm environments over zenoh.
#[derive(Debug, Parser)]
#[command(name = "fowm-server", version, args_conflicts_with_subcommands = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Endpoint to listen on (repeatable) [default: tcp/127.0.0.1:7447, unless --mode client]
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. a zenoh router (repeatable)
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// zenoh mode: peer, client or router
    #[arg(long, default_value = "peer", value_parser = parse_mode)]
    pub mode: Mode,
    /// Key-expression prefix, so that several deployments can share a zenoh network
    #[arg(long, default_value = fowm_proto::DEFAULT_NAMESPACE, value_name = "PREFIX")]
    pub namespace: String,
    /// This server's name in the namespace [default: HOSTNAME-PID]
    #[arg(long)]
    pub name: Option<String>,
    /// Find peers by UDP multicast scouting
    #[arg(long)]
    pub multicast_scouting: bool,
}

/// Subcommands; without one, the server serves.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Render a task's first frame (.png) or a scripted-expert episode (.gif)
    Render(crate::snapshot::RenderArgs),
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    s.parse()
}

impl Cli {
    /// The server configuration the flags describe.
    pub fn config(&self) -> ServerConfig {
        let listen = if self.listen.is_empty() && self.mode != Mode::Client {
            vec![DEFAULT_LISTEN.to_owned()]
        } else {
            self.listen.clone()
        };
        ServerConfig {
            session: SessionOptions {
                mode: self.mode,
                listen,
                connect: self.connect.clone(),
                multicast_scouting: self.multicast_scouting,
            },
            namespace: self.namespace.clone(),
            name: self.name.clone().unwrap_or_else(default_name),
        }
    }
}

/// `HOSTNAME-PID`, with characters that may not appear in a key chunk replaced by `_`.
pub fn default_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "fowm".to_owned());
    let host: String =
        host.trim().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).collect();
    format!("{host}-{}", std::process::id())
}
