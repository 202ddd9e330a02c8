//! `xarm/lift` (the paper's "pick"): grasp a cube and lift it 15 cm.
//!
//! Heights are world heights throughout (a public port mixes table-relative and world heights, so
//! its lift success never fires).

use super::push::TABLE_TOP;
use super::{move_towards, push3, Sim, Task, FULL_STEP};
use crate::sim::object::{free_body_xml, FreeObject, Shape};
use crate::sim::robot::TABLE_CENTRE;
use crate::sim::scene::SceneParts;
use fowm_proto::Error;
use mujoco_rs::prelude::MjModel;
use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub const CUBE_HALF_SIZE: f64 = 0.035;
/// Nominal cube start: c − (0.15, 0.10, 0.07), resting on the table; U(±0.05) in x and y.
pub const OBJECT_START: Vector3<f64> = Vector3::new(1.505, 0.2, 0.56625); // c − (0.15, 0.10, 0.07)
pub const OBJECT_NOISE: f64 = 0.05;
/// Success: the cube at least this far above its start height.
pub const LIFT_HEIGHT: f64 = 0.15;

/// The lift task.
#[derive(Debug, Default)]
pub struct Lift {
    object: Option<FreeObject>,
    /// The cube's start height z0 of this episode (after settling).
    start_height: f64,
}

impl Lift {
    pub fn new() -> Self {
        Self::default()
    }

    fn object(&self) -> &FreeObject {
        self.object.as_ref().expect("lift task used before bind")
    }

    pub fn object_pos(&self, sim: &Sim) -> Vector3<f64> {
        self.object().pos(&sim.data)
    }

    /// The target height z_t = z0 + 0.15.
    pub fn target_height(&self) -> f64 {
        self.start_height + LIFT_HEIGHT
    }

    /// Places the cube at `pos` at rest and makes its height the start height (for constructed states).
    pub fn place_object(&mut self, sim: &mut Sim, pos: Vector3<f64>, start_height: f64) {
        self.object().set_pose(&mut sim.data, pos, [1.0, 0.0, 0.0, 0.0]);
        self.start_height = start_height;
    }

    /// The reach term: −d, plus a grip bonus when the gripper is at the cube, minus a height
    /// mismatch penalty while far from it horizontally.
    fn reach_term(&self, sim: &Sim, grip: f64) -> f64 {
        let (eef, obj) = (sim.robot.eef(&sim.data), self.object_pos(sim));
        let d = (obj - eef).norm();
        let d_xy = (obj - eef).xy().norm();
        if d < 0.05 {
            -d + grip.max(0.0) / 50.0
        } else if d_xy < 0.05 {
            -d
        } else {
            -d - 2.0 * (obj.z - eef.z).abs()
        }
    }

    /// The pick term: z_t when lifted to the target and not dropped; the cube's height (capped at
    /// z_t) while held off the table; else 0.
    fn pick_term(&self, sim: &Sim) -> f64 {
        let (eef, obj) = (sim.robot.eef(&sim.data), self.object_pos(sim));
        let d = (obj - eef).norm();
        let z0 = self.start_height;
        let z_t = self.target_height();
        let dropped = obj.z < z0 + 0.005 && d > 0.02;
        if obj.z >= z_t - 0.01 && !dropped {
            z_t
        } else if d < 0.1 && obj.z > z0 + 0.005 {
            z_t.min(obj.z)
        } else {
            0.0
        }
    }
}

