//! The xArm tasks: what each adds to the scene, how it resets, observes and rewards.

pub mod lift;
pub mod peg_in_box;
pub mod push;
pub mod reach;

use super::object::FreeObject;
use super::robot::Robot;
use super::scene::SceneParts;
use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel};
use nalgebra::Vector3;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// The simulation a task works on: physics state, the robot in it, and the end-effector position
/// at the start of the current env step (velocities are displacements per env step).
pub struct Sim {
    pub data: MjData<Arc<MjModel>>,
    pub robot: Robot,
    pub eef_at_step_start: Vector3<f64>,
    /// Env steps each expert action is held for (the action repeat around the env): the experts
    /// plan their moves over that many steps.
    pub expert_hold_steps: u32,
}

impl Sim {
    pub fn new(data: MjData<Arc<MjModel>>, robot: Robot) -> Self {
        let eef_at_step_start = robot.eef(&data);
        Self { data, robot, eef_at_step_start, expert_hold_steps: 1 }
    }

    /// The end effector's displacement over the last env step (zero right after a reset).
    pub fn eef_velocity(&self) -> Vector3<f64> {
        self.robot.eef(&self.data) - self.eef_at_step_start
    }
}

/// One xArm task. The env runs the physics; the task says what the episode is about.
pub trait Task: Send {
    /// The registered task id, e.g. `"xarm/reach"`.
    fn id(&self) -> &'static str;

    /// What the task adds to the base scene.
    fn scene(&self) -> SceneParts;

    /// Finds the task's bodies in the compiled model.
    fn bind(&mut self, model: &MjModel) -> Result<(), Error>;

    /// Whether the action carries a gripper component (xyzw); otherwise xyz with w = +1.
    fn controls_gripper(&self) -> bool;

    /// Length of the state observation vector.
    fn state_dim(&self) -> usize;

    /// Where the gripper mocap starts, given the sampled noise (the nominal reset by default).
    fn gripper_start(&self, noise: Vector3<f64>) -> Vector3<f64> {
        super::robot::RESET_MOCAP + noise
    }

    /// Samples and places the task's objects and goal for a new episode.
    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng);

    /// Writes the state observation (positions relative to the table centre) into `out`.
    fn observe(&self, sim: &Sim, out: &mut Vec<f32>);

    /// Reward for the state reached after applying the (clipped) action.
    fn reward(&self, sim: &Sim, action: &[f32]) -> f64;

    /// The least and greatest [`Task::reward`] can give, for any state of the scene (distances
    /// at most [`SCENE_SPAN`]) and any clipped action.
    fn reward_range(&self) -> (f64, f64);

    /// Whether the task is solved in the current state.
    fn is_success(&self, sim: &Sim) -> bool;

    /// Called before each env step's physics (and after a reset), so that tasks can measure
    /// their objects' displacement per step.
    fn mark_step_start(&mut self, _sim: &Sim) {}

    /// The scripted expert's action in the current state: a controller on privileged state.
    fn expert_action(&self, sim: &Sim) -> Vec<f32>;

    /// Expert action noise (standard deviation) for mixed-quality data when each action is held
    /// `hold_steps` env steps: with it the expert succeeds in roughly half of the episodes
    /// (measured; see docs/tasks.md).
    fn mixed_quality_noise(&self, hold_steps: u32) -> f64;
}

/// A noise level measured for actions held one env step (`one`) and two (`two`, the agent's
/// action repeat); longer holds scale the two-step value by √(2 / k), as a held noise drifts √k
/// times as far.
pub(crate) fn calibrated_noise(one: f64, two: f64, hold_steps: u32) -> f64 {
    match hold_steps {
        0 | 1 => one,
        k => two * (2.0 / k as f64).sqrt(),
    }
}

/// The action that moves the end effector towards `target` (world frame) by at most `max_step`
/// metres per env step (and at most one full step per axis), with gripper command `grip` when the
/// task controls the gripper. An action held for `sim.expert_hold_steps` steps covers that many
/// steps' distance.
///
/// The target is first brought inside the workspace, so that the clamp never zeroes the move.
pub(crate) fn move_towards(
    sim: &Sim,
    target: &Vector3<f64>,
    max_step: f64,
    grip: Option<f64>,
) -> Vec<f32> {
    let workspace = sim.robot.workspace();
    let target = target.sup(&workspace.low).inf(&workspace.high);
    let hold = sim.expert_hold_steps.max(1) as f64;
    let mut error = (target - sim.robot.eef(&sim.data)) / hold;
    if error.norm() > max_step {
        error *= max_step / error.norm();
    }
    let mut action: Vec<f32> =
        (error / super::robot::MOCAP_STEP).iter().map(|&e| e.clamp(-1.0, 1.0) as f32).collect();
    if let Some(w) = grip {
        action.push(w as f32);
    }
    action
}

/// The largest move of one env step.
pub(crate) const FULL_STEP: f64 = super::robot::MOCAP_STEP * 1.7320508075688772;

/// Length of the state vector of tasks with an object and a goal (push, peg_in_box).
pub(crate) const OBJECT_GOAL_STATE_DIM: usize = 35;

/// The state vector of tasks with an object and a goal: eef − c, eef velocity, goal − c, obj − c,
/// obj quaternion, obj velocity, obj angular velocity, eef − goal, eef − obj, obj − goal, the three
/// distances, gripper angle.
pub(crate) fn observe_object_and_goal(
    sim: &Sim,
    object: &FreeObject,
    goal: Vector3<f64>,
    out: &mut Vec<f32>,
) {
    let c = super::robot::TABLE_CENTRE;
    let eef = sim.robot.eef(&sim.data);
    let obj = object.pos(&sim.data);
    push3(out, &(eef - c));
    push3(out, &sim.eef_velocity());
    push3(out, &(goal - c));
    push3(out, &(obj - c));
    out.extend(object.quat(&sim.data).iter().map(|&q| q as f32));
    push3(out, &object.velocity(&sim.data));
    push3(out, &object.angular_velocity(&sim.data));
    push3(out, &(eef - goal));
    push3(out, &(eef - obj));
    push3(out, &(obj - goal));
    out.extend([(eef - goal).norm(), (eef - obj).norm(), (obj - goal).norm()].map(|d| d as f32));
    out.push(sim.robot.gripper_angle(&sim.data) as f32);
}

/// Pushes a vector's components as f32.
pub(crate) fn push3(out: &mut Vec<f32>, v: &Vector3<f64>) {
    out.extend(v.iter().map(|&x| x as f32));
}

/// Squared norm of the xyz part of an action.
/// A bound on every distance between two points of the scene (the arm's reach, the table, an
/// object fallen to the floor), in metres: what the tasks' reward ranges assume.
pub const SCENE_SPAN: f64 = 4.0;

/// The most [`xyz_norm_squared`] of a clipped action can be.
pub(crate) const MAX_XYZ_NORM_SQUARED: f64 = 3.0;

pub(crate) fn xyz_norm_squared(action: &[f32]) -> f64 {
    action.iter().take(3).map(|&a| (a as f64) * (a as f64)).sum()
}
