//! A run folder's description: what the run is ([`RunInfo`], RUN/run.toml) and its hyperparameters
//! (RUN/config.toml), written atomically and read back typed.

use crate::config::Config;
use crate::method::Method;
use anyhow::Context;
use fowm_data::FieldSpec;
use fowm_envs::{EnvOptions, ObsMode};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What a run is, besides its hyperparameters (RUN/run.toml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    pub task: String,
    pub method: Method,
    pub dataset: Option<PathBuf>,
    pub seed: u64,
    pub obs_mode: ObsMode,
    pub observations: BTreeMap<String, FieldSpec>,
    pub action_dim: i64,
    /// Where the run's starting weights came from (`train --init-from`; none: initialised).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<InitFrom>,
}

/// The checkpoint a run started from (`train --init-from`) and what it took of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitFrom {
    /// The checkpoint file.
    pub checkpoint: PathBuf,
    /// Its SHA-256 (hex): a run resumed before its first checkpoint starts from it again only if
    /// the file is unchanged.
    pub sha256: String,
    /// The source run's task, method and seed (from its run.toml).
    pub task: String,
    pub method: Method,
    pub seed: u64,
    /// Whether the optimisers' state was taken too.
    pub optimiser: bool,
    /// The tensors that kept their initialisation (`--init-partial`), with why.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fresh: Vec<String>,
}

impl RunInfo {
    /// The env options the run's agent observes with.
    pub fn env_options(&self, config: &Config) -> EnvOptions {
        EnvOptions {
            obs: self.obs_mode,
            image_size: config.img_size,
            action_repeat: config.action_repeat,
            frame_stack: 1,
            robot: Default::default(),
        }
    }
}

/// Writes RUN/run.toml and RUN/config.toml, each atomically.
pub fn write_run(dir: &Path, info: &RunInfo, config: &Config) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let info = toml::to_string(info).context("cannot describe the run")?;
    fowm_common::write_atomically(&dir.join("config.toml"), config.to_toml().as_bytes())?;
    fowm_common::write_atomically(&dir.join("run.toml"), info.as_bytes())
}

/// One invocation on a run folder: what made it, where and when.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Invocation {
    /// fowm's version.
    pub version: String,
    /// The git commit checked out when the binary was built (`unknown` outside a repository).
    pub commit: String,
    /// The full command line.
    pub command: String,
    pub device: String,
    /// libtorch's CPU threads (absent in runs from before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threads: Option<usize>,
    /// Start time, RFC 3339 (UTC).
    pub started: String,
}

impl Invocation {
    /// This process's invocation, now, on `device` with `threads` CPU threads.
    pub fn now(device: String, threads: usize) -> Self {
        Self {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            commit: env!("FOWM_SOURCE_COMMIT").to_owned(),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            device,
            threads: Some(threads),
            started: humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string(),
        }
    }
}

/// Appends `invocation` to RUN/provenance.toml (one `[[invocation]]` per train or resume).
pub fn record_invocation(dir: &Path, invocation: Invocation) -> anyhow::Result<()> {
    #[derive(serde::Serialize, serde::Deserialize, Default)]
    struct Provenance {
        #[serde(default)]
        invocation: Vec<Invocation>,
    }
    let path = dir.join("provenance.toml");
    let mut provenance: Provenance = match std::fs::read_to_string(&path) {
        Ok(text) => toml::from_str(&text).with_context(|| format!("{}", path.display()))?,
        Err(_) => Provenance::default(),
    };
    provenance.invocation.push(invocation);
    let text = toml::to_string(&provenance).context("cannot describe the run's provenance")?;
    fowm_common::write_atomically(&path, text.as_bytes())
}

/// Reads RUN/run.toml and RUN/config.toml.
pub fn read_run(dir: &Path) -> anyhow::Result<(RunInfo, Config)> {
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))
    };
    let info: RunInfo = toml::from_str(&read("run.toml")?)
        .with_context(|| format!("{}/run.toml", dir.display()))?;
    let config =
        Config::from_toml(&read("config.toml")?, &format!("{}/config.toml", dir.display()))?;
    Ok((info, config))
}
