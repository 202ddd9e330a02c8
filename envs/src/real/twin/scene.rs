//! The twin's scenes: the real tasks' objects in the MuJoCo xArm scene (seed B.1), and their
//! transfer variants: a second red prism, a ketchup-like bottle held off-centre, two distractors,
//! a green octagonal prism.

use crate::sim::object::FreeObject;
use crate::sim::scene::{mocap_index, SceneParts};
use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// The robot's base (link0) in the scene's world frame; the controller speaks in this frame.
pub const BASE: Vector3<f64> = Vector3::new(1.09, 0.28, 0.655);
/// Height of the table top in the world frame.
pub const TABLE_TOP: f64 = 0.5425;
/// Circumradius and half height of the hexagonal (and octagonal) prisms.
pub const PRISM_RADIUS: f64 = 0.025;
pub const PRISM_HALF_HEIGHT: f64 = 0.03;
/// Half side of the blue reach target.
pub const TARGET_HALF_SIZE: f64 = 0.04;

/// A twin scene: the task and the variant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TwinScene {
    /// A red hexagonal prism held by the gripper, a blue square target on the table.
    Reach,
    /// Reach with a second red prism standing on the table.
    ReachTwoPrisms,
    /// Reach holding a small red ketchup-like bottle whose bottom is off the gripper's axis.
    ReachKetchup,
    /// A red hexagonal prism to grasp and lift.
    Pick,
    /// Pick with two distractors of other shapes and colours.
    PickDistractors,
    /// Pick of a green octagonal prism.
    PickOctagon,
}

