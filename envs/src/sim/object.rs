//! Free-floating task objects (cube, sphere, cylinder, peg): their MJCF, pose, and displacement per
//! env step.

use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use nalgebra::{UnitQuaternion, Vector3};
use std::sync::Arc;

/// The shape of a task object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A cube of this half size.
    Cube(f64),
    /// A sphere of this radius.
    Sphere(f64),
    /// An upright cylinder of this radius and half height.
    Cylinder(f64, f64),
}

impl Shape {
    /// Height of the shape's centre above its resting surface.
    pub fn half_height(self) -> f64 {
        match self {
            Shape::Cube(h) => h,
            Shape::Sphere(r) => r,
            Shape::Cylinder(_, h) => h,
        }
    }

    /// Horizontal half extent (for approach distances).
    pub fn half_width(self) -> f64 {
        match self {
            Shape::Cube(h) => h,
            Shape::Sphere(r) => r,
            Shape::Cylinder(r, _) => r,
        }
    }

    /// The MJCF `type` and `size` attributes of the shape's geom.
    pub fn geom_attributes(self) -> String {
        match self {
            Shape::Cube(h) => format!(r#"type="box" size="{h} {h} {h}""#),
            Shape::Sphere(r) => format!(r#"type="sphere" size="{r}""#),
            Shape::Cylinder(r, h) => format!(r#"type="cylinder" size="{r} {h}""#),
        }
    }
}

/// The MJCF of a free body named `name` with one geom. The geom's priority makes its own contact
/// parameters govern its contacts: sliding friction 0.6, so that an object pushed at pad height
/// slides rather than tips (with friction 1 it tips: μ × push height > half width), and rolling
/// friction (condim 6), so that a pushed sphere comes to rest.
pub fn free_body_xml(
    name: &str,
    shape: Shape,
    pos: Vector3<f64>,
    density: f64,
    rgba: &str,
) -> String {
    format!(
        r#"<body name="{name}" pos="{} {} {}">
      <freejoint name="{name}_joint"/>
      <geom name="{name}_geom" {} density="{density}" rgba="{rgba}" condim="6" priority="1" friction="0.6 0.005 0.005"/>
    </body>"#,
        pos.x,
        pos.y,
        pos.z,
        shape.geom_attributes()
    )
}

/// A task body of the compiled scene (free, or carried by the robot), with its pose at the start of
/// the current env step.
#[derive(Clone, Debug)]
pub struct FreeObject {
    body: usize,
    /// qpos and qvel addresses of the free joint; `None` for a body without one.
    joint: Option<(usize, usize)>,
    start_pos: Vector3<f64>,
    start_quat: UnitQuaternion<f64>,
}

impl FreeObject {
    /// Finds the free body `name` (created by [`free_body_xml`]).
    pub fn bind(model: &MjModel, name: &str) -> Result<Self, Error> {
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| Error::internal(format!("the scene has no body {name:?}")))?;
        let joint = model
            .name_to_id(MjtObjBase::mjOBJ_JOINT, &format!("{name}_joint"))
            .ok_or_else(|| Error::internal(format!("body {name:?} has no free joint")))?;
        let joint = Some((model.jnt_qposadr()[joint] as usize, model.jnt_dofadr()[joint] as usize));
        Ok(Self {
            body,
            joint,
            start_pos: Vector3::zeros(),
            start_quat: UnitQuaternion::identity(),
        })
    }

    /// Tracks the body `name`, which has no joint of its own (e.g. a peg carried by the hand).
    pub fn bind_carried(model: &MjModel, name: &str) -> Result<Self, Error> {
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| Error::internal(format!("the scene has no body {name:?}")))?;
        Ok(Self {
            body,
            joint: None,
            start_pos: Vector3::zeros(),
            start_quat: UnitQuaternion::identity(),
        })
    }

    /// World position of the body.
    pub fn pos(&self, data: &MjData<Arc<MjModel>>) -> Vector3<f64> {
        Vector3::from(data.xpos()[self.body])
    }

    /// Orientation quaternion (w, x, y, z) of the body.
    pub fn quat(&self, data: &MjData<Arc<MjModel>>) -> [f64; 4] {
        data.xquat()[self.body]
    }

    /// Places a free body at `pos` with orientation `quat` (w, x, y, z), at rest.
    ///
    /// # Panics
    /// If the body has no free joint (it was bound with [`FreeObject::bind_carried`]).
    pub fn set_pose(&self, data: &mut MjData<Arc<MjModel>>, pos: Vector3<f64>, quat: [f64; 4]) {
        let (qpos_adr, qvel_adr) = self.joint.expect("only free bodies can be placed");
        let qpos = data.qpos_mut();
        qpos[qpos_adr..qpos_adr + 3].copy_from_slice(pos.as_slice());
        qpos[qpos_adr + 3..qpos_adr + 7].copy_from_slice(&quat);
        data.qvel_mut()[qvel_adr..qvel_adr + 6].fill(0.0);
    }

    /// Remembers the current pose as the start of an env step.
    pub fn mark_step_start(&mut self, data: &MjData<Arc<MjModel>>) {
        self.start_pos = self.pos(data);
        self.start_quat = unit_quat(self.quat(data));
    }

    /// Displacement since the start of the env step.
    pub fn velocity(&self, data: &MjData<Arc<MjModel>>) -> Vector3<f64> {
        self.pos(data) - self.start_pos
    }

    /// Rotation since the start of the env step, as a world-frame rotation vector.
    pub fn angular_velocity(&self, data: &MjData<Arc<MjModel>>) -> Vector3<f64> {
        (unit_quat(self.quat(data)) * self.start_quat.inverse()).scaled_axis()
    }
}

fn unit_quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}
