//! `xarm/reach`: move the end effector to a goal point above the table.

use super::{push3, xyz_norm_squared, Sim, Task};
use crate::sim::robot::TABLE_CENTRE;
use crate::sim::scene::SceneParts;
use fowm_proto::Error;
use mujoco_rs::prelude::{MjModel, MjtObjBase};
use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Nominal goal; each episode adds U(±GOAL_NOISE) in x and y.
pub const GOAL_CENTRE: Vector3<f64> = Vector3::new(1.550, 0.287, 0.580);
pub const GOAL_NOISE: f64 = 0.125;
/// Success radius around the goal.
pub const SUCCESS_DISTANCE: f64 = 0.05;
/// Weight of the squared action norm in the reward.
pub const ACTION_PENALTY: f64 = 0.15;

/// The reach task; the goal is a mocap marker so that each env moves its own.
#[derive(Debug, Default)]
pub struct Reach {
    goal_mocap: usize,
}

impl Reach {
    pub fn new() -> Self {
        Self::default()
    }

    /// The current goal position (world frame).
    pub fn goal(&self, sim: &Sim) -> Vector3<f64> {
        Vector3::from(sim.data.mocap_pos()[self.goal_mocap])
    }

    /// Moves the goal (world frame).
    pub fn set_goal(&self, sim: &mut Sim, goal: Vector3<f64>) {
        sim.data.mocap_pos_mut()[self.goal_mocap] = goal.into();
    }
}

impl Task for Reach {
    fn id(&self) -> &'static str {
        "xarm/reach"
    }

    fn scene(&self) -> SceneParts {
        SceneParts {
            assets: String::new(),
            worldbody: r#"<body name="goal" mocap="true" pos="1.55 0.287 0.58">
      <geom type="sphere" size="0.02" rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>"#
                .into(),
        }
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), Error> {
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, "goal")
            .ok_or_else(|| Error::internal("reach scene has no goal body"))?;
        self.goal_mocap = usize::try_from(model.body_mocapid()[body])
            .map_err(|_| Error::internal("reach goal is not a mocap body"))?;
        Ok(())
    }

    fn controls_gripper(&self) -> bool {
        false
    }

    fn state_dim(&self) -> usize {
        14
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng) {
        let offset = Vector3::new(rng.random_range(-GOAL_NOISE..=GOAL_NOISE), rng.random_range(-GOAL_NOISE..=GOAL_NOISE), 0.0);
        self.set_goal(sim, GOAL_CENTRE + offset);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f32>) {
        let eef = sim.robot.eef(&sim.data);
        let goal = self.goal(sim);
        push3(out, &(eef - TABLE_CENTRE));
        push3(out, &sim.robot.eef_velocity(&sim.data));
        push3(out, &(goal - TABLE_CENTRE));
        push3(out, &(eef - goal));
        out.push((eef - goal).norm() as f32);
        out.push(sim.robot.gripper_angle(&sim.data) as f32);
    }

    fn reward(&self, sim: &Sim, action: &[f32]) -> f64 {
        let distance = (sim.robot.eef(&sim.data) - self.goal(sim)).norm();
        -(distance + ACTION_PENALTY * xyz_norm_squared(action))
    }

    fn is_success(&self, sim: &Sim) -> bool {
        (sim.robot.eef(&sim.data) - self.goal(sim)).norm() <= SUCCESS_DISTANCE
    }
}
