//! `RealXarmEnv`: the `real/xarm7-reach` and `real/xarm7-pick` tasks on an xArm 7 controller (or its
//! twin). Observations are the camera image and the 8-dim proprioceptive state (TCP position
//! relative to the safety cube's centre, roll/pitch/yaw, gripper opening, gripper-stuck flag);
//! actions are bounded cartesian moves that the safety limits clamp into the cube whatever a client
//! sends. Any controller error stops the arm and ends the episode with `robot_error`.

use super::camera::{square_chw, Camera, V4l2Camera};
use super::config::{current, RobotConfig};
use super::driver::XarmDriver;
use super::protocol::{gripper, set_state};
use super::reward::{
    OperatorBoard, OperatorReward, RealTaskKind, RewardInput, RewardProvider, TwinReward,
    VisionReward,
};
use super::safety::{SafetyLimits, Watchdog};
use super::sidecar::{SideChannel, TwinCamera};
use crate::env::{clip_action, Env};
use fowm_proto::{
    Array, BoxSpace, DType, DictSpace, EnvOptions, EnvSpec, Error, ErrorCode, Info, InfoValue,
    ObsMode, Observation, ResetOutcome, Space, StepOutcome,
};
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, HashSet};
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

/// The real tasks' ids.
pub const REACH: &str = "real/xarm7-reach";
pub const PICK: &str = "real/xarm7-pick";
/// Length of the proprioceptive state.
pub const PROPRIO_DIM: usize = 8;
/// The TCP points straight down: roll, pitch, yaw (rad).
const DOWN: [f32; 3] = [std::f32::consts::PI, 0.0, 0.0];
/// How long one command may take to answer.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(3);

/// The task of a real-robot id.
pub fn task_kind(task: &str) -> Option<RealTaskKind> {
    match task {
        REACH => Some(RealTaskKind::Reach),
        PICK => Some(RealTaskKind::Pick),
        _ => None,
    }
}

/// The socket addresses of controllers in use by an env of this process: one env per arm,
/// whatever name an address is given by.
fn leases() -> &'static Mutex<HashSet<SocketAddr>> {
    static LEASES: OnceLock<Mutex<HashSet<SocketAddr>>> = OnceLock::new();
    LEASES.get_or_init(Default::default)
}

/// Holds a controller (every address its name resolves to) for one env; released on drop.
struct Lease(Vec<SocketAddr>);

impl Lease {
    fn take(controller: &str) -> Result<Self, Error> {
        let unreachable =
            || Error::new(ErrorCode::RobotError, format!("cannot reach controller {controller}"));
        let addresses: Vec<SocketAddr> = controller
            .to_socket_addrs()
            .map_err(|e| {
                tracing::warn!(controller, "cannot resolve the controller: {e}");
                unreachable()
            })?
            .collect();
        if addresses.is_empty() {
            return Err(unreachable());
        }
        let mut held = leases().lock().unwrap_or_else(|p| p.into_inner());
        if addresses.iter().any(|a| held.contains(a)) {
            return Err(Error::new(
                ErrorCode::Busy,
                format!("controller {controller} is in use by another env: close it first"),
            ));
        }
        held.extend(addresses.iter().copied());
        Ok(Self(addresses))
    }

    /// The arm's name for its operator board: its first address.
    fn arm(&self) -> String {
        self.0[0].to_string()
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        let mut held = leases().lock().unwrap_or_else(|p| p.into_inner());
        for address in &self.0 {
            held.remove(address);
        }
    }
}

