//! Where envs run: in-process, or on a fowm server reached over zenoh; [`EnvMaker`] makes them
//! and holds the server connection they share.

use anyhow::Context;
use fowm_envs::{Env, EnvOptions, RobotOptions};
use std::path::PathBuf;

/// Where the envs run.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvSource {
    InProcess,
    /// A fowm server reached through a zenoh endpoint, in a namespace, optionally with a native
    /// zenoh config file (credentials, TLS).
    Remote {
        endpoint: String,
        namespace: String,
        zenoh_config: Option<PathBuf>,
        /// The servers to use, by name; empty: every server alive in the namespace.
        servers: Vec<String>,
    },
}

/// The command-line flags that choose an [`EnvSource`].
#[derive(Clone, Debug, clap::Args)]
pub struct EnvArgs {
    /// Run the envs on a fowm server reached at this zenoh endpoint (e.g. tcp/127.0.0.1:7447)
    #[arg(long)]
    pub connect: Option<String>,
    /// Key namespace of the server (with --connect)
    #[arg(long, default_value = fowm_proto::DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// A native zenoh config file (JSON5) for the connection, e.g. with credentials (with --connect)
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// A robot option of the `real/` tasks (repeatable): controller=HOST:PORT, camera=DEVICE|twin,
    /// reward=twin|vision|operator, side_channel=HOST:PORT
    #[arg(long = "robot", value_name = "KEY=VALUE", value_parser = parse_robot_option)]
    pub robot: Vec<(String, String)>,
    /// Use this server (repeatable; with --connect) [default: every server in the namespace]
    #[arg(long = "server", value_name = "NAME")]
    pub servers: Vec<String>,
}

fn parse_robot_option(text: &str) -> Result<(String, String), String> {
    let (key, value) = text.split_once('=').ok_or_else(|| format!("{text:?} is not KEY=VALUE"))?;
    match key {
        "controller" | "camera" | "reward" | "side_channel" => {
            Ok((key.to_owned(), value.to_owned()))
        }
        other => {
            Err(format!("unknown robot option {other:?}: controller, camera, reward, side_channel"))
        }
    }
}

impl EnvArgs {
    /// The robot options the `--robot` flags give.
    pub fn robot_options(&self) -> RobotOptions {
        let mut robot = RobotOptions::default();
        for (key, value) in &self.robot {
            let field = match key.as_str() {
                "controller" => &mut robot.controller,
                "camera" => &mut robot.camera,
                "reward" => &mut robot.reward,
                _ => &mut robot.side_channel,
            };
            *field = Some(value.clone());
        }
        robot
    }

    pub fn source(&self) -> EnvSource {
        match &self.connect {
            Some(endpoint) => EnvSource::Remote {
                endpoint: endpoint.clone(),
                namespace: self.namespace.clone(),
                zenoh_config: self.zenoh_config.clone(),
                servers: self.servers.clone(),
            },
            None => EnvSource::InProcess,
        }
    }
}

/// Makes envs where its source says; remote envs share its one client session.
pub struct EnvMaker {
    source: EnvSource,
    client: Option<fowm_client::Client>,
    /// Options for the `real/` tasks' envs whose make options name none.
    robot: RobotOptions,
}

impl EnvMaker {
    /// Opens the client session a remote source needs (none for in-process envs).
    pub fn connect(source: &EnvSource) -> anyhow::Result<Self> {
        let client = match source {
            EnvSource::Remote { endpoint, namespace, zenoh_config, .. } => {
                let options = fowm_client::SessionOptions {
                    zenoh_config: zenoh_config.clone(),
                    ..fowm_client::SessionOptions::connect_to(endpoint)
                };
                Some(fowm_client::Client::open(&options, namespace).with_context(|| {
                    format!(
                        "no fowm-server answered at {endpoint} (namespace {namespace}; is one \
                         running there? `fowm-server --listen {endpoint}` starts one)"
                    )
                })?)
            }
            EnvSource::InProcess => None,
        };
        Ok(Self { source: source.clone(), client, robot: RobotOptions::default() })
    }

    /// Makes the `real/` tasks' envs with `robot` (where the make options name none).
    pub fn with_robot(mut self, robot: RobotOptions) -> Self {
        self.robot = robot;
        self
    }

    /// `options` with this maker's robot options for a `real/` task that names none.
    fn options_for(&self, task: &str, options: &EnvOptions) -> EnvOptions {
        let mut options = options.clone();
        if task.starts_with("real/") && options.robot.is_empty() {
            options.robot = self.robot.clone();
        }
        options
    }

    /// `n` envs of `task`: remote ones spread round-robin over every server alive in the
    /// namespace (by name), in-process ones here.
    pub fn make_spread(
        &self,
        task: &str,
        options: &EnvOptions,
        n: usize,
    ) -> anyhow::Result<Vec<Box<dyn Env>>> {
        let Some(client) = &self.client else {
            return (0..n).map(|_| self.make(task, options)).collect();
        };
        let servers = match self.listed_servers() {
            [] => client.servers().map_err(|e| anyhow::anyhow!("{e}"))?,
            listed => listed.to_vec(),
        };
        let options = self.options_for(task, options);
        (0..n)
            .map(|i| match servers.get(i % servers.len().max(1)) {
                Some(server) => match client.make_with(Some(server), task, &options) {
                    Ok(env) => Ok(Box::new(env) as Box<dyn Env>),
                    // A server that is listed but does not make it: any other will do.
                    Err(_) => self.make(task, &options),
                },
                None => self.make(task, &options),
            })
            .collect()
    }

    /// Whether an env's error says its server is gone (unreachable, timed out, or restarted and
    /// without the instance), so that the env may be made again on another server.
    pub fn server_gone(error: &anyhow::Error) -> bool {
        use fowm_envs::ErrorCode::{Timeout, Unavailable, UnknownEnv};
        error
            .chain()
            .filter_map(|cause| cause.downcast_ref::<fowm_envs::Error>())
            .any(|e| matches!(e.code, Unavailable | Timeout | UnknownEnv))
    }

    /// The servers the source names (empty: any).
    fn listed_servers(&self) -> &[String] {
        match &self.source {
            EnvSource::Remote { servers, .. } => servers,
            EnvSource::InProcess => &[],
        }
    }

    /// Makes one env of `task`: remote, on the first listed server that makes it (any server
    /// when none is listed).
    pub fn make(&self, task: &str, options: &EnvOptions) -> anyhow::Result<Box<dyn Env>> {
        let options = &self.options_for(task, options);
        match (&self.source, &self.client) {
            (EnvSource::Remote { endpoint, .. }, Some(client)) => {
                let listed = self.listed_servers();
                if listed.is_empty() {
                    return Ok(Box::new(client.make_with(None, task, options).with_context(
                        || format!("cannot make {task} on the server at {endpoint}"),
                    )?));
                }
                let mut failures = Vec::new();
                for server in listed {
                    match client.make_with(Some(server), task, options) {
                        Ok(env) => return Ok(Box::new(env)),
                        Err(e) => failures.push(format!("{server}: {e}")),
                    }
                }
                anyhow::bail!("cannot make {task} on any listed server ({})", failures.join("; "))
            }
            _ => fowm_envs::make_with(task, options).with_context(|| format!("cannot make {task}")),
        }
    }
}
