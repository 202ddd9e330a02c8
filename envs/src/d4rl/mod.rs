//! The D4RL tasks in MuJoCo (feature `sim`): the planar hopper of D4RL's `hopper-*-v2` datasets,
//! the ant in the medium maze of its `antmaze-medium-*-v2` datasets, and D4RL's reference
//! returns, by which a return becomes a normalised score.

pub mod antmaze;
pub mod hopper;
pub mod scores;

pub use antmaze::AntMazeEnv;
pub use hopper::HopperEnv;
pub use scores::{normalized_score, reference_returns, ReferenceReturns};

use crate::sim::physics;
use fowm_proto::{BoxSpace, DType, EnvSpec, Error, ErrorCode, ObsMode, Space};
use mujoco_rs::prelude::{MjData, MjModel};
use std::sync::{Arc, OnceLock};

/// The model compiled from `xml` once per process (kept in `cache`), shared by every env of it.
fn compiled_model(
    cache: &'static OnceLock<Result<Arc<MjModel>, String>>,
    xml: &str,
    what: &str,
) -> Result<Arc<MjModel>, Error> {
    physics::install_error_handler();
    cache
        .get_or_init(|| MjModel::from_xml_string(xml).map(Arc::new).map_err(|e| e.to_string()))
        .clone()
        .map_err(|e| Error::internal(format!("{what} failed to compile: {e}")))
}

/// What every D4RL env starts from: fresh data of `model`, the spec of `task` (observations
/// `state` float32[`obs_dim`], actions in [−1, 1]^`action_dim`, the time limit and step length)
/// and its action space. Observations other than `state` are refused by name.
fn start(
    task: &str,
    obs: ObsMode,
    model: Arc<MjModel>,
    (obs_dim, action_dim): (usize, usize),
    (max_episode_steps, step_seconds): (u32, f64),
) -> Result<(MjData<Arc<MjModel>>, EnvSpec, BoxSpace), Error> {
    if obs != ObsMode::State {
        return Err(Error::bad_request(format!(
            "{task} observes its state only, not obs={}",
            obs.name()
        )));
    }
    let data = MjData::try_new(model)
        .map_err(|e| Error::internal(format!("MuJoCo data allocation failed: {e}")))?;
    let action_space = BoxSpace::uniform(DType::Float32, vec![action_dim], -1.0, 1.0);
    let state = BoxSpace::uniform(DType::Float32, vec![obs_dim], f64::NEG_INFINITY, f64::INFINITY);
    let spec = EnvSpec {
        task: task.to_owned(),
        observation_space: Space::Box(state),
        action_space: Space::Box(action_space.clone()),
        max_episode_steps,
        step_seconds,
    };
    Ok((data, spec, action_space))
}

/// Sets `data`'s whole state (checked against the model's sizes, naming `what`) and computes its
/// positions.
fn set_state(
    data: &mut MjData<Arc<MjModel>>,
    qpos: &[f64],
    qvel: &[f64],
    what: &str,
) -> Result<(), Error> {
    if qpos.len() != data.qpos().len() || qvel.len() != data.qvel().len() {
        return Err(Error::bad_request(format!(
            "{what} state is qpos of {} and qvel of {}, not {} and {}",
            data.qpos().len(),
            data.qvel().len(),
            qpos.len(),
            qvel.len()
        )));
    }
    data.reset();
    data.qpos_mut().copy_from_slice(qpos);
    data.qvel_mut().copy_from_slice(qvel);
    physics::forward(data);
    Ok(())
}

/// The error of a step with no episode in progress.
fn no_episode() -> Error {
    Error::new(ErrorCode::EpisodeOver, "no episode in progress: call reset first")
}
