//! The simulated xArm 7: end-effector motion through the mocap weld, the workspace clamp, the
//! gripper, and what the tasks read off it (REFERENCE.md §1).

use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use std::sync::Arc;

/// The "table centre" reference point c; observations are expressed relative to it.
pub const TABLE_CENTRE: Vector3<f64> = Vector3::new(1.655, 0.3, 0.63625);
/// Physics steps (of 0.002 s) per env step.
pub const PHYSICS_STEPS_PER_ENV_STEP: usize = 40;
/// Seconds of simulated time per env step.
pub const STEP_SECONDS: f64 = 0.002 * PHYSICS_STEPS_PER_ENV_STEP as f64;
/// Metres the mocap moves per env step for an action component of 1.
pub const MOCAP_STEP: f64 = 1.0 / 20.0;
/// Nominal reset position of the gripper mocap (link7's flange).
pub const RESET_MOCAP: Vector3<f64> = Vector3::new(1.280, 0.295, 0.735);
/// Half width of the uniform noise added to the reset position on each axis.
pub const RESET_NOISE: f64 = 0.05;
/// Physics steps run after a reset so that contacts and the gripper settle.
pub const SETTLE_STEPS: usize = 10;
/// Distance of the grasp site from link7 along its z axis.
pub const GRASP_OFFSET: f64 = 0.16;

/// The end effector's allowed region: motion that would leave it is zeroed on that axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Workspace {
    pub low: Vector3<f64>,
    pub high: Vector3<f64>,
}

impl Workspace {
    /// The xArm tasks' workspace: x ∈ [c_x − 0.405, c_x + 0.045], y ∈ [c_y ± 0.3], z ∈ [0.2, 1.2].
    pub fn xarm() -> Self {
        let c = TABLE_CENTRE;
        Self {
            low: Vector3::new(c.x - 0.405, c.y - 0.3, 0.2),
            high: Vector3::new(c.x + 0.045, c.y + 0.3, 1.2),
        }
    }

    /// `delta` with each axis zeroed where moving from `position` by it would leave the workspace
    /// outwards (motion back inside is kept).
    pub fn clamp_motion(&self, position: &Vector3<f64>, delta: &Vector3<f64>) -> Vector3<f64> {
        let mut out = *delta;
        for axis in 0..3 {
            let target = position[axis] + delta[axis];
            let leaves_high = delta[axis] > 0.0 && target > self.high[axis];
            let leaves_low = delta[axis] < 0.0 && target < self.low[axis];
            if leaves_high || leaves_low {
                out[axis] = 0.0;
            }
        }
        out
    }
}

/// Indices of the robot's parts in a compiled scene.
#[derive(Clone, Debug)]
pub struct Robot {
    link7: usize,
    grasp_site: usize,
    mocap: usize,
    gripper_qpos: usize,
    /// Limits of the arm's joints, joint1..joint7 (the first dofs of the scene).
    arm_limits: Vec<(f64, f64)>,
    workspace: Workspace,
}

/// link7 points straight down: the mocap's fixed orientation (w, x, y, z).
const DOWN_QUAT: [f64; 4] = [0.0, 1.0, 0.0, 0.0];

impl Robot {
    /// Finds the robot in `model`.
    pub fn new(model: &MjModel) -> Result<Self, Error> {
        let find = |kind, name: &str| {
            model
                .name_to_id(kind, name)
                .ok_or_else(|| Error::internal(format!("the xArm scene has no {name:?}")))
        };
        let link7 = find(MjtObjBase::mjOBJ_BODY, "link7")?;
        let grasp_site = find(MjtObjBase::mjOBJ_SITE, "grasp")?;
        let gripper_joint = find(MjtObjBase::mjOBJ_JOINT, "left_knuckle_joint")?;
        let mocap = super::scene::mocap_index(model, "mocap")?;
        let gripper_qpos = model.jnt_qposadr()[gripper_joint] as usize;
        // The arm's joints come first in the scene, joint1..joint7, one dof each.
        let arm_limits =
            (0..7).map(|j| (model.jnt_range()[j][0], model.jnt_range()[j][1])).collect();
        Ok(Self {
            link7,
            grasp_site,
            mocap,
            gripper_qpos,
            arm_limits,
            workspace: Workspace::xarm(),
        })
    }

    pub fn workspace(&self) -> &Workspace {
        &self.workspace
    }

    /// Puts the arm at rest with link7 at `flange` pointing down (or as near as the joint limits
    /// allow: a few targets close to the base and high are out of reach), the mocap where link7 is,
    /// and the gripper open.
    pub fn place(&self, data: &mut MjData<Arc<MjModel>>, flange: &Vector3<f64>) {
        self.solve_arm_ik(data, flange);
        data.kinematics();
        let reached = data.xpos()[self.link7];
        data.qvel_mut().fill(0.0);
        data.mocap_pos_mut()[self.mocap] = reached;
        data.mocap_quat_mut()[self.mocap] = DOWN_QUAT;
        data.ctrl_mut().fill(-1.0);
        super::physics::forward(data);
    }