/// A real xArm task on one controller.
pub struct RealXarmEnv {
    kind: RealTaskKind,
    spec: EnvSpec,
    action_space: BoxSpace,
    obs_mode: ObsMode,
    image_size: usize,
    config: std::sync::Arc<RobotConfig>,
    driver: XarmDriver,
    camera: Box<dyn Camera>,
    reward: Box<dyn RewardProvider>,
    /// The twin's side channel, when the controller is a twin (expert, arranging objects).
    side: Option<SideChannel>,
    watchdog: Watchdog,
    /// The watchdog's stops already answered (by refusing a controller error, or resuming).
    trips_answered: u64,
    /// The commanded TCP position (base frame, metres), always inside the safety cube.
    target: [f64; 3],
    gripper_target: i32,
    gripper_position: i32,
    gripper_stuck: bool,
    rng: rand_chacha::ChaCha8Rng,
    steps: u32,
    in_episode: bool,
    /// The arm's lease, released by `close` (or drop).
    lease: Option<Lease>,
}

impl RealXarmEnv {
    /// Connects to the controller, camera and reward provider that `options.robot` names (within
    /// what the deployment's configuration, [`current`], allows).
    pub fn new(task: &str, options: &EnvOptions) -> Result<Self, Error> {
        Self::with_config(task, options, current())
    }

    /// [`RealXarmEnv::new`] within what `config` allows.
    pub fn with_config(
        task: &str,
        options: &EnvOptions,
        config: std::sync::Arc<RobotConfig>,
    ) -> Result<Self, Error> {
        let kind = task_kind(task).ok_or_else(|| Error::new(ErrorCode::UnknownTask, task))?;
        let robot = &options.robot;
        let controller = match (&robot.controller, config.controllers.as_slice()) {
            (Some(c), _) if c.contains(':') => c.clone(),
            (Some(c), _) => format!("{c}:502"),
            (None, [only]) => only.clone(),
            (None, []) => {
                return Err(Error::bad_request(
                    "this server drives no arm: its robot config lists no controller (see \
                     fowm-server --robot-config)",
                ))
            }
            (None, several) => {
                return Err(Error::bad_request(format!(
                    "name the controller (robot.controller): this server allows {}",
                    several.join(", ")
                )))
            }
        };
        if !config.allows_controller(&controller) {
            return Err(Error::bad_request(format!(
                "controller {controller} is not one this server allows ({}): see its --robot-config",
                if config.controllers.is_empty() { "none".into() } else { config.controllers.join(", ") }
            )));
        }
        let lease = Lease::take(&controller)?;
        let driver = XarmDriver::connect(&controller, COMMAND_TIMEOUT).map_err(|e| {
            // Said alike whatever the port's state; the reason goes to the server's log only.
            tracing::warn!(controller, "cannot connect to the controller: {e}");
            Error::new(ErrorCode::RobotError, format!("cannot reach controller {controller}"))
        })?;
        let twin = |what: &str| {
            if config.twin {
                Ok(())
            } else {
                Err(Error::bad_request(format!(
                    "{what} needs a twin, and this server's robot config does not say twin = true"
                )))
            }
        };
        let side = |config: &RobotConfig| {
            let token = config.twin_token.clone().unwrap_or_default();
            SideChannel::new(config.twin_side_channel.clone(), token)
        };
        if let Some(asked) = &robot.side_channel {
            twin("a side channel")?;
            if *asked != config.twin_side_channel {
                return Err(Error::bad_request(format!(
                    "side_channel {asked} is not the twin's side channel in this server's robot \
                     config ({}): leave it out",
                    config.twin_side_channel
                )));
            }
        }
        let default_source = if config.twin { "twin" } else { "operator" };
        let camera_name = robot.camera.clone().unwrap_or_else(|| {
            if config.twin {
                "twin".into()
            } else {
                config.cameras.first().cloned().unwrap_or_default()
            }
        });
        let reward_name = robot.reward.clone().unwrap_or_else(|| default_source.into());
        if camera_name == "twin" {
            twin("camera \"twin\"")?;
        }
        if reward_name == "twin" {
            twin("reward \"twin\"")?;
        }
        if camera_name.is_empty() {
            return Err(Error::bad_request(
                "name a camera (robot.camera): this server's robot config lists none, and its \
                 controllers are not twins",
            ));
        }
        let camera: Box<dyn Camera> = if camera_name == "twin" {
            Box::new(TwinCamera::new(side(&config), 256))
        } else if config.cameras.contains(&camera_name) {
            let [w, h] = config.camera_resolution;
            Box::new(V4l2Camera::open(&camera_name, w, h)?)
        } else {
            return Err(Error::bad_request(format!(
                "camera {camera_name:?} is neither \"twin\" nor a device this server allows ({})",
                config.cameras.join(", ")
            )));
        };
        let reward: Box<dyn RewardProvider> = match reward_name.as_str() {
            "twin" => Box::new(TwinReward::new(side(&config), config.lift_height)),
            "vision" => Box::new(VisionReward::new(config.vision.clone())),
            "operator" => Box::new(OperatorReward::new(OperatorBoard::for_arm(&lease.arm()))),
            other => {
                return Err(Error::bad_request(format!(
                    "reward {other:?} is not one of twin, vision, operator"
                )))
            }
        };
        let watchdog = watchdog_for(&controller, &config.safety);
        let action_dims = match kind {
            RealTaskKind::Reach => 2,
            RealTaskKind::Pick => 4,
        };
        let action_space = BoxSpace::uniform(DType::Float32, vec![action_dims], -1.0, 1.0);
        let image_size = options.image_size as usize;
        let rgb = Space::Box(BoxSpace::uniform(
            DType::Uint8,
            vec![3, image_size, image_size],
            0.0,
            255.0,
        ));
        let state = Space::Box(BoxSpace::uniform(
            DType::Float32,
            vec![PROPRIO_DIM],
            f64::NEG_INFINITY,
            f64::INFINITY,
        ));
        let observation_space = match options.obs {
            ObsMode::State => state,
            ObsMode::Rgb => rgb,
            ObsMode::All => Space::Dict(DictSpace {
                spaces: BTreeMap::from([("rgb".to_owned(), rgb), ("state".to_owned(), state)]),
            }),
        };
        let spec = EnvSpec {
            task: task.to_owned(),
            observation_space,
            action_space: Space::Box(action_space.clone()),
            max_episode_steps: config.episode_steps,
            step_seconds: config.safety.max_step / config.safety.speed(),
        };
        let side = config.twin.then(|| side(&config));
        Ok(Self {
            kind,
            spec,
            action_space,
            obs_mode: options.obs,
            image_size,
            target: config.safety.centre,
            config,
            driver,
            camera,
            reward,
            side,
            watchdog,
            trips_answered: 0,
            gripper_target: gripper::OPEN,
            gripper_position: gripper::OPEN,
            gripper_stuck: false,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(rand::rng().random()),
            steps: 0,
            in_episode: false,
            lease: Some(lease),
        })
    }

