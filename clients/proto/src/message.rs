//! Request and reply bodies. Each is a MessagePack map with named fields; see docs/protocol.md.

use crate::array::Array;
use crate::ids::{ClientKey, EnvId};
use crate::signing::{PublicKey, Signature};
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
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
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

impl ObsMode {
    /// The name used on the wire, in manifests and on command lines.
    pub fn name(self) -> &'static str {
        match self {
            ObsMode::State => "state",
            ObsMode::Rgb => "rgb",
            ObsMode::All => "all",
        }
    }
}

impl std::fmt::Display for ObsMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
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
    /// Options of the real robot tasks (`real/…`); empty for simulated ones.
    #[serde(skip_serializing_if = "RobotOptions::is_empty")]
    pub robot: RobotOptions,
}

impl Default for EnvOptions {
    fn default() -> Self {
        Self {
            obs: ObsMode::State,
            image_size: 84,
            action_repeat: 1,
            frame_stack: 1,
            robot: RobotOptions::default(),
        }
    }
}

/// Make-time options of a real robot env: which controller, camera and reward provider it uses.
/// Unset fields take the deployment's defaults (a controller twin on this machine); the server
/// accepts only controllers and cameras its robot configuration allows.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotOptions {
    /// The controller, `host` or `host:port` (default `127.0.0.1:502`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller: Option<String>,
    /// `twin` (the twin's external camera, the default) or a V4L2 device such as `/dev/video4`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// The reward provider: `twin` (the twin's ground truth, the default), `vision` (colour
    /// segmentation of the camera image) or `operator` (a person's labels).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward: Option<String>,
    /// The twin's side channel, `host:port` (default: the controller's host, port 30010).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub side_channel: Option<String>,
}

impl RobotOptions {
    /// Whether no field is set.
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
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
                Err(crate::Error::bad_request(format!(
                    "{name} = {value} is out of range 1..={max}"
                )))
            }
        };
        check("image_size", self.image_size, Self::MAX_IMAGE_SIZE)?;
        check("action_repeat", self.action_repeat, Self::MAX_ACTION_REPEAT)?;
        check("frame_stack", self.frame_stack, Self::MAX_FRAME_STACK)
    }
}

/// The zenoh attachment of every request: who asks, and how long it waits. An unsigned caller
/// carries its secret `key`; a signed one its public key (`signer`) and the `signature` of
/// [`crate::signing::request_message`] instead (see [`crate::signing`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Caller {
    /// The client's secret; an env answers only to the key that made it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<ClientKey>,
    /// How long the client waits for the reply: work still queued after that is dropped.
    pub timeout_ms: u64,
    /// The client's number for this request (0: none). An env op or batch sent again with the
    /// number of the env's last request gets that request's reply without being run again: a
    /// client whose reply was lost on the way repeats the request safely. Signed requests are
    /// always numbered, from the client's clock in microseconds up.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub request: u64,
    /// A signed caller's public key: the identity its envs belong to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signer: Option<PublicKey>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signature: Option<Signature>,
}

fn is_zero(value: &u64) -> bool {
    *value == 0
}

impl Caller {
    /// An unsigned caller with `key` that waits `timeout_ms`, its request unnumbered.
    pub fn new(key: ClientKey, timeout_ms: u64) -> Self {
        Self { key: Some(key), timeout_ms, request: 0, signer: None, signature: None }
    }

    /// A signed caller: `signer`'s `signature` of request number `request`.
    pub fn signed(signer: PublicKey, signature: Signature, timeout_ms: u64, request: u64) -> Self {
        Self { key: None, timeout_ms, request, signer: Some(signer), signature: Some(signature) }
    }

    /// A random number below 2^63 for a client to count its requests from: two clients that
    /// share a key do not reuse each other's numbers.
    pub fn first_request_number() -> u64 {
        (crate::ids::random_bits() as u64) >> 1
    }
}

/// `make`: create an env instance of a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MakeRequest {
    pub task: String,
    #[serde(default)]
    pub options: EnvOptions,
    /// The making client's id (its zenoh session id); the server closes the instance when that
    /// client's liveliness token (`{ns}/client/{owner}`) disappears.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
}

/// Reply to `make`: the new instance's id and spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MakeReply {
    pub env_id: EnvId,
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

/// `label`: the operator's reward label (0, 0.5, 1) for the episode of the arm `controller`
/// (`host:port`) labelled by the operator; left out, the one such arm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelRequest {
    pub label: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<String>,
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
    /// Reset the env (continuing its random stream) in the same request when this step ends the
    /// episode; the reset's outcome comes back in the reply's `reset`.
    #[serde(default, skip_serializing_if = "is_false")]
    pub autoreset: bool,
}

