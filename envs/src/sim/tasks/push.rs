//! `xarm/push` and its transfer variants: push an object to a goal on the table.
//!
//! The variants are data ([`PushVariant`]): the object's shape, the lighting, and an optional
//! obstacle between the object and the goal. The nine named presets are this project's reading of
//! the paper's transfer settings (seed B.2).

use super::{
    move_towards, observe_object_and_goal, xyz_norm_squared, Sim, Task, FULL_STEP,
    OBJECT_GOAL_STATE_DIM,
};
use crate::sim::object::{free_body_xml, FreeObject, Shape};
use crate::sim::scene::{goal_marker_xml, mocap_index, SceneParts};
use fowm_proto::Error;
use mujoco_rs::prelude::MjModel;
use nalgebra::{Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Height of the table top.
pub const TABLE_TOP: f64 = 0.5425;
/// Nominal object start: c − (0.25, 0, 0.07), resting on the table; U(±0.08) in x and y.
pub const OBJECT_START: Vector3<f64> = Vector3::new(1.405, 0.3, 0.56625); // c − (0.25, 0, 0.07)
pub const OBJECT_NOISE: f64 = 0.08;
/// Nominal goal; U(±0.1) in x and y.
pub const GOAL_CENTRE: Vector3<f64> = Vector3::new(1.600, 0.200, 0.545);
pub const GOAL_NOISE: f64 = 0.1;
pub const SUCCESS_DISTANCE: f64 = 0.05;
pub const ACTION_PENALTY: f64 = 0.15;
/// Object size: the cube's half size; the sphere's radius and the cylinder's radius and half height.
pub const OBJECT_HALF_SIZE: f64 = 0.024;
pub const OBJECT_DENSITY: f64 = 50_000.0;
/// Obstacle: a post on the object–goal line, halfway, of this radius and half height.
pub const OBSTACLE_RADIUS: f64 = 0.02;
pub const OBSTACLE_HALF_HEIGHT: f64 = 0.03;
/// With an obstacle, the goal is resampled until it is at least this far from the object.
pub const OBSTACLE_MIN_SPAN: f64 = 0.16;

/// The object pushed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PushObject {
    Cube,
    Sphere,
    Cylinder,
}

impl PushObject {
    pub fn shape(self) -> Shape {
        match self {
            PushObject::Cube => Shape::Cube(OBJECT_HALF_SIZE),
            PushObject::Sphere => Shape::Sphere(OBJECT_HALF_SIZE),
            PushObject::Cylinder => Shape::Cylinder(OBJECT_HALF_SIZE, OBJECT_HALF_SIZE),
        }
    }

    /// Room the expert leaves between the object and the obstacle when going round it: a cylinder's
    /// curved side deflects it further off the push line, and it tips if pressed against the post.
    pub fn detour_margin(self) -> f64 {
        match self {
            PushObject::Cylinder => 0.04,
            PushObject::Cube | PushObject::Sphere => 0.03,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            PushObject::Cube => "cube",
            PushObject::Sphere => "sphere",
            PushObject::Cylinder => "cylinder",
        }
    }
}

/// A push setting: object × condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PushVariant {
    pub object: PushObject,
    /// Brighter lighting: two strong extra lights and more ambient light.
    pub bright: bool,
    /// A post on the straight path from the object to the goal.
    pub obstacle: bool,
}

impl PushVariant {
    /// The plain push task (`xarm/push` = `xarm/push-cube`).
    pub const DEFAULT: Self = Self { object: PushObject::Cube, bright: false, obstacle: false };

    /// The nine transfer presets and their task ids.
    pub fn presets() -> Vec<(&'static str, PushVariant)> {
        let mut presets = Vec::new();
        for (object, ids) in [
            (
                PushObject::Cube,
                ["xarm/push-cube", "xarm/push-cube-bright", "xarm/push-cube-obstacle"],
            ),
            (
                PushObject::Sphere,
                ["xarm/push-sphere", "xarm/push-sphere-bright", "xarm/push-sphere-obstacle"],
            ),
            (
                PushObject::Cylinder,
                ["xarm/push-cylinder", "xarm/push-cylinder-bright", "xarm/push-cylinder-obstacle"],
            ),
        ] {
            presets.push((ids[0], PushVariant { object, bright: false, obstacle: false }));
            presets.push((ids[1], PushVariant { object, bright: true, obstacle: false }));
            presets.push((ids[2], PushVariant { object, bright: false, obstacle: true }));
        }
        presets
    }
}

