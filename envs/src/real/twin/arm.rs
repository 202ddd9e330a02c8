//! The twin's arm: the MuJoCo xArm scene driven the way the controller drives the real arm (queued
//! straight-line moves at a speed, servo targets, a position-controlled gripper), and the
//! controller's state machine (motion enable, mode, run/pause/stop, error and warning codes).

use super::scene::{TwinObjects, TwinScene, BASE};
use crate::real::protocol::{gripper, mode, robot_state, set_state};
use crate::real::sidecar::Truth;
use crate::sim::physics;
use crate::sim::robot::{Robot, GRASP_OFFSET};
use crate::sim::scene::compiled_model;
use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// Physics timestep of the scene (seconds).
const TIMESTEP: f64 = 0.002;
/// The fastest the twin moves the TCP, whatever a command asks (m/s).
pub const MAX_SPEED: f64 = 1.0;
/// Where the TCP starts: above the middle of the table, pointing down (base frame, metres).
pub const HOME: Vector3<f64> = Vector3::new(0.45, 0.02, 0.15);
/// The base-frame region where objects are placed: xy centre and half extent.
pub const OBJECT_AREA: ([f64; 2], f64) = ([0.45, 0.02], 0.08);
/// The twin's lowest TCP height: the fingertips stay just above the table (base frame).
const MIN_TCP_Z: f64 = super::scene::TABLE_TOP - 0.655 + 0.012;

/// One queued straight-line move of the TCP (world frame).
#[derive(Clone, Copy, Debug)]
struct Motion {
    tcp: Vector3<f64>,
    speed: f64,
}

/// The simulated arm and its controller.
pub struct TwinArm {
    data: MjData<Arc<MjModel>>,
    robot: Robot,
    objects: TwinObjects,
    /// Where the mocap (link7's flange) is being driven, world frame.
    flange: Vector3<f64>,
    queue: VecDeque<Motion>,
    enabled: bool,
    paused: bool,
    stopped: bool,
    mode: u8,
    pub error_code: u8,
    pub warn_code: u8,
    /// The gripper: enabled, target opening (0 closed … 850 open).
    gripper_enabled: bool,
    gripper_target: i32,
    /// Simulated seconds since start.
    pub time: f64,
}

impl TwinArm {
    /// The arm at [`HOME`], motion disabled and stopped, as a controller after power-on.
    pub fn new(scene: TwinScene, seed: u64) -> Result<Self, Error> {
        let model = compiled_model(&scene.parts())?;
        let robot = Robot::new(&model)?;
        let objects = TwinObjects::bind(scene, &model)?;
        let data = MjData::try_new(model)
            .map_err(|e| Error::internal(format!("MuJoCo data allocation failed: {e}")))?;
        let mut arm = Self {
            data,
            robot,
            objects,
            flange: Vector3::zeros(),
            queue: VecDeque::new(),
            enabled: false,
            paused: false,
            stopped: true,
            mode: mode::POSITION,
            error_code: 0,
            warn_code: 0,
            gripper_enabled: false,
            gripper_target: gripper::OPEN,
            time: 0.0,
        };
        let flange = BASE + HOME + Vector3::new(0.0, 0.0, GRASP_OFFSET);
        arm.robot.place(&mut arm.data, &flange);
        arm.flange = flange;
        arm.arrange(seed)?;
        Ok(arm)
    }

    pub fn scene(&self) -> TwinScene {
        self.objects.scene
    }

