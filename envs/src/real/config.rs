//! The deployment's robot configuration: set once by whoever runs the server (a TOML file,
//! `fowm-server --robot-config FILE`), never by clients. It lists the controllers and cameras
//! clients may pick, whether the controllers are twins (and the twin's side channel), the safety
//! limits, the fixed start positions and the vision calibration. Without one a server drives no
//! arm: the defaults list no controller.

use super::reward::VisionCalibration;
use super::safety::SafetyLimits;
use fowm_proto::Error;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, RwLock};

/// What a deployment allows and how its robot moves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Controllers clients may connect envs to, each `host:port`: the server connects to
    /// nothing else.
    pub controllers: Vec<String>,
    /// Whether the controllers are twins (`fowm-server twin`): only then may clients pick the
    /// twin's camera and reward, and only then does the server use the twin's side channel
    /// (ground truth for the scripted expert, arranging objects between episodes).
    pub twin: bool,
    /// The twin's side channel, `host:port` on loopback (with `twin`).
    pub twin_side_channel: String,
    /// The token the twin printed at start (with `twin`): the side channel refuses others.
    pub twin_token: Option<String>,
    /// V4L2 devices clients may use as the camera (besides `twin`).
    pub cameras: Vec<String>,
    /// The resolution asked of V4L2 cameras (width, height); frames are centre-cropped and resized.
    pub camera_resolution: [u32; 2],
    pub safety: SafetyLimits,
    /// TCP start positions (base frame, metres, x and y): a reset with seed `s` starts at
    /// position `s mod n`, the fixed evaluation positions; a reset without seed picks one at random.
    pub start_positions: Vec<[f64; 2]>,
    /// TCP height of reach episodes (reach moves in the horizontal plane only).
    pub reach_height: f64,
    /// TCP height at the start of pick episodes.
    pub pick_start_height: f64,
    /// Env steps per episode.
    pub episode_steps: u32,
    /// Pick: the object counts as lifted this far above where it started (twin reward).
    pub lift_height: f64,
    pub vision: VisionCalibration,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            controllers: Vec::new(),
            twin: false,
            twin_side_channel: format!("127.0.0.1:{}", super::sidecar::DEFAULT_PORT),
            twin_token: None,
            cameras: Vec::new(),
            camera_resolution: [640, 480],
            safety: SafetyLimits::default(),
            start_positions: vec![
                [0.36, -0.07],
                [0.36, 0.11],
                [0.54, -0.07],
                [0.54, 0.11],
                [0.45, 0.02],
            ],
            reach_height: -0.04,
            pick_start_height: 0.10,
            episode_steps: 50,
            lift_height: 0.05,
            vision: VisionCalibration::default(),
        }
    }
}

