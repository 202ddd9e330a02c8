//! Which algorithm learns (`--method`), and the config preset each brings (agent/configs/methods/):
//! FOWM, TD-MPC from scratch (with the original TD-MPC's schedules and seed steps), TD-MPC
//! pretrained naively on the offline data, and IQL (the paper's grid-searched values on xArm).

use crate::config::Config;

/// Which algorithm learns (`--method`; recorded in the run's run.toml).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Offline pretraining then online finetuning: Q ← r + γV(z′), expectile V, AWR π,
    /// uncertainty-penalised planning, balanced sampling.
    Fowm,
    /// TD-MPC from scratch: no offline phase; the original TD-MPC's std and horizon schedules and
    /// 5000 random seed steps.
    Tdmpc,
    /// TD-MPC pretrained naively on the offline data, then finetuned unchanged.
    TdmpcOffline,
    /// IQL, model-free, acting with its policy: expectile 0.95 and β = 10 on xArm (the paper's
    /// grid search), the task preset's on D4RL.
    Iql,
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Fowm => "fowm",
            Method::Tdmpc => "tdmpc",
            Method::TdmpcOffline => "tdmpc-offline",
            Method::Iql => "iql",
        }
    }

    /// Whether the method pretrains on, and keeps sampling, offline data.
    pub fn uses_offline_data(self) -> bool {
        self != Method::Tdmpc
    }

    /// Whether it acts by planning (else with its policy).
    pub fn plans(self) -> bool {
        self != Method::Iql
    }

    /// The planner's λ: the config's for FOWM, 0 (TD-MPC's planner) otherwise.
    pub fn uncertainty_cost(self, config: &Config) -> f64 {
        if self == Method::Fowm {
            config.uncertainty_cost
        } else {
            0.0
        }
    }
}

impl Method {
    /// The method's config preset on `task`, layered over the task's (TOML text). IQL's is the
    /// paper's grid search on xArm, so it applies to the xArm tasks; elsewhere IQL keeps the
    /// task preset's expectile and β (the D4RL presets' are the IQL paper's: 0.7 and 3 on the
    /// hopper, 0.9 and 10 on AntMaze).
    pub fn preset(self, task: &str) -> &'static str {
        match self {
            Method::Fowm => include_str!("../../configs/methods/fowm.toml"),
            Method::Tdmpc => include_str!("../../configs/methods/tdmpc.toml"),
            Method::TdmpcOffline => include_str!("../../configs/methods/tdmpc-offline.toml"),
            Method::Iql if task.starts_with("xarm/") || task.starts_with("real/") => {
                include_str!("../../configs/methods/iql.toml")
            }
            Method::Iql => "",
        }
    }
}
