//! Where envs run: in-process, or on a fowm server reached over zenoh; [`EnvMaker`] makes them
//! and holds the server connection they share.

use anyhow::Context;
use fowm_envs::{Env, EnvOptions};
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
}

impl EnvArgs {
    pub fn source(&self) -> EnvSource {
        match &self.connect {
            Some(endpoint) => EnvSource::Remote {
                endpoint: endpoint.clone(),
                namespace: self.namespace.clone(),
                zenoh_config: self.zenoh_config.clone(),
            },
            None => EnvSource::InProcess,
        }
    }
}

/// Makes envs where its source says; remote envs share its one client session.
pub struct EnvMaker {
    source: EnvSource,
    client: Option<fowm_client::Client>,
}

impl EnvMaker {
    /// Opens the client session a remote source needs (none for in-process envs).
    pub fn connect(source: &EnvSource) -> anyhow::Result<Self> {
        let client = match source {
            EnvSource::Remote { endpoint, namespace, zenoh_config } => {
                let options = fowm_client::SessionOptions {
                    zenoh_config: zenoh_config.clone(),
                    ..fowm_client::SessionOptions::connect_to(endpoint)
                };
                Some(
                    fowm_client::Client::open(&options, namespace)
                        .with_context(|| format!("cannot reach a fowm server at {endpoint}"))?,
                )
            }
            EnvSource::InProcess => None,
        };
        Ok(Self { source: source.clone(), client })
    }

    /// Makes one env of `task`.
    pub fn make(&self, task: &str, options: &EnvOptions) -> anyhow::Result<Box<dyn Env>> {
        match (&self.source, &self.client) {
            (EnvSource::Remote { endpoint, .. }, Some(client)) => Ok(Box::new(
                client
                    .make_with(None, task, options)
                    .with_context(|| format!("cannot make {task} on the server at {endpoint}"))?,
            )),
            _ => fowm_envs::make_with(task, options).with_context(|| format!("cannot make {task}")),
        }
    }
}