/// The push task.
#[derive(Debug)]
pub struct Push {
    id: &'static str,
    variant: PushVariant,
    object: Option<FreeObject>,
    goal_mocap: usize,
    obstacle_mocap: Option<usize>,
}

impl Push {
    pub fn new(id: &'static str, variant: PushVariant) -> Self {
        Self { id, variant, object: None, goal_mocap: 0, obstacle_mocap: None }
    }

    pub fn variant(&self) -> PushVariant {
        self.variant
    }

    fn object(&self) -> &FreeObject {
        self.object.as_ref().expect("push task used before bind")
    }

    /// World position of the object.
    pub fn object_pos(&self, sim: &Sim) -> Vector3<f64> {
        self.object().pos(&sim.data)
    }

    /// World position of the goal.
    pub fn goal(&self, sim: &Sim) -> Vector3<f64> {
        Vector3::from(sim.data.mocap_pos()[self.goal_mocap])
    }

    /// Moves the goal (world frame).
    pub fn set_goal(&self, sim: &mut Sim, goal: Vector3<f64>) {
        sim.data.mocap_pos_mut()[self.goal_mocap] = goal.into();
    }

    /// Places the object on the table at `xy`, upright and at rest.
    pub fn place_object(&self, sim: &mut Sim, xy: Vector2<f64>) {
        let z = TABLE_TOP + self.variant.object.shape().half_height();
        self.object().set_pose(&mut sim.data, Vector3::new(xy.x, xy.y, z), [1.0, 0.0, 0.0, 0.0]);
    }

    /// The obstacle's centre and the unit direction of the object–goal line it was placed on
    /// (kept in the post's orientation).
    pub fn obstacle(&self, sim: &Sim) -> Option<(Vector3<f64>, Vector2<f64>)> {
        self.obstacle_mocap.map(|m| {
            let q = sim.data.mocap_quat()[m];
            let yaw = 2.0 * q[3].atan2(q[0]);
            (Vector3::from(sim.data.mocap_pos()[m]), Vector2::new(yaw.cos(), yaw.sin()))
        })
    }

    /// Where the expert pushes the object next, and whether that is the goal itself: the goal, or,
    /// while the object is still on the near side of the obstacle, a waypoint beside the post and
    /// just past it.
    fn push_target(&self, sim: &Sim) -> (Vector2<f64>, bool) {
        let obj = self.object_pos(sim).xy();
        let goal = self.goal(sim).xy();
        let Some((obstacle, line)) = self.obstacle(sim) else { return (goal, true) };
        let obstacle = obstacle.xy();
        let radius = self.variant.object.shape().half_width();
        let before_post = (obj - obstacle).dot(&line) < OBSTACLE_RADIUS + radius;
        let target = if before_post { self.waypoint(obj, obstacle, line, radius) } else { goal };
        // Where the pads would stand to push towards the target; on the post, nudge the object
        // round the post instead (along the tangent nearer the target's direction).
        let along = (target - obj).normalize();
        let behind = obj - along * (radius + 0.03);
        if (behind - obstacle).norm() >= OBSTACLE_RADIUS + 0.03 {
            return (target, !before_post);
        }
        let radial = (obj - obstacle).normalize();
        let tangent = Vector2::new(-radial.y, radial.x);
        let tangent = if tangent.dot(&along) >= 0.0 { tangent } else { -tangent };
        (obj + (tangent + radial * 0.5).normalize() * 0.06, false)
    }

    /// A waypoint beside the post and just past it, on the side the object is on.
    fn waypoint(
        &self,
        obj: Vector2<f64>,
        obstacle: Vector2<f64>,
        line: Vector2<f64>,
        radius: f64,
    ) -> Vector2<f64> {
        let across = Vector2::new(-line.y, line.x);
        let side = if (obj - obstacle).dot(&across) >= 0.0 { 1.0 } else { -1.0 };
        let beside = OBSTACLE_RADIUS + radius + self.variant.object.detour_margin();
        obstacle + across * side * beside + line * (OBSTACLE_RADIUS + radius + 0.01)
    }
}