    fn limits(&self) -> &SafetyLimits {
        &self.config.safety
    }

    /// Moves the TCP to `target` (clamped into the cube) and waits until the arm is still.
    fn move_to(&mut self, target: [f64; 3]) -> Result<(), Error> {
        let target = self.limits().clamp(target);
        let speed = self.limits().speed();
        let pose = [
            (target[0] * 1000.0) as f32,
            (target[1] * 1000.0) as f32,
            (target[2] * 1000.0) as f32,
            DOWN[0],
            DOWN[1],
            DOWN[2],
        ];
        let distance = (0..3).map(|i| (target[i] - self.target[i]).powi(2)).sum::<f64>().sqrt();
        self.driver.move_line(
            pose,
            (speed * 1000.0) as f32,
            (self.limits().acceleration * 1000.0) as f32,
        )?;
        self.target = target;
        let allowed = Duration::from_secs_f64(2.0 * distance / speed + 2.0);
        self.driver.wait_until_still(allowed)?;
        Ok(())
    }

    /// Sets the gripper's target opening and waits briefly for it to get there (or to stall on
    /// an object: then the gripper is stuck).
    fn grip(&mut self, opening: i32) -> Result<(), Error> {
        let opening = opening.clamp(0, gripper::OPEN);
        if (opening - self.gripper_target).abs() > 5 {
            self.driver.gripper_set_position(opening)?;
            self.gripper_target = opening;
            // Wait until it is there, or has stalled (no progress after the first 100 ms).
            let mut last = self.driver.gripper_position()?;
            for poll in 0..24 {
                std::thread::sleep(Duration::from_millis(25));
                let now = self.driver.gripper_position()?;
                let stalled = poll >= 4 && (now - last).abs() <= 2;
                last = now;
                if (now - opening).abs() <= 10 || stalled {
                    break;
                }
            }
            self.gripper_position = last;
        } else {
            self.gripper_position = self.driver.gripper_position()?;
        }
        // Closing but stopped well short of the target: the fingers hold something.
        self.gripper_stuck = self.gripper_target + 40 < self.gripper_position
            && self.gripper_target < gripper::OPEN / 2;
        Ok(())
    }