    /// Sets the mocap target for one env step: link7's current position plus `delta`, clamped to the
    /// workspace, and drives both gripper motors with `grip` (−1 opens, +1 closes).
    pub fn command(&self, data: &mut MjData<Arc<MjModel>>, delta: &Vector3<f64>, grip: f64) {
        let delta = self.workspace.clamp_motion(&self.eef(data), delta);
        let flange = Vector3::from(data.xpos()[self.link7]);
        data.mocap_pos_mut()[self.mocap] = (flange + delta).into();
        data.mocap_quat_mut()[self.mocap] = DOWN_QUAT;
        data.ctrl_mut().fill(grip.clamp(-1.0, 1.0));
    }

    /// Drives the mocap (link7's flange) to `flange`, pointing down; the gripper is left as it is.
    pub fn hold_at(&self, data: &mut MjData<Arc<MjModel>>, flange: &Vector3<f64>) {
        data.mocap_pos_mut()[self.mocap] = (*flange).into();
        data.mocap_quat_mut()[self.mocap] = DOWN_QUAT;
    }

    /// The body index of link7 (the flange).
    pub fn link7(&self) -> usize {
        self.link7
    }

    /// World position of the grasp site (the end effector).
    pub fn eef(&self, data: &MjData<Arc<MjModel>>) -> Vector3<f64> {
        Vector3::from(data.site_xpos()[self.grasp_site])
    }

    /// The gripper joint angle: 0 open, 0.85 closed.
    pub fn gripper_angle(&self, data: &MjData<Arc<MjModel>>) -> f64 {
        data.qpos()[self.gripper_qpos]
    }

    /// Damped least-squares IK of the 7 arm joints for link7 at `flange` pointing down, from the
    /// zero configuration and within the joint limits (deterministic).
    fn solve_arm_ik(&self, data: &mut MjData<Arc<MjModel>>, flange: &Vector3<f64>) {
        const ITERATIONS: usize = 100;
        const DAMPING: f64 = 1e-3;
        let target_rot = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        data.qpos_mut().fill(0.0);
        let nv = data.qvel().len();
        for _ in 0..ITERATIONS {
            data.kinematics();
            data.com_pos();
            let pos = Vector3::from(data.xpos()[self.link7]);
            let m = data.xmat()[self.link7];
            let rot = Matrix3::from_row_slice(&m);
            let pos_err = flange - pos;
            let rot_err = 0.5
                * (0..3).map(|i| rot.column(i).cross(&target_rot.column(i))).sum::<Vector3<f64>>();
            let err =
                SVector::<f64, 6>::from_iterator(pos_err.iter().chain(rot_err.iter()).copied());
            if err.norm() < 1e-9 {
                break;
            }
            let (jacp, jacr) = data.jac_body(true, true, self.link7);
            let jac = SMatrix::<f64, 6, 7>::from_fn(|r, c| {
                if r < 3 {
                    jacp[r * nv + c]
                } else {
                    jacr[(r - 3) * nv + c]
                }
            });
            let jjt = jac * jac.transpose() + SMatrix::<f64, 6, 6>::identity() * DAMPING;
            let Some(step) = jjt.lu().solve(&err) else { break };
            let dq = jac.transpose() * step;
            let qpos = data.qpos_mut();
            for (j, &(low, high)) in self.arm_limits.iter().enumerate() {
                qpos[j] = (qpos[j] + dq[j]).clamp(low, high);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamp_zeroes_outward_motion_only() {
        let ws = Workspace::xarm();
        let at_high_x = Vector3::new(ws.high.x - 0.01, 0.3, 0.6);
        let d = Vector3::new(0.05, 0.02, -0.03);
        assert_eq!(ws.clamp_motion(&at_high_x, &d), Vector3::new(0.0, 0.02, -0.03));
        let back_inside = Vector3::new(-0.05, 0.0, 0.0);
        assert_eq!(ws.clamp_motion(&at_high_x, &back_inside), back_inside);
        let at_low_z = Vector3::new(1.5, 0.3, 0.21);
        assert_eq!(ws.clamp_motion(&at_low_z, &Vector3::new(0.0, 0.0, -0.05)), Vector3::zeros());
        let outside_y = Vector3::new(1.5, ws.high.y + 0.1, 0.6);
        assert_eq!(ws.clamp_motion(&outside_y, &Vector3::new(0.0, 0.01, 0.0)), Vector3::zeros());
        assert_eq!(
            ws.clamp_motion(&outside_y, &Vector3::new(0.0, -0.01, 0.0)),
            Vector3::new(0.0, -0.01, 0.0)
        );
    }
}
