//! `XarmEnv`: runs an xArm [`Task`] in MuJoCo behind the [`Env`] trait.

use super::robot::{Robot, MOCAP_STEP, PHYSICS_STEPS_PER_ENV_STEP, RESET_NOISE, SETTLE_STEPS, STEP_SECONDS};
use super::scene::compiled_model;
use super::tasks::{Sim, Task};
use crate::env::{clip_action, Env};
use fowm_proto::{
    Array, BoxSpace, DType, EnvSpec, Error, ErrorCode, Info, InfoValue, Observation, ResetOutcome, Space,
    StepOutcome,
};
use mujoco_rs::prelude::MjData;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Env steps per episode; episodes end by this time limit only.
pub const EPISODE_STEPS: u32 = 50;

/// A simulated xArm task.
pub struct XarmEnv {
    task: Box<dyn Task>,
    sim: Sim,
    spec: EnvSpec,
    action_space: BoxSpace,
    rng: ChaCha8Rng,
    steps: u32,
    in_episode: bool,
}

impl XarmEnv {
    /// Builds the scene of `task` (compiled once per process and shared) and a fresh simulation.
    pub fn new(mut task: Box<dyn Task>) -> Result<Self, Error> {
        let model = compiled_model(&task.scene())?;
        task.bind(&model)?;
        let robot = Robot::new(&model)?;
        let data = MjData::try_new(model).map_err(|e| Error::internal(format!("MuJoCo data allocation failed: {e}")))?;
        let action_dims = if task.controls_gripper() { 4 } else { 3 };
        let action_space = BoxSpace::uniform(DType::Float32, vec![action_dims], -1.0, 1.0);
        let observation_space =
            BoxSpace::uniform(DType::Float32, vec![task.state_dim()], f64::NEG_INFINITY, f64::INFINITY);
        let spec = EnvSpec {
            task: task.id().to_owned(),
            observation_space: Space::Box(observation_space),
            action_space: Space::Box(action_space.clone()),
            max_episode_steps: EPISODE_STEPS,
            step_seconds: STEP_SECONDS,
        };
        let rng = ChaCha8Rng::seed_from_u64(rand::rng().random());
        Ok(Self { task, sim: Sim::new(data, robot), spec, action_space, rng, steps: 0, in_episode: false })
    }

    /// The simulation (for tests and tools that inspect or construct states).
    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut Sim {
        &mut self.sim
    }

    pub fn task(&self) -> &dyn Task {
        self.task.as_ref()
    }

    /// The current state observation.
    pub fn observation(&self) -> Observation {
        let mut state = Vec::with_capacity(self.task.state_dim());
        self.task.observe(&self.sim, &mut state);
        Observation::single("state", Array::from_f32(state))
    }

    /// The task's scripted expert action in the current state.
    pub fn expert_action(&self) -> Vec<f32> {
        self.task.expert_action(&self.sim)
    }

    /// The expert noise with which it succeeds in roughly half of the episodes.
    pub fn mixed_quality_noise(&self) -> f64 {
        self.task.mixed_quality_noise()
    }

    fn info(&self) -> Info {
        Info::from([("is_success".to_owned(), InfoValue::Bool(self.task.is_success(&self.sim)))])
    }
}

impl Env for XarmEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let noise = Vector3::from_fn(|_, _| self.rng.random_range(-RESET_NOISE..=RESET_NOISE));
        let sim = &mut self.sim;
        sim.data.reset();
        sim.robot.place(&mut sim.data, &self.task.gripper_start(noise));
        self.task.reset(sim, &mut self.rng);
        sim.data.forward();
        for _ in 0..SETTLE_STEPS {
            sim.data.step();
        }
        sim.eef_at_step_start = sim.robot.eef(&sim.data);
        self.task.mark_step_start(sim);
        self.steps = 0;
        self.in_episode = true;
        Ok(ResetOutcome { obs: self.observation(), info: self.info() })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        if !self.in_episode {
            return Err(Error::new(ErrorCode::EpisodeOver, "no episode in progress: call reset first"));
        }
        let action = clip_action(&self.action_space, action)?;
        let delta = Vector3::new(action[0] as f64, action[1] as f64, action[2] as f64) * MOCAP_STEP;
        let grip = if self.task.controls_gripper() { action[3] as f64 } else { 1.0 };
        let sim = &mut self.sim;
        sim.eef_at_step_start = sim.robot.eef(&sim.data);
        self.task.mark_step_start(sim);
        sim.robot.command(&mut sim.data, &delta, grip);
        for _ in 0..PHYSICS_STEPS_PER_ENV_STEP {
            sim.data.step();
        }
        if !sim.data.qpos().iter().chain(sim.data.qvel()).all(|x| x.is_finite()) {
            self.in_episode = false;
            return Err(Error::internal("the simulation became unstable (non-finite state); call reset"));
        }
        self.steps += 1;
        let truncated = self.steps >= EPISODE_STEPS;
        self.in_episode = !truncated;
        Ok(StepOutcome {
            obs: self.observation(),
            reward: self.task.reward(&self.sim, &action),
            terminated: false,
            truncated,
            info: self.info(),
        })
    }
}
