//! `xarm/peg_in_box`: lower the peg held by the gripper into a box on the table.

use super::push::TABLE_TOP;
use super::{
    move_towards, observe_object_and_goal, xyz_norm_squared, Sim, Task, FULL_STEP,
    OBJECT_GOAL_STATE_DIM,
};
use crate::sim::object::FreeObject;
use crate::sim::robot::RESET_MOCAP;
use crate::sim::scene::{mocap_index, SceneParts};
use fowm_proto::Error;
use mujoco_rs::prelude::MjModel;
use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Nominal box position (its reference point, just above the floor); U(±0.11) in x and y.
pub const BOX_CENTRE: Vector3<f64> = Vector3::new(1.61, 0.18, 0.58);
pub const BOX_NOISE: f64 = 0.11;
/// The gripper mocap starts at this height (plus the usual reset noise).
pub const START_HEIGHT: f64 = 0.9;
/// The peg hangs this far below the grasp site.
pub const PEG_DROP: f64 = 0.06;
pub const PEG_RADIUS: f64 = 0.015;
pub const PEG_HALF_LENGTH: f64 = 0.035;
/// Inner half width of the box and the height of its walls above the table.
pub const BOX_INNER_HALF: f64 = 0.04;
pub const BOX_WALL_HEIGHT: f64 = 0.07;
const BOX_WALL_HALF_THICKNESS: f64 = 0.006;
pub const SUCCESS_DISTANCE: f64 = 0.05;

/// The peg-in-box task.
#[derive(Debug, Default)]
pub struct PegInBox {
    peg: Option<FreeObject>,
    box_mocap: usize,
}

impl PegInBox {
    pub fn new() -> Self {
        Self::default()
    }

    fn peg(&self) -> &FreeObject {
        self.peg.as_ref().expect("peg_in_box task used before bind")
    }

    /// World position of the peg's centre.
    pub fn peg_pos(&self, sim: &Sim) -> Vector3<f64> {
        self.peg().pos(&sim.data)
    }

    /// World position of the box's reference point.
    pub fn box_pos(&self, sim: &Sim) -> Vector3<f64> {
        Vector3::from(sim.data.mocap_pos()[self.box_mocap])
    }

    /// Moves the box so that its reference point is at `pos` (its walls stand on the table).
    pub fn set_box(&self, sim: &mut Sim, pos: Vector3<f64>) {
        sim.data.mocap_pos_mut()[self.box_mocap] = pos.into();
    }

    fn box_xml() -> String {
        let (inner, t) = (BOX_INNER_HALF, BOX_WALL_HALF_THICKNESS);
        let half_height = BOX_WALL_HEIGHT / 2.0;
        // Wall centres relative to the reference point, which sits at BOX_CENTRE.z above the floor.
        let z = TABLE_TOP + half_height - BOX_CENTRE.z;
        let offset = inner + t;
        let long = inner + 2.0 * t;
        let wall = |x: f64, y: f64, sx: f64, sy: f64| {
            format!(
                r#"<geom type="box" pos="{x} {y} {z}" size="{sx} {sy} {half_height}" rgba="0.55 0.35 0.2 1" condim="3"/>"#
            )
        };
        format!(
            r#"<body name="box" mocap="true" pos="{} {} {}">
      {}
      {}
      {}
      {}
      <geom type="cylinder" pos="0 0 {}" size="{inner} 0.001" rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>"#,
            BOX_CENTRE.x,
            BOX_CENTRE.y,
            BOX_CENTRE.z,
            wall(offset, 0.0, t, long),
            wall(-offset, 0.0, t, long),
            wall(0.0, offset, long, t),
            wall(0.0, -offset, long, t),
            TABLE_TOP - BOX_CENTRE.z + 0.0015,
        )
    }
}

