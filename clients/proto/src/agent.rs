//! The agent service's messages (`fowm-agent serve`): a program that owns the robot loop asks the
//! agent for actions (`act`), reports what happened (`observe`), reads its progress (`status`) and
//! has it save a checkpoint (`save`). Keys: `{ns}/agent/{agent}/{op}`; see docs/protocol.md.

use crate::array::{Array, FieldSpec};
use crate::message::{EnvOptions, Observation};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The agent service's operations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentOp {
    Act,
    Observe,
    Status,
    Save,
}

impl AgentOp {
    pub const ALL: [AgentOp; 4] = [AgentOp::Act, AgentOp::Observe, AgentOp::Status, AgentOp::Save];

    pub fn as_str(self) -> &'static str {
        match self {
            AgentOp::Act => "act",
            AgentOp::Observe => "observe",
            AgentOp::Status => "status",
            AgentOp::Save => "save",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|op| op.as_str() == name)
    }
}

/// `act`: the action for an observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActRequest {
    pub obs: Observation,
    /// The first step of an episode (the planner starts afresh).
    #[serde(default)]
    pub t0: bool,
    /// Act for evaluation: no exploration noise.
    #[serde(default)]
    pub eval: bool,
    /// The caller's zenoh session id: once its liveliness token `{ns}/client/{owner}` is gone,
    /// the agent may forget the caller's state before it has been idle for the idle timeout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
}

/// Reply to `act`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActReply {
    pub action: Array,
    /// Updates the model that chose it had seen.
    pub updates: u64,
}

/// `observe`: one transition of the caller's episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserveRequest {
    pub obs: Observation,
    pub action: Array,
    pub reward: f64,
    pub next_obs: Observation,
    pub terminated: bool,
    pub truncated: bool,
    /// Whether the step solved the task (the env's `is_success`).
    #[serde(default)]
    pub success: bool,
}

/// Reply to `observe`: the agent's totals after it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserveReply {
    pub steps: u64,
    pub episodes: u64,
}

/// Reply to `status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentStatus {
    pub agent: String,
    pub task: String,
    pub method: String,
    /// Observed transitions and finished episodes.
    pub steps: u64,
    pub episodes: u64,
    /// Updates made (pretraining included), and whether it learns from what it observes.
    pub updates: u64,
    pub learning: bool,
    /// Updates owed to observed data and not made yet: how far learning lags behind the data.
    pub pending_updates: u64,
    /// Success rate of the last (up to) 20 finished episodes; none before the first.
    pub success_rate: Option<f64>,
    /// The last update's losses.
    pub losses: BTreeMap<String, f64>,
    /// Updates not applied: a non-finite loss or gradient, or a non-finite weight after them.
    #[serde(default)]
    pub skipped_updates: u64,
    /// Callers whose state (planner memory, episode in progress) the agent keeps.
    #[serde(default)]
    pub callers: u64,
    /// The contract of its loop: the env options it was trained with (make the env it is
    /// stepped in with these: observation mode, image size, action repeat) ...
    #[serde(default)]
    pub env: EnvOptions,
    /// ... the observation fields `act` and `observe` take ...
    #[serde(default)]
    pub observations: BTreeMap<String, FieldSpec>,
    /// ... and the most agent steps of an episode (its last must be reported truncated).
    #[serde(default)]
    pub max_episode_steps: u32,
}

/// Reply to `save`: where the checkpoint went (the agent's own run folder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaveReply {
    pub path: String,
    pub updates: u64,
}