    /// The reset routine: read back the controller's error and warning codes, then clear them and
    /// enable motion, lift to the cube's top, go over the start position, descend to the task's
    /// start height, set the gripper. Returns the codes it cleared (when there were any).
    fn reset_routine(&mut self, start: [f64; 2]) -> Result<Option<(u8, u8)>, Error> {
        if self.driver.version().is_err() {
            // The connection broke (a controller restart, a cable): make a new one.
            self.driver.reconnect()?;
        }
        let status = self.driver.status()?;
        let cleared = (status.error_code != 0 || status.warn_code != 0)
            .then_some((status.error_code, status.warn_code));
        if let Some((error_code, warn_code)) = cleared {
            tracing::warn!(
                controller = self.driver.address(),
                error_code,
                warn_code,
                "reset clears the controller's error"
            );
        }
        self.driver.arm()?;
        self.driver.gripper_enable(true)?;
        let pose = self.driver.tcp_pose()?;
        self.target = self.limits().clamp([
            pose[0] as f64 / 1000.0,
            pose[1] as f64 / 1000.0,
            pose[2] as f64 / 1000.0,
        ]);
        let top = self.limits().high()[2];
        self.move_to([self.target[0], self.target[1], top])?;
        self.move_to([start[0], start[1], top])?;
        let (height, opening) = match self.kind {
            RealTaskKind::Reach => (self.config.reach_height, 0),
            RealTaskKind::Pick => (self.config.pick_start_height, gripper::OPEN),
        };
        self.gripper_target = -100; // forces the command
        self.grip(opening)?;
        self.move_to([start[0], start[1], height])?;
        Ok(cleared)
    }

    /// The observation of the current state (reads the pose and a camera frame).
    fn observe(&mut self) -> Result<(Observation, Vec<u8>), Error> {
        let pose = self.driver.tcp_pose()?;
        let centre = self.limits().centre;
        let mut state: Vec<f32> =
            (0..3).map(|i| (pose[i] as f64 / 1000.0 - centre[i]) as f32).collect();
        state.extend_from_slice(&pose[3..6]);
        state.push(self.gripper_position as f32 / gripper::OPEN as f32);
        state.push(if self.gripper_stuck { 1.0 } else { 0.0 });
        let frame = self.camera.frame()?;
        let image = square_chw(&frame, self.image_size)?;
        let rgb = || {
            Array::from_u8(vec![3, self.image_size, self.image_size], image.clone())
                .expect("square_chw returns 3×size×size bytes")
        };
        let obs = match self.obs_mode {
            ObsMode::State => Observation::single("state", Array::from_f32(state)),
            ObsMode::Rgb => Observation::single("rgb", rgb()),
            ObsMode::All => {
                let mut obs = Observation::single("rgb", rgb());
                obs.insert("state", Array::from_f32(state));
                obs
            }
        };
        Ok((obs, image))
    }