impl StepRequest {
    /// A step without autoreset.
    pub fn new(action: Array) -> Self {
        Self { action, autoreset: false }
    }
}

fn is_false(value: &bool) -> bool {
    !*value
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
    /// With `autoreset`, when the step ended the episode: the reset that followed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reset: Option<ResetOutcome>,
}

/// The body of requests that carry no arguments (`info`, `spec`, `close`) and of `close`'s reply.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Empty {}

/// `render`: the camera image of the instance's current state, at any size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderRequest {
    /// Side of the square image in pixels (1..=1024).
    #[serde(default = "RenderRequest::default_size")]
    pub size: u32,
}

impl RenderRequest {
    fn default_size() -> u32 {
        EnvOptions::default().image_size
    }
}

impl Default for RenderRequest {
    fn default() -> Self {
        Self { size: Self::default_size() }
    }
}

/// What `render` returns: a uint8 3×size×size image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderReply {
    pub rgb: Array,
}

/// One env instance in a `status` reply.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvStatus {
    pub env_id: EnvId,
    pub task: String,
    /// The id of the client that made it, if it said (shown to that client and to the admin).
    pub owner: Option<String>,
    pub resets: u64,
    pub steps: u64,
    /// Requests to this instance answered with an error.
    pub errors: u64,
    /// Seconds since its last request.
    pub idle_s: f64,
    /// Seconds since the server last saw its owner's liveliness token; none before it first
    /// did (or when it has no owner). Grows during an outage, and back to ~0 when it ends.
    #[serde(default)]
    pub owner_seen_s: Option<f64>,
    /// Whether it panicked (it then answers only `close`).
    pub crashed: bool,
}

/// Reply to `status`: how the server is doing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerStatus {
    pub server: String,
    pub version: String,
    pub uptime_s: f64,
    /// Queries answered so far, and how many of them with an error.
    pub requests: u64,
    pub errors: u64,
    /// Env steps taken on this server so far (closed instances included).
    pub steps: u64,
    /// Instances closed by the server: idle too long, or their client went away.
    pub reaped: u64,
    /// Instances hosted, of every client.
    pub hosted: u64,
    /// The instance limit.
    pub max_envs: u64,
    /// Instances idle this long are closed (0: never).
    pub idle_timeout_s: f64,
    /// The caller's own instances (every instance for the server's admin key).
    pub envs: Vec<EnvStatus>,
}

/// What one item of a batch does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BatchOp {
    Reset,
    Step,
}

/// One item of a `batch`: a reset (with an optional seed) or a step (with its action) of one instance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchItem {
    pub env_id: EnvId,
    pub op: BatchOp,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<Array>,
    /// A step only: reset in the same item when the step ends the episode (see `StepRequest`).
    #[serde(default, skip_serializing_if = "is_false")]
    pub autoreset: bool,
}

impl BatchItem {
    pub fn reset(env_id: EnvId, seed: Option<u64>) -> Self {
        Self { env_id, op: BatchOp::Reset, seed, action: None, autoreset: false }
    }

    pub fn step(env_id: EnvId, action: Array) -> Self {
        Self { env_id, op: BatchOp::Step, seed: None, action: Some(action), autoreset: false }
    }

    /// A step that resets the env in the same item when it ends the episode.
    pub fn step_autoreset(env_id: EnvId, action: Array) -> Self {
        Self { autoreset: true, ..Self::step(env_id, action) }
    }
}

/// `batch`: many resets and steps of distinct instances of one server, in one round trip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchRequest {
    pub items: Vec<BatchItem>,
}

impl BatchRequest {
    /// The most items one batch may hold.
    pub const MAX_ITEMS: usize = 1024;
}

/// The outcome of one batch item: a step's (all fields) or a reset's (`obs` and `info`; the rest
/// take their defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchOutcome {
    pub obs: Observation,
    #[serde(default)]
    pub reward: f64,
    #[serde(default)]
    pub terminated: bool,
    #[serde(default)]
    pub truncated: bool,
    pub info: Info,
    /// An autoreset step's reset, when the step ended the episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reset: Option<ResetOutcome>,
}

/// The result of one batch item: exactly one of `ok` and `error`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchResult {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ok: Option<BatchOutcome>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<crate::Error>,
}

impl BatchResult {
    /// The outcome, or the item's error.
    pub fn into_result(self) -> Result<BatchOutcome, crate::Error> {
        match (self.ok, self.error) {
            (Some(ok), None) => Ok(ok),
            (None, Some(error)) => Err(error),
            _ => {
                Err(crate::Error::internal("a batch result must hold exactly one of ok and error"))
            }
        }
    }
}

/// Reply to `batch`: one result per item, in the items' order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchReply {
    pub results: Vec<BatchResult>,
}