    /// Re-arranges the task objects (drawn with `seed`) and lets them settle.
    pub fn arrange(&mut self, seed: u64) -> Result<(), Error> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.objects.arrange(&mut self.data, &mut rng, OBJECT_AREA);
        physics::step_checked(&mut self.data, 50)
    }

    /// Advances the simulation by `seconds`, moving the mocap along the queued motions.
    pub fn advance(&mut self, seconds: f64) {
        let steps = (seconds / TIMESTEP).round().max(0.0) as usize;
        for _ in 0..steps {
            self.move_mocap(TIMESTEP);
            self.drive_gripper();
            if physics::step_checked(&mut self.data, 1).is_err() {
                // The physics diverged: like a real controller after a fault, stop with an error.
                self.fault(1);
                self.robot.place(&mut self.data, &self.flange);
            }
            self.time += TIMESTEP;
        }
    }

    fn move_mocap(&mut self, dt: f64) {
        if self.paused || self.stopped || !self.enabled {
            return;
        }
        let Some(motion) = self.queue.front().copied() else { return };
        let goal = motion.tcp + Vector3::new(0.0, 0.0, GRASP_OFFSET);
        let to_go = goal - self.flange;
        let step = motion.speed.min(MAX_SPEED) * dt;
        if to_go.norm() <= step {
            self.flange = goal;
            self.queue.pop_front();
        } else {
            self.flange += to_go * (step / to_go.norm());
        }
        self.robot.hold_at(&mut self.data, &self.flange);
    }

    fn drive_gripper(&mut self) {
        let target_angle = 0.85 * (1.0 - self.gripper_target as f64 / gripper::OPEN as f64);
        let error = target_angle - self.robot.gripper_angle(&self.data);
        let grip = if self.gripper_enabled { (error * 20.0).clamp(-1.0, 1.0) } else { 0.0 };
        self.data.ctrl_mut().fill(grip);
    }

    /// Sets an error code and stops, as the controller does on a fault.
    pub fn fault(&mut self, code: u8) {
        self.error_code = code;
        self.stop();
    }

    fn stop(&mut self) {
        self.queue.clear();
        self.stopped = true;
        self.flange = Vector3::from(self.data.xpos()[self.robot.link7()]);
        self.robot.hold_at(&mut self.data, &self.flange);
    }

    /// Register 11: motion enable (all axes).
    pub fn motion_enable(&mut self, enable: bool) {
        self.enabled = enable;
        if !enable {
            self.stop();
        }
    }

    /// Register 12: run, pause or stop.
    pub fn set_state(&mut self, state: u8) -> bool {
        match state {
            set_state::RUN => {
                if self.enabled && self.error_code == 0 {
                    self.stopped = false;
                    self.paused = false;
                }
            }
            set_state::PAUSE => self.paused = true,
            set_state::STOP => self.stop(),
            _ => return false,
        }
        true
    }

    /// Register 19: the motion mode.
    pub fn set_mode(&mut self, new_mode: u8) -> bool {
        if ![mode::POSITION, mode::SERVO, mode::CARTESIAN_VELOCITY].contains(&new_mode) {
            return false;
        }
        self.mode = new_mode;
        self.stop();
        true
    }

    pub fn mode(&self) -> u8 {
        self.mode
    }

    /// Whether a motion command would be accepted now.
    pub fn ready(&self) -> bool {
        self.enabled && !self.stopped && self.error_code == 0
    }

    /// The controller state reported by register 13 and the report stream.
    pub fn state(&self) -> u8 {
        if !self.enabled || self.stopped {
            robot_state::STOPPING
        } else if self.paused {
            robot_state::SUSPENDED
        } else if !self.queue.is_empty() {
            robot_state::MOVING
        } else {
            robot_state::SLEEPING
        }
    }

    /// Commands still queued.
    pub fn cmdnum(&self) -> u16 {
        self.queue.len() as u16
    }

    /// Clears the error code (motion stays stopped until set to run again).
    pub fn clean_error(&mut self) {
        self.error_code = 0;
    }

    /// Register 21: queues a straight-line move of the TCP to `tcp_mm` (base frame, mm) at
    /// `speed` mm/s. Targets are kept above the table. False when not ready.
    pub fn move_line(&mut self, tcp_mm: [f32; 3], speed_mm: f32) -> bool {
        if !self.ready() || self.mode != mode::POSITION {
            return false;
        }
        let speed = (speed_mm as f64 / 1000.0).clamp(0.001, MAX_SPEED);
        self.queue.push_back(Motion { tcp: self.world_tcp(tcp_mm), speed });
        true
    }

    /// Register 30: a servo target (mode 1), reached at the twin's top speed.
    pub fn servo(&mut self, tcp_mm: [f32; 3]) -> bool {
        if !self.ready() || self.mode != mode::SERVO {
            return false;
        }
        self.queue.clear();
        self.queue.push_back(Motion { tcp: self.world_tcp(tcp_mm), speed: MAX_SPEED });
        true
    }

    fn world_tcp(&self, tcp_mm: [f32; 3]) -> Vector3<f64> {
        let mut tcp = Vector3::new(tcp_mm[0] as f64, tcp_mm[1] as f64, tcp_mm[2] as f64) / 1000.0;
        tcp.z = tcp.z.max(MIN_TCP_Z);
        let world = BASE + tcp;
        let workspace = self.robot.workspace();
        world.sup(&workspace.low).inf(&workspace.high)
    }

    /// The TCP pose: x, y, z (mm, base frame), roll, pitch, yaw (rad).
    pub fn tcp_pose(&self) -> [f32; 6] {
        let p = (self.robot.eef(&self.data) - BASE) * 1000.0;
        let r = Matrix3::from_row_slice(&self.data.xmat()[self.robot.link7()]);
        let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
        let roll = r[(2, 1)].atan2(r[(2, 2)]);
        let yaw = r[(1, 0)].atan2(r[(0, 0)]);
        [p.x, p.y, p.z, roll, pitch, yaw].map(|v| v as f32)
    }

    /// The seven joint angles (rad).
    pub fn joints(&self) -> [f32; 7] {
        std::array::from_fn(|i| self.data.qpos()[i] as f32)
    }

    pub fn gripper_enable(&mut self, enable: bool) {
        self.gripper_enabled = enable;
    }

    pub fn gripper_set_target(&mut self, position: i32) {
        self.gripper_target = position.clamp(0, gripper::OPEN);
    }

    /// The gripper's opening (0 closed … 850 open).
    pub fn gripper_position(&self) -> i32 {
        let angle = self.robot.gripper_angle(&self.data).clamp(0.0, 0.85);
        (gripper::OPEN as f64 * (1.0 - angle / 0.85)).round() as i32
    }

    /// The scene's ground truth, base frame.
    pub fn truth(&self) -> Truth {
        let base = |v: Vector3<f64>| [v.x - BASE.x, v.y - BASE.y, v.z - BASE.z];
        let target = self.objects.target(&self.data);
        Truth {
            scene: self.objects.scene.name().to_owned(),
            tcp: base(self.robot.eef(&self.data)),
            object: base(self.objects.object.pos(&self.data)),
            object_clearance: self.objects.clearance(&self.data),
            object_start: base(self.objects.object_start),
            target: target.map(base).unwrap_or_default(),
            target_half_size: super::scene::TARGET_HALF_SIZE,
            grasped: self.objects.grasped(&self.data),
        }
    }

    /// Moves the task object up by `height` (a hand lifting it; tests of the vision reward).
    pub fn lift_object_by(&mut self, height: f64) {
        let pos = self.objects.object.pos(&self.data) + Vector3::new(0.0, 0.0, height);
        let quat = self.objects.object.quat(&self.data);
        self.objects.object.set_pose(&mut self.data, pos, quat);
        physics::forward(&mut self.data);
    }

    /// The external camera's view, `size`² RGB interleaved (top row first).
    pub fn frame(&self, size: usize) -> Result<Vec<u8>, Error> {
        let chw = crate::sim::render::render_rgb(&self.data, size)?;
        let plane = size * size;
        let mut hwc = vec![0u8; 3 * plane];
        for i in 0..plane {
            for c in 0..3 {
                hwc[3 * i + c] = chw[c * plane + i];
            }
        }
        Ok(hwc)
    }
}