impl Task for Lift {
    fn id(&self) -> &'static str {
        "xarm/lift"
    }

    fn scene(&self) -> SceneParts {
        SceneParts {
            worldbody: free_body_xml(
                "object",
                Shape::Cube(CUBE_HALF_SIZE),
                OBJECT_START,
                1000.0,
                "0.1 0.75 0.2 1",
            ),
            ..SceneParts::default()
        }
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), Error> {
        self.object = Some(FreeObject::bind(model, "object")?);
        Ok(())
    }

    fn controls_gripper(&self) -> bool {
        true
    }

    fn state_dim(&self) -> usize {
        28
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng) {
        let mut uniform = |half: f64| rng.random_range(-half..=half);
        let pos = Vector3::new(
            OBJECT_START.x + uniform(OBJECT_NOISE),
            OBJECT_START.y + uniform(OBJECT_NOISE),
            TABLE_TOP + CUBE_HALF_SIZE,
        );
        self.place_object(sim, pos, pos.z);
    }

    fn mark_step_start(&mut self, sim: &Sim) {
        if let Some(object) = self.object.as_mut() {
            object.mark_step_start(&sim.data);
        }
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f32>) {
        let object = self.object();
        let eef = sim.robot.eef(&sim.data);
        let obj = object.pos(&sim.data);
        let z_t = self.target_height();
        push3(out, &(eef - TABLE_CENTRE));
        push3(out, &sim.eef_velocity());
        push3(out, &(obj - TABLE_CENTRE));
        out.extend(object.quat(&sim.data).iter().map(|&q| q as f32));
        push3(out, &object.velocity(&sim.data));
        push3(out, &object.angular_velocity(&sim.data));
        push3(out, &(eef - obj));
        out.push((eef - obj).norm() as f32);
        out.push((eef - obj).xy().norm() as f32);
        out.push((z_t - TABLE_CENTRE.z) as f32);
        out.push((z_t - obj.z) as f32);
        out.push((z_t - eef.z) as f32);
        out.push(sim.robot.gripper_angle(&sim.data) as f32);
    }

    fn reward(&self, sim: &Sim, action: &[f32]) -> f64 {
        self.reach_term(sim, action[3] as f64) / 100.0 + self.pick_term(sim)
    }

    /// The reach term (at least −3 spans, at most a full grip's 1/50) over 100, plus the pick
    /// term (from 0 to the target height, itself within the scene).
    fn reward_range(&self) -> (f64, f64) {
        let span = super::SCENE_SPAN;
        (-3.0 * span / 100.0, 1.0 / 50.0 / 100.0 + span)
    }

    fn is_success(&self, sim: &Sim) -> bool {
        self.object_pos(sim).z >= self.target_height()
    }

    fn mixed_quality_noise(&self, hold_steps: u32) -> f64 {
        super::calibrated_noise(0.3, 0.16, hold_steps)
    }

    /// Over the cube with the gripper open, down, close, then up past the target height.
    fn expert_action(&self, sim: &Sim) -> Vec<f32> {
        const OPEN: f64 = -1.0;
        const CLOSE: f64 = 1.0;
        let eef = sim.robot.eef(&sim.data);
        let obj = self.object_pos(sim);
        let angle = sim.robot.gripper_angle(&sim.data);
        let offset = obj - eef;
        let aligned = offset.xy().norm() < 0.012;
        let at_grasp_height = offset.z.abs() < 0.012;
        // Pads on the cube: closing stops well short of fully closed.
        let holding = angle > 0.15 && angle < 0.7 && offset.norm() < 0.03;
        if holding && (obj.z > self.start_height + 0.005 || angle > 0.3) {
            let up = Vector3::new(obj.x, obj.y, self.target_height() + 0.05);
            return move_towards(sim, &up, FULL_STEP, Some(CLOSE));
        }
        if aligned && at_grasp_height {
            return move_towards(sim, &obj, FULL_STEP, Some(CLOSE));
        }
        if angle > 0.1 {
            // Closed on nothing (or still closing from an earlier attempt): open first.
            return move_towards(
                sim,
                &Vector3::new(eef.x, eef.y, eef.z.max(obj.z + 0.02)),
                FULL_STEP,
                Some(OPEN),
            );
        }
        let hover = Vector3::new(obj.x, obj.y, obj.z + 0.08);
        if aligned || (eef.xy() - obj.xy()).norm() < 0.012 {
            return move_towards(sim, &obj, FULL_STEP, Some(OPEN));
        }
        if eef.z < obj.z + 0.05 && offset.xy().norm() < 0.06 {
            return move_towards(sim, &Vector3::new(eef.x, eef.y, hover.z), FULL_STEP, Some(OPEN));
        }
        move_towards(sim, &hover, FULL_STEP, Some(OPEN))
    }
}