impl RobotConfig {
    /// Parses a TOML robot configuration; the error names the file's problem.
    pub fn from_toml(text: &str) -> Result<Self, Error> {
        let config: Self =
            toml::from_str(text).map_err(|e| Error::bad_request(format!("robot config: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks that every start position and height lies inside the safety cube.
    pub fn validate(&self) -> Result<(), Error> {
        self.safety.validate()?;
        if self.start_positions.is_empty() {
            return Err(Error::bad_request("robot config: start_positions is empty"));
        }
        for height in [self.reach_height, self.pick_start_height] {
            for &[x, y] in &self.start_positions {
                if !self.safety.contains([x, y, height], 1e-9) {
                    return Err(Error::bad_request(format!(
                        "robot config: start position ({x}, {y}, {height}) lies outside the \
                         safety cube {:?}..{:?}",
                        self.safety.low(),
                        self.safety.high()
                    )));
                }
            }
        }
        if !(1..=10_000).contains(&self.episode_steps) {
            return Err(Error::bad_request("robot config: episode_steps must be in 1..=10000"));
        }
        for controller in &self.controllers {
            if !is_host_and_port(controller) {
                return Err(Error::bad_request(format!(
                    "robot config: controller {controller:?} must be host:port (a port 1-65535, \
                     written without leading zeros)"
                )));
            }
        }
        if self.twin {
            if !is_host_and_port(&self.twin_side_channel) {
                return Err(Error::bad_request(format!(
                    "robot config: twin_side_channel {:?} must be host:port",
                    self.twin_side_channel
                )));
            }
            let shortest = super::sidecar::MIN_TOKEN_LEN;
            if self.twin_token.as_ref().is_none_or(|t| t.len() < shortest) {
                return Err(Error::bad_request(format!(
                    "robot config: twin = true needs twin_token, the token `fowm-server twin` \
                     prints at start ({shortest} characters or more)"
                )));
            }
        }
        Ok(())
    }

    /// Checks a client's controller choice against the allowed list (exactly as listed).
    pub fn allows_controller(&self, address: &str) -> bool {
        self.controllers.iter().any(|allowed| allowed == address)
    }

    /// The robot config of a twin on this machine: its controller address, side channel and
    /// token, and the defaults for the rest.
    pub fn for_twin(controller: &str, side_channel: &str, token: &str) -> Self {
        Self {
            controllers: vec![controller.to_owned()],
            twin: true,
            twin_side_channel: side_channel.to_owned(),
            twin_token: Some(token.to_owned()),
            ..Self::default()
        }
    }
}

/// Whether `address` is `host:port` with a non-empty host and a port written as 1-65535.
fn is_host_and_port(address: &str) -> bool {
    let Some((host, port)) = address.rsplit_once(':') else { return false };
    let canonical = port.parse::<u16>().is_ok_and(|p| p != 0 && p.to_string() == port);
    !host.is_empty() && canonical
}

/// The configuration in force in this process.
static CONFIG: RwLock<Option<Arc<RobotConfig>>> = RwLock::new(None);

/// Installs the deployment's configuration (validated) for every real env made after.
pub fn configure(config: RobotConfig) -> Result<(), Error> {
    config.validate()?;
    *CONFIG.write().unwrap_or_else(|p| p.into_inner()) = Some(Arc::new(config));
    Ok(())
}

/// The configuration in force (the defaults until [`configure`] is called).
pub fn current() -> Arc<RobotConfig> {
    CONFIG
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .clone()
        .unwrap_or_else(|| Arc::new(RobotConfig::default()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_allow_no_controller() {
        let config = RobotConfig::default();
        config.validate().unwrap();
        assert!(!config.twin);
        for address in ["127.0.0.1:502", "localhost:502", "192.168.1.207:502"] {
            assert!(!config.allows_controller(address), "{address}");
        }
    }

    #[test]
    fn controllers_are_host_and_port_and_match_exactly() {
        for bad in ["192.168.1.207", "192.168.1.207:", ":502", "10.0.0.1:0502", "10.0.0.1:0"] {
            let text = format!("controllers = [{bad:?}]");
            let err = RobotConfig::from_toml(&text).unwrap_err();
            assert!(err.message.contains("must be host:port"), "{bad}: {}", err.message);
        }
        let config = RobotConfig::from_toml("controllers = [\"127.0.0.1:502\"]").unwrap();
        assert!(config.allows_controller("127.0.0.1:502"));
        for other in ["127.0.0.1", "127.0.0.1:0502", "localhost:502", "127.0.0.1:503"] {
            assert!(!config.allows_controller(other), "{other}");
        }
    }

    #[test]
    fn a_twin_needs_its_token() {
        let err = RobotConfig::from_toml("twin = true").unwrap_err();
        assert!(err.message.contains("twin_token"), "{}", err.message);
        let config =
            RobotConfig::for_twin("127.0.0.1:502", "127.0.0.1:30010", "0123456789abcdef0123");
        config.validate().unwrap();
        let text = toml::to_string(&config).unwrap();
        assert_eq!(RobotConfig::from_toml(&text).unwrap(), config, "{text}");
    }

    #[test]
    fn start_positions_outside_the_cube_and_unknown_keys_are_refused() {
        let err = RobotConfig::from_toml("start_positions = [[0.9, 0.0]]").unwrap_err();
        assert!(err.message.contains("outside the safety cube"), "{}", err.message);
        let err = RobotConfig::from_toml("speed = 3").unwrap_err();
        assert!(err.message.contains("unknown field"), "{}", err.message);
        let ok = RobotConfig::from_toml(
            "controllers = [\"192.168.1.207:502\"]\n[safety]\nspeed = 0.05\n",
        )
        .unwrap();
        assert!(ok.allows_controller("192.168.1.207:502"));
        assert!(!ok.allows_controller("127.0.0.1:502"));
        assert_eq!(ok.safety.speed, 0.05);
    }
}
