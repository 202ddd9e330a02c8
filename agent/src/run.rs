//! A run folder's description: what the run is ([`RunInfo`], RUN/run.toml) and its hyperparameters
//! (RUN/config.toml), written atomically and read back typed.

use crate::config::Config;
use crate::learner::{Learner, Method};
use crate::model::{ObsSpec, Told};
use anyhow::Context;
use fowm_data::FieldSpec;
use fowm_envs::{EnvOptions, ObsMode};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::Device;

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

    /// A fresh learner (online model and target) for this run, seeded with its seed.
    pub fn learner(&self, config: &Config, device: Device) -> anyhow::Result<Learner> {
        let spec = ObsSpec::from_fields(&self.observations)?;
        tch::manual_seed(self.seed as i64);
        let model = Told::new(&spec, self.action_dim, config, device)?;
        let target = Told::new(&spec, self.action_dim, config, device)?;
        Ok(Learner::new(self.method, config.clone(), model, target, self.seed))
    }
}

/// Writes RUN/run.toml and RUN/config.toml, each atomically.
pub fn write_run(dir: &Path, info: &RunInfo, config: &Config) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let info = toml::to_string(info).context("cannot describe the run")?;
    fowm_data::write_atomically(&dir.join("config.toml"), config.to_toml().as_bytes())?;
    fowm_data::write_atomically(&dir.join("run.toml"), info.as_bytes())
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