    fn info(&self, success: bool) -> Info {
        Info::from([
            ("is_success".to_owned(), InfoValue::Bool(success)),
            ("reward_provider".to_owned(), InfoValue::Text(self.reward.name().to_owned())),
            ("watchdog_stops".to_owned(), InfoValue::Int(self.watchdog.trips() as i64)),
        ])
    }

    /// Stops the arm after a failure (best effort) and ends the episode with `robot_error`.
    fn fail(&mut self, e: Error) -> Error {
        self.in_episode = false;
        self.watchdog.disarm();
        let _ = self.driver.set_state(set_state::STOP);
        if e.code == ErrorCode::RobotError {
            e
        } else {
            Error::new(ErrorCode::RobotError, format!("the arm is stopped: {}", e.message))
        }
    }

    /// After the watchdog stopped the arm (the client was silent): runs again if the controller
    /// reports no error; an error it reports ends the episode (only a reset clears it).
    fn resume_after_watchdog(&mut self) -> Result<(), Error> {
        let trips = self.watchdog.trips();
        if trips == self.trips_answered {
            return Ok(());
        }
        self.trips_answered = trips;
        let status = self.driver.status()?;
        if status.error_code != 0 || status.warn_code != 0 {
            return Err(Error::new(
                ErrorCode::RobotError,
                format!(
                    "the controller reports error code {}, warning code {} since the watchdog \
                     stopped the arm: the episode is over (reset reads and clears it)",
                    status.error_code, status.warn_code
                ),
            ));
        }
        self.driver.resume()?;
        Ok(())
    }

    fn try_step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        self.resume_after_watchdog()?;
        let delta = match self.kind {
            RealTaskKind::Reach => [action[0] as f64, action[1] as f64, 0.0],
            RealTaskKind::Pick => [action[0] as f64, action[1] as f64, action[2] as f64],
        };
        let mut target = self.limits().next_target(self.target, delta);
        if self.kind == RealTaskKind::Reach {
            target[2] = self.config.reach_height;
        }
        self.move_to(target)?;
        let opening = match self.kind {
            RealTaskKind::Reach => 0,
            RealTaskKind::Pick => ((action[3] as f64 + 1.0) / 2.0 * gripper::OPEN as f64) as i32,
        };
        self.grip(opening)?;
        let (obs, image) = self.observe()?;
        let outcome = self.reward.reward(&RewardInput {
            task: self.kind,
            image: &image,
            size: self.image_size,
            gripper_stuck: self.gripper_stuck,
        })?;
        self.steps += 1;
        let truncated = self.steps >= self.spec.max_episode_steps;
        self.in_episode = !truncated;
        Ok(StepOutcome {
            obs,
            reward: outcome.reward,
            terminated: false,
            truncated,
            info: self.info(outcome.success),
            reset: None,
        })
    }

    /// The scripted expert on the twin's ground truth: reach moves the held object over the
    /// target; pick goes over the object, descends, closes, lifts.
    fn expert(&mut self) -> Result<Vec<f32>, Error> {
        let side = self.side.as_mut().ok_or_else(|| {
            Error::bad_request("the scripted expert needs the twin's side channel")
        })?;
        let truth = side.truth()?;
        let step = self.config.safety.max_step;
        let towards = |from: f64, to: f64| ((to - from) / step).clamp(-1.0, 1.0) as f32;
        Ok(match self.kind {
            RealTaskKind::Reach => vec![
                towards(truth.object[0], truth.target[0]),
                towards(truth.object[1], truth.target[1]),
            ],
            RealTaskKind::Pick => {
                let (tcp, object) = (truth.tcp, truth.object);
                let xy_error = ((tcp[0] - object[0]).powi(2) + (tcp[1] - object[1]).powi(2)).sqrt();
                let grasp_z = object[2] - 0.005;
                if truth.grasped && self.gripper_stuck {
                    vec![0.0, 0.0, 1.0, -1.0]
                } else if xy_error > 0.01 {
                    let hover = object[2] + 0.08;
                    vec![
                        towards(tcp[0], object[0]),
                        towards(tcp[1], object[1]),
                        towards(tcp[2], hover),
                        1.0,
                    ]
                } else if tcp[2] > grasp_z + 0.01 {
                    vec![
                        towards(tcp[0], object[0]),
                        towards(tcp[1], object[1]),
                        towards(tcp[2], grasp_z),
                        1.0,
                    ]
                } else {
                    vec![0.0, 0.0, 0.0, -1.0]
                }
            }
        })
    }
}

