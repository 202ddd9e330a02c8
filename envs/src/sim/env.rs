//! `XarmEnv`: runs an xArm [`Task`] in MuJoCo behind the [`Env`] trait.

use super::physics;
use super::render::render_frame;
use super::robot::{
    Robot, MOCAP_STEP, PHYSICS_STEPS_PER_ENV_STEP, RESET_NOISE, SETTLE_STEPS, STEP_SECONDS,
};
use super::scene::compiled_model;
use super::tasks::{Sim, Task};
use crate::env::{clip_action, Env};
use fowm_proto::{
    Array, BoxSpace, DType, DictSpace, EnvSpec, Error, ErrorCode, Info, InfoValue, ObsMode,
    Observation, ResetOutcome, Space, StepOutcome,
};
use mujoco_rs::prelude::MjData;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// Env steps per episode; episodes end by this time limit only (or a `simulation_unstable` error).
pub const EPISODE_STEPS: u32 = 50;

/// A simulated xArm task.
pub struct XarmEnv {
    task: Box<dyn Task>,
    sim: Sim,
    spec: EnvSpec,
    action_space: BoxSpace,
    obs_mode: ObsMode,
    image_size: usize,
    rng: ChaCha8Rng,
    steps: u32,
    in_episode: bool,
}

/// Length of the robot state of `all` observations: end-effector xyz (world) and gripper angle.
pub const ROBOT_STATE_DIM: usize = 4;

impl XarmEnv {
    /// Builds the scene of `task` (compiled once per process and shared) and a fresh simulation,
    /// observing the task's state vector.
    pub fn new(task: Box<dyn Task>) -> Result<Self, Error> {
        Self::with_observations(task, ObsMode::State, 84)
    }

    /// As [`XarmEnv::new`], observing `obs_mode` with `image_size`² camera images.
    pub fn with_observations(
        mut task: Box<dyn Task>,
        obs_mode: ObsMode,
        image_size: usize,
    ) -> Result<Self, Error> {
        let model = compiled_model(&task.scene())?;
        task.bind(&model)?;
        let robot = Robot::new(&model)?;
        let data = MjData::try_new(model)
            .map_err(|e| Error::internal(format!("MuJoCo data allocation failed: {e}")))?;
        let action_dims = if task.controls_gripper() { 4 } else { 3 };
        let action_space = BoxSpace::uniform(DType::Float32, vec![action_dims], -1.0, 1.0);
        let state_space = |n| {
            Space::Box(BoxSpace::uniform(DType::Float32, vec![n], f64::NEG_INFINITY, f64::INFINITY))
        };
        let rgb_space = Space::Box(BoxSpace::uniform(
            DType::Uint8,
            vec![3, image_size, image_size],
            0.0,
            255.0,
        ));
        let observation_space = match obs_mode {
            ObsMode::State => state_space(task.state_dim()),
            ObsMode::Rgb => rgb_space,
            ObsMode::All => Space::Dict(DictSpace {
                spaces: BTreeMap::from([
                    ("rgb".to_owned(), rgb_space),
                    ("state".to_owned(), state_space(ROBOT_STATE_DIM)),
                ]),
            }),
        };
        let spec = EnvSpec {
            task: task.id().to_owned(),
            observation_space,
            action_space: Space::Box(action_space.clone()),
            max_episode_steps: EPISODE_STEPS,
            step_seconds: STEP_SECONDS,
        };
        let rng = ChaCha8Rng::seed_from_u64(rand::rng().random());
        Ok(Self {
            task,
            sim: Sim::new(data, robot),
            spec,
            action_space,
            obs_mode,
            image_size,
            rng,
            steps: 0,
            in_episode: false,
        })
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

    /// The task's full state vector (privileged in pixel modes).
    pub fn task_state(&self) -> Vec<f32> {
        let mut state = Vec::with_capacity(self.task.state_dim());
        self.task.observe(&self.sim, &mut state);
        state
    }

    /// The camera image of the current state, 3×H×W.
    pub fn render(&self, size: usize) -> Result<Array, Error> {
        render_frame(&self.sim.data, size)
    }

    /// The current observation in this env's mode.
    pub fn observation(&self) -> Result<Observation, Error> {
        Ok(match self.obs_mode {
            ObsMode::State => Observation::single("state", Array::from_f32(self.task_state())),
            ObsMode::Rgb => Observation::single("rgb", self.render(self.image_size)?),
            ObsMode::All => {
                let eef = self.sim.robot.eef(&self.sim.data);
                let gripper = self.sim.robot.gripper_angle(&self.sim.data);
                let robot = vec![eef.x as f32, eef.y as f32, eef.z as f32, gripper as f32];
                let mut obs = Observation::single("rgb", self.render(self.image_size)?);
                obs.insert("state", Array::from_f32(robot));
                obs
            }
        })
    }

    /// The task's scripted expert action in the current state.
    pub fn expert_action(&self) -> Vec<f32> {
        self.task.expert_action(&self.sim)
    }

    /// The expert noise with which it succeeds in roughly half of the episodes, for actions held
    /// `sim().expert_hold_steps` env steps.
    pub fn mixed_quality_noise(&self) -> f64 {
        self.task.mixed_quality_noise(self.sim.expert_hold_steps)
    }

    /// Remembers the current poses as the start of an env step (velocities are displacements).
    fn mark_step_start(&mut self) {
        self.sim.eef_at_step_start = self.sim.robot.eef(&self.sim.data);
        self.task.mark_step_start(&self.sim);
    }

    fn info(&self) -> Info {
        Info::from([("is_success".to_owned(), InfoValue::Bool(self.task.is_success(&self.sim)))])
    }
}

impl Env for XarmEnv {
    fn reward_range(&self) -> (f64, f64) {
        self.task.reward_range()
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        Ok(XarmEnv::expert_action(self))
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        XarmEnv::render(self, size as usize)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let noise = Vector3::from_fn(|_, _| self.rng.random_range(-RESET_NOISE..=RESET_NOISE));
        self.in_episode = false;
        let sim = &mut self.sim;
        sim.data.reset();
        sim.robot.place(&mut sim.data, &self.task.gripper_start(noise));
        self.task.reset(sim, &mut self.rng);
        physics::forward(&mut sim.data);
        physics::step_checked(&mut sim.data, SETTLE_STEPS)?;
        self.mark_step_start();
        self.steps = 0;
        self.in_episode = true;
        Ok(ResetOutcome { obs: self.observation()?, info: self.info() })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        if !self.in_episode {
            return Err(Error::new(
                ErrorCode::EpisodeOver,
                "no episode in progress: call reset first",
            ));
        }
        let action = clip_action(&self.action_space, action)?;
        let delta = Vector3::new(action[0] as f64, action[1] as f64, action[2] as f64) * MOCAP_STEP;
        let grip = if self.task.controls_gripper() { action[3] as f64 } else { 1.0 };
        self.mark_step_start();
        let sim = &mut self.sim;
        sim.robot.command(&mut sim.data, &delta, grip);
        self.in_episode = false;
        physics::step_checked(&mut sim.data, PHYSICS_STEPS_PER_ENV_STEP)?;
        self.steps += 1;
        let truncated = self.steps >= EPISODE_STEPS;
        self.in_episode = !truncated;
        Ok(StepOutcome {
            obs: self.observation()?,
            reward: self.task.reward(&self.sim, &action),
            terminated: false,
            truncated,
            info: self.info(),
            reset: None,
        })
    }
}
