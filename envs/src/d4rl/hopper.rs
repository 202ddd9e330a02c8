//! `d4rl/hopper`: the planar hopper of D4RL's `hopper-*-v2` datasets (gym's Hopper as D4RL ran it).
//!
//! - Action: the three motors' controls in [-1, 1] (gear 200), held for 4 physics steps of 2 ms.
//! - Observation (11): the root's height and pitch and the three joint angles (qpos without the
//!   root's x), then the six velocities clipped to ±10.
//! - Reward: forward velocity of the root (x displacement over the step's 8 ms) + 1 for being
//!   alive − 0.001 ‖a‖², with a the action clipped to its bounds (the authors ran D4RL's envs
//!   behind gym's `ClipAction`, so the env saw and charged clipped actions).
//! - Termination: the episode ends (terminated, no bootstrap past it) when the body is unhealthy:
//!   a non-finite state, any of qpos[2..] or qvel beyond ±100, the height at or below 0.7, or
//!   the pitch at or beyond ±0.2 rad. The time limit (1000 steps) truncates.
//! - Reset: qpos and qvel of the standing pose plus uniform noise of ±0.005 on each.
//!
//! D4RL records no success: `is_success` is always false; the normalised score
//! ([`super::scores`]) measures an episode.

use super::{compiled_model, no_episode, start};
use crate::env::{clip_action, Env};
use crate::sim::{physics, render::render_frame};
use fowm_proto::{
    Array, BoxSpace, EnvSpec, Error, Info, InfoValue, ObsMode, Observation, ResetOutcome,
    StepOutcome,
};
use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, OnceLock};

/// The task id.
pub const TASK: &str = "d4rl/hopper";
/// Env steps per episode (the time limit).
pub const EPISODE_STEPS: u32 = 1000;
/// Physics steps per env step (gym's frame skip).
pub const FRAME_SKIP: usize = 4;
/// Seconds per env step: 4 × 2 ms.
pub const STEP_SECONDS: f64 = 0.008;
/// The observation's length.
pub const OBS_DIM: usize = 11;
/// The action's length.
pub const ACTION_DIM: usize = 3;
/// The uniform noise added to each qpos and qvel at reset.
pub const RESET_NOISE: f64 = 0.005;
/// The reward for each step the body is alive.
pub const HEALTHY_REWARD: f64 = 1.0;
/// The weight of the control cost ‖a‖².
pub const CONTROL_COST: f64 = 1e-3;
/// The height at or below which the body has fallen.
pub const MIN_HEIGHT: f64 = 0.7;
/// The torso pitch (rad) at or beyond which the body has fallen.
pub const MAX_PITCH: f64 = 0.2;
/// The bound on |qpos[2..]| and |qvel| of a healthy state.
pub const MAX_STATE: f64 = 100.0;
/// The bound the observed velocities are clipped to.
pub const MAX_OBSERVED_VELOCITY: f64 = 10.0;

/// The compiled hopper, shared by every hopper env of the process.
fn model() -> Result<Arc<MjModel>, Error> {
    static MODEL: OnceLock<Result<Arc<MjModel>, String>> = OnceLock::new();
    compiled_model(&MODEL, include_str!("assets/hopper.xml"), "the hopper model")
}

/// A simulated D4RL hopper.
pub struct HopperEnv {
    data: MjData<Arc<MjModel>>,
    spec: EnvSpec,
    action_space: BoxSpace,
    rng: ChaCha8Rng,
    steps: u32,
    in_episode: bool,
}

impl HopperEnv {
    /// A hopper observing its state (the only observation D4RL defines for it); `obs` other than
    /// `state` is refused by name.
    pub fn new(obs: ObsMode) -> Result<Self, Error> {
        let (data, spec, action_space) =
            start(TASK, obs, model()?, (OBS_DIM, ACTION_DIM), (EPISODE_STEPS, STEP_SECONDS))?;
        let rng = ChaCha8Rng::seed_from_u64(rand::rng().random());
        Ok(Self { data, spec, action_space, rng, steps: 0, in_episode: false })
    }

    /// The simulation's data (for tests and tools that inspect or construct states).
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// Sets the full state (qpos of 6, qvel of 6) and starts an episode from it, as a reset
    /// would: for tests that need a constructed state.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Observation, Error> {
        super::set_state(&mut self.data, qpos, qvel, "a hopper")?;
        self.steps = 0;
        self.in_episode = true;
        Ok(self.observation())
    }

    /// The observation of the current state: qpos[1..] then qvel clipped to ±10.
    pub fn observation(&self) -> Observation {
        let qpos = self.data.qpos().iter().skip(1).copied();
        let qvel = self
            .data
            .qvel()
            .iter()
            .map(|&v| v.clamp(-MAX_OBSERVED_VELOCITY, MAX_OBSERVED_VELOCITY));
        Observation::single("state", Array::from_f32(qpos.chain(qvel).map(|x| x as f32).collect()))
    }

    /// Whether the current state is healthy (see the module doc); an unhealthy one ends the
    /// episode.
    pub fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let (height, pitch) = (qpos[1], qpos[2]);
        let finite = qpos.iter().chain(qvel).all(|x| x.is_finite());
        let bounded = qpos[2..].iter().chain(qvel).all(|x| x.abs() < MAX_STATE);
        finite && bounded && height > MIN_HEIGHT && pitch.abs() < MAX_PITCH
    }

    fn info(x_velocity: f64) -> Info {
        Info::from([
            ("is_success".to_owned(), InfoValue::Bool(false)),
            ("x_velocity".to_owned(), InfoValue::Float(x_velocity)),
        ])
    }
}

impl Env for HopperEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let model = self.data.model_clone();
        let mut noise = |base: f64| base + self.rng.random_range(-RESET_NOISE..=RESET_NOISE);
        let qpos: Vec<f64> = model.qpos0().iter().map(|&q| noise(q)).collect();
        let qvel: Vec<f64> = (0..self.data.qvel().len()).map(|_| noise(0.0)).collect();
        let obs = self.set_state(&qpos, &qvel)?;
        Ok(ResetOutcome { obs, info: Self::info(0.0) })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        if !self.in_episode {
            return Err(no_episode());
        }
        let action = clip_action(&self.action_space, action)?;
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(&action) {
            *ctrl = a as f64;
        }
        let x_before = self.data.qpos()[0];
        self.in_episode = false;
        physics::step_checked(&mut self.data, FRAME_SKIP)?;
        let x_velocity = (self.data.qpos()[0] - x_before) / STEP_SECONDS;
        let control_cost = CONTROL_COST * action.iter().map(|&a| (a as f64).powi(2)).sum::<f64>();
        let reward = x_velocity + HEALTHY_REWARD - control_cost;
        self.steps += 1;
        let terminated = !self.is_healthy();
        let truncated = !terminated && self.steps >= EPISODE_STEPS;
        self.in_episode = !(terminated || truncated);
        Ok(StepOutcome {
            obs: self.observation(),
            reward,
            terminated,
            truncated,
            info: Self::info(x_velocity),
            reset: None,
        })
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        render_frame(&self.data, size as usize)
    }
}