impl Task for Push {
    fn id(&self) -> &'static str {
        self.id
    }

    fn scene(&self) -> SceneParts {
        let shape = self.variant.object.shape();
        let mut worldbody = goal_marker_xml("goal", r#"type="cylinder" size="0.045 0.001""#);
        worldbody.push_str(&free_body_xml(
            "object",
            shape,
            OBJECT_START,
            OBJECT_DENSITY,
            "0.1 0.75 0.2 1",
        ));
        if self.variant.obstacle {
            worldbody.push_str(&format!(
                r#"<body name="obstacle" mocap="true" pos="1.5 0.25 {z}">
      <geom type="cylinder" size="{OBSTACLE_RADIUS} {OBSTACLE_HALF_HEIGHT}" rgba="0.3 0.35 0.8 1" condim="3"/>
    </body>"#,
                z = TABLE_TOP + OBSTACLE_HALF_HEIGHT
            ));
        }
        if self.variant.bright {
            worldbody.push_str(
                r#"<light name="bright0" directional="true" castshadow="false" pos="1.6 0.6 2.5" dir="0 -0.3 -1" diffuse="0.8 0.8 0.8" specular="0 0 0"/>
    <light name="bright1" directional="true" castshadow="false" pos="1.0 0.3 2.5" dir="0.5 0 -1" diffuse="0.6 0.6 0.6" specular="0 0 0"/>"#,
            );
        }
        SceneParts { worldbody, ..SceneParts::default() }
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), Error> {
        self.object = Some(FreeObject::bind(model, "object")?);
        self.goal_mocap = mocap_index(model, "goal")?;
        self.obstacle_mocap =
            if self.variant.obstacle { Some(mocap_index(model, "obstacle")?) } else { None };
        Ok(())
    }

    fn controls_gripper(&self) -> bool {
        false
    }

    fn state_dim(&self) -> usize {
        OBJECT_GOAL_STATE_DIM
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng) {
        let mut uniform = |half: f64| rng.random_range(-half..=half);
        let obj = OBJECT_START.xy() + Vector2::new(uniform(OBJECT_NOISE), uniform(OBJECT_NOISE));
        let mut goal = GOAL_CENTRE + Vector3::new(uniform(GOAL_NOISE), uniform(GOAL_NOISE), 0.0);
        if let Some(obstacle) = self.obstacle_mocap {
            // Room for the obstacle between the two: resample the goal (a bounded number of times).
            for _ in 0..64 {
                if (goal.xy() - obj).norm() >= OBSTACLE_MIN_SPAN {
                    break;
                }
                goal = GOAL_CENTRE + Vector3::new(uniform(GOAL_NOISE), uniform(GOAL_NOISE), 0.0);
            }
            let middle = (obj + goal.xy()) / 2.0;
            let along = (goal.xy() - obj).normalize();
            let yaw = along.y.atan2(along.x);
            sim.data.mocap_pos_mut()[obstacle] =
                [middle.x, middle.y, TABLE_TOP + OBSTACLE_HALF_HEIGHT];
            sim.data.mocap_quat_mut()[obstacle] = [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
        }
        self.place_object(sim, obj);
        self.set_goal(sim, goal);
    }

    fn mark_step_start(&mut self, sim: &Sim) {
        if let Some(object) = self.object.as_mut() {
            object.mark_step_start(&sim.data);
        }
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f32>) {
        observe_object_and_goal(sim, self.object(), self.goal(sim), out);
    }

    fn reward(&self, sim: &Sim, action: &[f32]) -> f64 {
        -((self.object_pos(sim) - self.goal(sim)).norm()
            + ACTION_PENALTY * xyz_norm_squared(action))
    }

    fn reward_range(&self) -> (f64, f64) {
        (-(super::SCENE_SPAN + ACTION_PENALTY * super::MAX_XYZ_NORM_SQUARED), 0.0)
    }

    fn is_success(&self, sim: &Sim) -> bool {
        (self.object_pos(sim) - self.goal(sim)).norm() <= SUCCESS_DISTANCE
    }

    /// Measured for a middle success band per object (the sphere rolls on, the cylinder's
    /// curved side deflects it).
    fn mixed_quality_noise(&self, hold_steps: u32) -> f64 {
        let (one, two) = match self.variant.object {
            PushObject::Cube => (0.5, 0.25),
            PushObject::Sphere => (0.3, 0.2),
            PushObject::Cylinder => (0.4, 0.2),
        };
        super::calibrated_noise(one, two, hold_steps)
    }

    /// Comes down behind the object (seen from the push target) and pushes it along the line,
    /// steering back onto the line while low behind the object rather than lifting off. It blends
    /// where the expert it replaced switched (sliding behind and pushing; travelling and coming
    /// down), so that a learner can imitate it from its data (docs/tasks.md).
    fn expert_action(&self, sim: &Sim) -> Vec<f32> {
        let eef = sim.robot.eef(&sim.data);
        let obj = self.object_pos(sim);
        let (target, at_goal) = self.push_target(sim);
        let radius = self.variant.object.shape().half_width();
        let to_target = target - obj.xy();
        let distance = to_target.norm();
        let safe_z = obj.z + radius + 0.06;
        if at_goal && distance < 0.025 {
            // On target (well inside the success radius): hands off.
            return move_towards(sim, &Vector3::new(eef.x, eef.y, safe_z), FULL_STEP, None);
        }
        // Waypoints are passed through, not stopped at: aim a little beyond them.
        let along = to_target / distance;
        let distance = if at_goal { distance } else { distance + 0.03 };
        let push_z = TABLE_TOP + 0.024;
        let behind = obj.xy() - along * (radius + 0.03);
        let relative = eef.xy() - obj.xy();
        let ahead = relative.dot(&along);
        let lateral = (relative - along * ahead).norm();
        let low = eef.z < push_z + 0.03;
        if low && ahead < -(radius + 0.005) {
            // Low behind the object: push it a fraction of the way (slowing near the target so
            // it does not slide past), the more the nearer the pads are to the push line and to
            // the object; off the line, slide back behind it first.
            let close = ((radius + 0.08 + ahead) / 0.03).clamp(0.0, 1.0);
            let on_line = ((0.03 - lateral) / 0.02).clamp(0.0, 1.0) * close;
            let aim = obj.xy() + along * ((0.5 * distance).min(0.04) - radius - 0.01);
            let correction = (behind - eef.xy()) - along * (behind - eef.xy()).dot(&along);
            let next = behind + (aim + correction - behind) * on_line;
            // Spheres roll on and cylinders slide off after a push: push them more gently.
            let top_speed = if self.variant.object == PushObject::Cube { 0.04 } else { 0.03 };
            let speed = (0.5 * distance).clamp(0.01, top_speed);
            let speed = FULL_STEP + (speed - FULL_STEP) * close;
            return move_towards(sim, &Vector3::new(next.x, next.y, push_z), speed, None);
        }
        if eef.z < safe_z - 0.01 && ahead >= -(radius + 0.005) {
            let side = relative - along * ahead;
            if ahead < 0.0 && lateral >= radius + 0.005 {
                // Low beside the object's rear half: back off along the push line, clear of it,
                // to behind it.
                let back = obj.xy() - along * (radius + 0.03) + side;
                return move_towards(sim, &Vector3::new(back.x, back.y, push_z), FULL_STEP, None);
            }
            // Too low to travel, ahead of the object: rise first, backing away from it.
            let away =
                if relative.norm() > 1e-6 { relative.normalize() * 0.02 } else { Vector2::zeros() };
            return move_towards(
                sim,
                &Vector3::new(eef.x + away.x, eef.y + away.y, safe_z),
                FULL_STEP,
                None,
            );
        }
        // Travel to behind the object, coming down as the pads near it.
        let height = (((eef.xy() - behind).norm() - 0.005) / 0.025).clamp(0.0, 1.0);
        let z = push_z + (safe_z - push_z) * height;
        move_towards(sim, &Vector3::new(behind.x, behind.y, z), FULL_STEP, None)
    }
}
