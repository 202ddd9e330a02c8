//! `fowm-server calibrate`: one camera frame, the colour masks the `vision` reward sees in it and
//! its decision, so that a person can tune the `[vision]` calibration of the robot config (see
//! docs/real-robot.md). The arm does not move.

use crate::snapshot::write_png;
use fowm_common::frames::interleave;
use fowm_envs::real::camera::{square_chw, Camera, V4l2Camera};
use fowm_envs::real::reward::{Colour, RealTaskKind, RewardInput, RewardProvider, VisionReward};
use fowm_envs::real::sidecar::{SideChannel, TwinCamera};
use std::path::PathBuf;

/// Which camera to look through and where to write what it sees.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// `twin` or a V4L2 device the robot config allows, e.g. /dev/video4
    #[arg(long, default_value = "twin")]
    pub camera: String,
    /// The robot config: the cameras it allows, the vision calibration, and for `--camera twin`
    /// the twin's side channel and token (`fowm-server twin --robot-config-out` writes one)
    #[arg(long, value_name = "FILE")]
    pub robot_config: Option<PathBuf>,
    /// reach (object above target) or pick (grasped and lifted)
    #[arg(long, default_value = "reach")]
    pub task: String,
    /// Treat the gripper as holding something (pick)
    #[arg(long)]
    pub grasped: bool,
    /// Image side the agent sees
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    /// Folder for frame.png and mask.png
    #[arg(long)]
    pub out: PathBuf,
}

/// Grabs a frame, writes it and its masks, prints the blobs and the reward decision.
pub fn calibrate(args: &CalibrateArgs) -> anyhow::Result<String> {
    let config = match &args.robot_config {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| {
                anyhow::anyhow!("cannot read the robot config {}: {e}", path.display())
            })?;
            fowm_envs::real::RobotConfig::from_toml(&text)
                .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message))?
        }
        None => fowm_envs::real::RobotConfig::default(),
    };
    let kind = match args.task.as_str() {
        "reach" => RealTaskKind::Reach,
        "pick" => RealTaskKind::Pick,
        other => anyhow::bail!("--task {other:?} must be reach or pick"),
    };
    let mut camera: Box<dyn Camera> = if args.camera == "twin" {
        anyhow::ensure!(
            config.twin,
            "--camera twin needs a robot config with twin = true (--robot-config)"
        );
        let token = config.twin_token.clone().unwrap_or_default();
        Box::new(TwinCamera::new(SideChannel::new(config.twin_side_channel.clone(), token), 256))
    } else if config.cameras.contains(&args.camera) {
        let [w, h] = config.camera_resolution;
        Box::new(V4l2Camera::open(&args.camera, w, h)?)
    } else {
        anyhow::bail!("camera {:?} is neither twin nor listed in the robot config", args.camera);
    };
    let size = args.size as usize;
    let image = square_chw(&camera.frame()?, size)?;
    std::fs::create_dir_all(&args.out)?;
    write_png(&args.out.join("frame.png"), &interleave(&image, size), size)?;
    let vision = &config.vision;
    let plane = size * size;
    let mut mask = vec![40u8; 3 * plane];
    let mut report = format!("{}, {size}² image\n", camera.describe());
    for (name, colour) in [("object", vision.object_colour), ("target", vision.target_colour)] {
        let masked = vision.mask(&image, size, colour);
        let channel = match colour {
            Colour::Red => 0,
            Colour::Green => 1,
            Colour::Blue => 2,
        };
        for (i, &on) in masked.iter().enumerate() {
            if on {
                mask[channel * plane + i] = 255;
            }
        }
        report += &match vision.blob(&image, size, colour) {
            Some(b) => format!(
                "{name} ({colour:?}): {:.4} of the image at ({:.3}, {:.3})\n",
                b.area, b.x, b.y
            ),
            None => format!(
                "{name} ({colour:?}): no blob of at least {} of the image\n",
                vision.min_area
            ),
        };
    }
    write_png(&args.out.join("mask.png"), &interleave(&mask, size), size)?;
    let mut reward = VisionReward::new(vision.clone());
    let input = RewardInput { task: kind, image: &image, size, gripper_stuck: args.grasped };
    let outcome = reward.reward(&input)?;
    report += &format!(
        "vision reward {} ({}); wrote frame.png and mask.png to {}",
        outcome.reward,
        if outcome.success { "success" } else { "no success" },
        args.out.display()
    );
    Ok(report)
}
