//! fowm-envs: the environment API and the tasks.
//!
//! - [`Env`]: the one trait for in-process and remote envs (gymnasium semantics);
//! - spaces, observations and errors: the wire types of `fowm-proto`, re-exported;
//! - [`registry`]: task ids and `make`;
//! - [`wrappers`]: action repeat and frame stacking for any env;
//! - [`sim`] (feature `sim`, on by default): the MuJoCo xArm tasks;
//! - [`d4rl`] (feature `sim`): the MuJoCo D4RL tasks and their normalised scores;
//! - [`real`] (feature `real`): the real xArm 7 adapter, with its controller twin (feature `twin`).
//!
//! Without the `sim` feature the crate has no heavy dependency, so clients can use the API alone.

#[cfg(feature = "sim")]
pub mod d4rl;
pub mod env;
#[cfg(feature = "real")]
pub mod real;
pub mod registry;
#[cfg(feature = "sim")]
pub mod sim;
pub mod wrappers;

pub use env::{clip_action, Env};
pub use fowm_proto::{
    Array, ArrayData, BoxSpace, DType, DictSpace, EnvOptions, EnvSpec, Error, ErrorCode, Info,
    InfoValue, ObsMode, Observation, ResetOutcome, RobotOptions, Space, StepOutcome,
};
pub use registry::{episode_steps, make, make_with, task_ids};
#[cfg(feature = "sim")]
pub use registry::{make_xarm, make_xarm_with};