/// A watchdog that stops the arm through a connection of its own (the env's may be busy).
fn watchdog_for(controller: &str, limits: &SafetyLimits) -> Watchdog {
    let address = controller.to_owned();
    let mut link: Option<XarmDriver> = None;
    Watchdog::new(Duration::from_millis(limits.watchdog_ms), move || {
        if link.is_none() {
            link = XarmDriver::connect(&address, COMMAND_TIMEOUT).ok();
        }
        let stopped = link.as_mut().map(|d| d.set_state(set_state::STOP));
        if !matches!(stopped, Some(Ok(()))) {
            link = None;
            tracing::error!(controller = %address, "the watchdog could not stop the arm");
        }
    })
}

impl Env for RealXarmEnv {
    /// Every provider rewards 0, 0.5 or 1.
    fn reward_range(&self) -> (f64, f64) {
        (0.0, 1.0)
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        self.in_episode = false;
        self.watchdog.disarm();
        let positions = &self.config.start_positions;
        let start = match seed {
            Some(seed) => {
                self.rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                positions[(seed % positions.len() as u64) as usize]
            }
            None => positions[self.rng.random_range(0..positions.len())],
        };
        let arrange_seed: u64 = self.rng.random();
        let result = (|| {
            let cleared = self.reset_routine(start)?;
            if let Some(side) = self.side.as_mut() {
                // The lab assistant: in the twin, objects are put back by the side channel.
                side.arrange(arrange_seed)?;
            }
            self.reward.reset()?;
            self.observe().map(|(obs, _)| (obs, cleared))
        })();
        let (obs, cleared) = result.map_err(|e| self.fail(e))?;
        self.steps = 0;
        self.in_episode = true;
        self.trips_answered = self.watchdog.trips();
        self.watchdog.feed();
        let mut info = self.info(false);
        if let Some((error_code, warn_code)) = cleared {
            info.insert("cleared_error_code".into(), InfoValue::Int(error_code.into()));
            info.insert("cleared_warn_code".into(), InfoValue::Int(warn_code.into()));
        }
        Ok(ResetOutcome { obs, info })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        if !self.in_episode {
            return Err(Error::new(
                ErrorCode::EpisodeOver,
                "no episode in progress: call reset first (after a robot error, reset re-enables the arm)",
            ));
        }
        let action = clip_action(&self.action_space, action)?;
        self.watchdog.disarm();
        let result = self.try_step(&action);
        match result {
            Ok(outcome) => {
                if self.in_episode {
                    self.watchdog.feed();
                }
                Ok(outcome)
            }
            Err(e) => Err(self.fail(e)),
        }
    }

    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.expert()
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        let frame = self.camera.frame()?;
        let size = size as usize;
        Array::from_u8(vec![3, size, size], square_chw(&frame, size)?)
            .map_err(|e| Error::internal(e.to_string()))
    }

    fn emergency_stop(&mut self) -> Result<(), Error> {
        self.in_episode = false;
        self.watchdog.disarm();
        self.driver.set_state(set_state::STOP)?;
        Ok(())
    }

    fn close(&mut self) -> Result<(), Error> {
        self.in_episode = false;
        self.watchdog.disarm();
        let _ = self.driver.set_state(set_state::STOP);
        self.lease = None;
        Ok(())
    }
}