impl TwinScene {
    pub const ALL: [TwinScene; 6] = [
        Self::Reach,
        Self::ReachTwoPrisms,
        Self::ReachKetchup,
        Self::Pick,
        Self::PickDistractors,
        Self::PickOctagon,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Reach => "reach",
            Self::ReachTwoPrisms => "reach-two-prisms",
            Self::ReachKetchup => "reach-ketchup",
            Self::Pick => "pick",
            Self::PickDistractors => "pick-distractors",
            Self::PickOctagon => "pick-octagon",
        }
    }

    /// The scene of a name; the error lists them.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|s| s.name() == name).ok_or_else(|| {
            let names: Vec<_> = Self::ALL.iter().map(|s| s.name()).collect();
            format!("unknown twin scene {name:?}; scenes: {}", names.join(", "))
        })
    }

    /// Whether the object is held by the hand (reach) rather than resting on the table (pick).
    pub fn holds_object(self) -> bool {
        matches!(self, Self::Reach | Self::ReachTwoPrisms | Self::ReachKetchup)
    }

    /// What the scene adds to the base xArm scene.
    pub fn parts(self) -> SceneParts {
        let mut assets = prism_mesh("hex_prism", 6) + &prism_mesh("oct_prism", 8);
        assets.push_str(r#"<material name="target_blue" rgba="0.1 0.2 0.9 1"/>"#);
        let red = "0.85 0.1 0.1 1";
        let grasp = crate::sim::robot::GRASP_OFFSET;
        let (hand, mut worldbody) = if self.holds_object() {
            let held = match self {
                // The bottle stands off the gripper's axis by 3 cm: its bottom is not below the TCP.
                Self::ReachKetchup => format!(
                    r#"<body name="held" pos="0.03 0 {z}">
                      <geom type="cylinder" size="0.022 0.045" rgba="{red}" contype="0" conaffinity="0" density="0"/>
                      <geom type="cylinder" pos="0 0 -0.055" size="0.01 0.012" rgba="0.95 0.95 0.95 1" contype="0" conaffinity="0" density="0"/>
                    </body>"#,
                    z = grasp + 0.03
                ),
                _ => format!(
                    r#"<body name="held" pos="0 0 {z}">
                      <geom type="mesh" mesh="hex_prism" rgba="{red}" contype="0" conaffinity="0" density="0"/>
                    </body>"#,
                    z = grasp + 0.01
                ),
            };
            let target = format!(
                r#"<body name="target" mocap="true" pos="1.55 0.3 {z}">
      <geom type="box" size="{h} {h} 0.001" material="target_blue" contype="0" conaffinity="0"/>
    </body>"#,
                z = TABLE_TOP + 0.001,
                h = TARGET_HALF_SIZE
            );
            (held, target)
        } else {
            let (mesh, rgba) = match self {
                Self::PickOctagon => ("oct_prism", "0.1 0.75 0.2 1"),
                _ => ("hex_prism", red),
            };
            let object = free_body("object", &format!(r#"type="mesh" mesh="{mesh}""#), rgba);
            (String::new(), object)
        };
        match self {
            Self::ReachTwoPrisms => worldbody.push_str(&format!(
                r#"<body name="decoy" mocap="true" pos="1.5 0.1 {z}">
      <geom type="mesh" mesh="hex_prism" rgba="{red}" contype="0" conaffinity="0"/>
    </body>"#,
                z = TABLE_TOP + PRISM_HALF_HEIGHT
            )),
            Self::PickDistractors => {
                worldbody.push_str(&free_body(
                    "distractor_a",
                    r#"type="sphere" size="0.025""#,
                    "0.95 0.85 0.1 1",
                ));
                worldbody.push_str(&free_body(
                    "distractor_b",
                    r#"type="box" size="0.02 0.03 0.02""#,
                    "0.55 0.2 0.7 1",
                ));
            }
            _ => {}
        }
        SceneParts { assets, worldbody, hand }
    }
}

/// A convex prism mesh with `sides` sides, upright, centred at its body's origin.
fn prism_mesh(name: &str, sides: usize) -> String {
    let mut vertices = Vec::new();
    for z in [-PRISM_HALF_HEIGHT, PRISM_HALF_HEIGHT] {
        for k in 0..sides {
            let angle = 2.0 * std::f64::consts::PI * k as f64 / sides as f64;
            vertices.push(format!(
                "{:.5} {:.5} {z}",
                PRISM_RADIUS * angle.cos(),
                PRISM_RADIUS * angle.sin()
            ));
        }
    }
    format!(r#"<mesh name="{name}" vertex="{}"/>"#, vertices.join(" "))
}

/// A free body with one geom (placed by [`TwinObjects::arrange`]).
fn free_body(name: &str, geom: &str, rgba: &str) -> String {
    format!(
        r#"<body name="{name}" pos="1.5 0.3 0.7">
      <freejoint name="{name}_joint"/>
      <geom name="{name}_geom" {geom} rgba="{rgba}" density="400" condim="4" priority="1" friction="1.2 0.01 0.001"/>
    </body>"#
    )
}

/// The scene's bodies in the compiled model, and where the object started.
pub struct TwinObjects {
    pub scene: TwinScene,
    /// The held object (reach) or the object to pick.
    pub object: FreeObject,
    object_geom: Option<usize>,
    pads: [usize; 2],
    target_mocap: Option<usize>,
    decoy_mocap: Option<usize>,
    distractors: Vec<FreeObject>,
    pub object_start: Vector3<f64>,
}

impl TwinObjects {
    pub fn bind(scene: TwinScene, model: &MjModel) -> Result<Self, Error> {
        let geom = |name: &str| {
            model
                .name_to_id(MjtObjBase::mjOBJ_GEOM, name)
                .ok_or_else(|| Error::internal(format!("the twin scene has no geom {name:?}")))
        };
        let object = if scene.holds_object() {
            FreeObject::bind_carried(model, "held")?
        } else {
            FreeObject::bind(model, "object")?
        };
        let distractors = if scene == TwinScene::PickDistractors {
            vec![FreeObject::bind(model, "distractor_a")?, FreeObject::bind(model, "distractor_b")?]
        } else {
            Vec::new()
        };
        Ok(Self {
            scene,
            object,
            object_geom: if scene.holds_object() { None } else { Some(geom("object_geom")?) },
            pads: [geom("left_pad")?, geom("right_pad")?],
            target_mocap: if scene.holds_object() {
                Some(mocap_index(model, "target")?)
            } else {
                None
            },
            decoy_mocap: if scene == TwinScene::ReachTwoPrisms {
                Some(mocap_index(model, "decoy")?)
            } else {
                None
            },
            distractors,
            object_start: Vector3::zeros(),
        })
    }

    /// Places the target, the object and the other bodies for a new episode, inside `area`
    /// (base-frame xy centre and half extent of where objects may go).
    pub fn arrange(
        &mut self,
        data: &mut MjData<Arc<MjModel>>,
        rng: &mut ChaCha8Rng,
        area: ([f64; 2], f64),
    ) {
        let (centre, half) = area;
        let draw = |rng: &mut ChaCha8Rng| {
            Vector3::new(
                BASE.x + centre[0] + rng.random_range(-half..=half),
                BASE.y + centre[1] + rng.random_range(-half..=half),
                0.0,
            )
        };
        // Draws a place at least `gap` away (horizontally) from every place in `taken`.
        let apart = |rng: &mut ChaCha8Rng, taken: &[Vector3<f64>], gap: f64| loop {
            let p = draw(rng);
            if taken.iter().all(|t| (t.xy() - p.xy()).norm() >= gap) {
                return p;
            }
        };
        let mut taken = Vec::new();
        if let Some(target) = self.target_mocap {
            let p = apart(rng, &taken, 0.0);
            data.mocap_pos_mut()[target] = [p.x, p.y, TABLE_TOP + 0.001];
            taken.push(p);
        }
        if let Some(decoy) = self.decoy_mocap {
            let p = apart(rng, &taken, 0.1);
            data.mocap_pos_mut()[decoy] = [p.x, p.y, TABLE_TOP + PRISM_HALF_HEIGHT];
        }
        if !self.scene.holds_object() {
            let p = apart(rng, &taken, 0.0);
            let rest = Vector3::new(p.x, p.y, TABLE_TOP + PRISM_HALF_HEIGHT + 0.001);
            let yaw: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let quat = [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
            self.object.set_pose(data, rest, quat);
            taken.push(p);
            for (i, distractor) in self.distractors.iter().enumerate() {
                let p = apart(rng, &taken, 0.09);
                let half_height = if i == 0 { 0.025 } else { 0.02 };
                distractor.set_pose(
                    data,
                    Vector3::new(p.x, p.y, TABLE_TOP + half_height + 0.001),
                    [1.0, 0.0, 0.0, 0.0],
                );
                taken.push(p);
            }
        }
        crate::sim::physics::forward(data);
        self.object_start = self.object.pos(data);
    }

    /// World position of the target's centre (reach scenes).
    pub fn target(&self, data: &MjData<Arc<MjModel>>) -> Option<Vector3<f64>> {
        self.target_mocap.map(|m| Vector3::from(data.mocap_pos()[m]))
    }

    /// Whether both finger pads touch the object (always true for a held object).
    pub fn grasped(&self, data: &MjData<Arc<MjModel>>) -> bool {
        let Some(object) = self.object_geom else { return true };
        let touching = |pad: usize| {
            data.contact().iter().any(|c| {
                (c.geom[0] as usize == pad && c.geom[1] as usize == object)
                    || (c.geom[1] as usize == pad && c.geom[0] as usize == object)
            })
        };
        touching(self.pads[0]) && touching(self.pads[1])
    }

    /// Height of the object's lowest point above the table.
    pub fn clearance(&self, data: &MjData<Arc<MjModel>>) -> f64 {
        let half_height = match self.scene {
            TwinScene::ReachKetchup => 0.045,
            _ => PRISM_HALF_HEIGHT,
        };
        self.object.pos(data).z - half_height - TABLE_TOP
    }
}