impl Task for PegInBox {
    fn id(&self) -> &'static str {
        "xarm/peg_in_box"
    }

    fn scene(&self) -> SceneParts {
        let peg_z = crate::sim::robot::GRASP_OFFSET + PEG_DROP;
        let hand = format!(
            r#"<body name="peg" pos="0 0 {peg_z}">
                      <geom type="cylinder" size="{PEG_RADIUS} {PEG_HALF_LENGTH}" rgba="0.9 0.6 0.1 1" density="300" condim="3"/>
                      <geom type="cylinder" fromto="0 0 -0.075 0 0 -{PEG_HALF_LENGTH}" size="0.006" rgba="0.6 0.6 0.6 1" contype="0" conaffinity="0" density="0"/>
                    </body>"#
        );
        SceneParts { worldbody: Self::box_xml(), hand, ..SceneParts::default() }
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), Error> {
        self.peg = Some(FreeObject::bind_carried(model, "peg")?);
        self.box_mocap = mocap_index(model, "box")?;
        Ok(())
    }

    fn controls_gripper(&self) -> bool {
        false
    }

    fn state_dim(&self) -> usize {
        OBJECT_GOAL_STATE_DIM
    }

    fn gripper_start(&self, noise: Vector3<f64>) -> Vector3<f64> {
        Vector3::new(RESET_MOCAP.x, RESET_MOCAP.y, START_HEIGHT) + noise
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng) {
        let mut uniform = |half: f64| rng.random_range(-half..=half);
        let pos = BOX_CENTRE + Vector3::new(uniform(BOX_NOISE), uniform(BOX_NOISE), 0.0);
        self.set_box(sim, pos);
    }

    fn mark_step_start(&mut self, sim: &Sim) {
        if let Some(peg) = self.peg.as_mut() {
            peg.mark_step_start(&sim.data);
        }
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f32>) {
        observe_object_and_goal(sim, self.peg(), self.box_pos(sim), out);
    }

    fn reward(&self, sim: &Sim, action: &[f32]) -> f64 {
        let d = self.peg_pos(sim) - self.box_pos(sim);
        let d_xy = d.xy().norm();
        let over_box = if d_xy <= 0.045 { 2.0 - 6.0 * d.norm() } else { 0.0 };
        over_box - 0.2 * xyz_norm_squared(action) - d_xy
    }

    /// Over the box at most 2 (peg in it); else −6 d − 0.2 ‖a‖² − d_xy at worst.
    fn reward_range(&self) -> (f64, f64) {
        let span = super::SCENE_SPAN;
        (-(7.0 * span + 0.2 * super::MAX_XYZ_NORM_SQUARED), 2.0)
    }

    fn is_success(&self, sim: &Sim) -> bool {
        (self.peg_pos(sim) - self.box_pos(sim)).norm() <= SUCCESS_DISTANCE
    }

    fn mixed_quality_noise(&self, hold_steps: u32) -> f64 {
        super::calibrated_noise(0.12, 0.085, hold_steps)
    }

    /// Carries the peg over the box clear of its walls, then lowers it straight in.
    fn expert_action(&self, sim: &Sim) -> Vec<f32> {
        let eef = sim.robot.eef(&sim.data);
        let peg = self.peg_pos(sim);
        let target = self.box_pos(sim);
        let clear_z = TABLE_TOP + BOX_WALL_HEIGHT + PEG_HALF_LENGTH + 0.03;
        let xy_error = (target.xy() - peg.xy()).norm();
        let peg_to_eef = eef - peg;
        if xy_error < 0.008 {
            let inside = Vector3::new(target.x, target.y, target.z) + peg_to_eef;
            return move_towards(sim, &inside, FULL_STEP, None);
        }
        if peg.z < clear_z - 0.01 && xy_error > 0.02 {
            return move_towards(
                sim,
                &Vector3::new(eef.x, eef.y, clear_z + peg_to_eef.z),
                FULL_STEP,
                None,
            );
        }
        let above = Vector3::new(target.x, target.y, clear_z.max(peg.z)) + peg_to_eef;
        move_towards(sim, &above, FULL_STEP, None)
    }
}
