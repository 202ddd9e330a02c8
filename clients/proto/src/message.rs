//! Request and reply bodies. Each is a MessagePack map with named fields; see docs/protocol.md.

use crate::array::Array;
use crate::space::Space;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// An observation: one named array per observation key (`"state"`, `"rgb"`, ...).
///
/// A Box observation space has exactly one key; a Dict space has one per sub-space.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Observation(pub BTreeMap<String, Array>);

impl Observation {
    /// An observation with a single named array.
    pub fn single(key: impl Into<String>, array: Array) -> Self {
        Self(BTreeMap::from([(key.into(), array)]))
    }

    pub fn get(&self, key: &str) -> Option<&Array> {
        self.0.get(key)
    }

    pub fn insert(&mut self, key: impl Into<String>, array: Array) {
        self.0.insert(key.into(), array);
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.keys().map(String::as_str)
    }
}

/// A value of the step or reset info map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InfoValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Text(String),
}

/// The info map of reset and step; `is_success` is always present in step info.
pub type Info = BTreeMap<String, InfoValue>;

/// What a client needs to know about an env instance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    /// Registered task id, e.g. `"xarm/reach"`.
    pub task: String,
    pub observation_space: Space,
    pub action_space: Space,
    /// Episodes are truncated after this many steps.
    pub max_episode_steps: u32,
    /// Simulated (or real) seconds per env step.
    pub step_seconds: f64,
}

/// What an env observes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObsMode {
    /// The task's full state vector (`"state"`, float32).
    #[default]
    State,
    /// The camera image (`"rgb"`, uint8, 3×H×W).
    Rgb,
    /// The camera image and the robot's state (`"rgb"` and `"state"`: end-effector xyz, gripper angle).
    All,
}

/// Make-time options of an env instance.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    pub obs: ObsMode,
    /// Side of the square camera image, in pixels.
    pub image_size: u32,
    /// Each step applies the action this many times (rewards summed).
    pub action_repeat: u32,
    /// Observations stack the last this-many frames along their first axis.
    pub frame_stack: u32,
}

impl Default for EnvOptions {
    fn default() -> Self {
        Self { obs: ObsMode::State, image_size: 84, action_repeat: 1, frame_stack: 1 }
    }
}

impl EnvOptions {
    pub const MAX_IMAGE_SIZE: u32 = 1024;
    pub const MAX_ACTION_REPEAT: u32 = 50;
    pub const MAX_FRAME_STACK: u32 = 16;

    /// Checks every option's range; the error names the option and its allowed range.
    pub fn validate(&self) -> Result<(), crate::Error> {
        let check = |name: &str, value: u32, max: u32| {
            if (1..=max).contains(&value) {
                Ok(())
            } else {
                Err(crate::Error::bad_request(format!("{name} = {value} is out of range 1..={max}")))
            }
        };
        check("image_size", self.image_size, Self::MAX_IMAGE_SIZE)?;
        check("action_repeat", self.action_repeat, Self::MAX_ACTION_REPEAT)?;
        check("frame_stack", self.frame_stack, Self::MAX_FRAME_STACK)
    }
}

/// `make`: create an env instance of a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MakeRequest {
    pub task: String,
    #[serde(default)]
    pub options: EnvOptions,
}

/// Reply to `make`: the new instance's id and spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MakeReply {
    pub env_id: u64,
    pub spec: EnvSpec,
}

/// Reply to `info`: who the server is and what it hosts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerInfo {
    pub server: String,
    pub version: String,
    pub tasks: Vec<String>,
}

/// `reset`: start a new episode, optionally reseeding the env's random generator.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetRequest {
    #[serde(default)]
    pub seed: Option<u64>,
}

/// What `reset` returns: the first observation of the episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetOutcome {
    pub obs: Observation,
    pub info: Info,
}

/// `step`: apply one action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepRequest {
    pub action: Array,
}

/// What `expert` returns: the scripted expert's action in the env's current state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertReply {
    pub action: Array,
}

/// What `step` returns, as gymnasium's `step` does.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepOutcome {
    pub obs: Observation,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

/// The body of requests that carry no arguments (`info`, `spec`, `close`) and of `close`'s reply.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Empty {}
