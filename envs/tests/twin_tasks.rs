//! The real tasks (`real/xarm7-reach`, `real/xarm7-pick`) on the controller twin: the scripted
//! expert succeeds, the safety cube and the watchdog hold, controller failures end the episode with
//! `robot_error`, and each reward provider rewards what it should on rendered images.
#![cfg(feature = "twin")]

use fowm_envs::real::env::{PICK, REACH};
use fowm_envs::real::protocol::robot_state;
use fowm_envs::real::reward::{
    OperatorBoard, RealTaskKind, RewardInput, RewardProvider, VisionCalibration, VisionReward,
};
use fowm_envs::real::sidecar::SideChannel;
use fowm_envs::real::twin::{Twin, TwinConfig, TwinScene};
use fowm_envs::real::SafetyLimits;
use fowm_envs::real::{RealXarmEnv, RobotConfig};
use fowm_envs::{make_with, Env, EnvOptions, Error, ErrorCode, InfoValue, ObsMode, RobotOptions};
use std::sync::Arc;

fn twin_on(scene: TwinScene, speed: f64, command_port: u16, side_port: u16) -> Twin {
    restart(scene, speed, command_port, side_port, None)
}

/// A twin on these ports, with this side-channel token (none: a fresh one).
fn restart(scene: TwinScene, speed: f64, command: u16, side: u16, token: Option<&str>) -> Twin {
    Twin::start(&TwinConfig {
        command_port: command,
        report_port: 0,
        rich_port: 0,
        side_port: side,
        scene,
        speed,
        side_token: token.map(str::to_owned),
        ..TwinConfig::default()
    })
    .expect("the twin starts")
}

fn twin(scene: TwinScene) -> Twin {
    twin_on(scene, 10.0, 0, 0)
}

fn options(twin: &Twin, obs: ObsMode, reward: &str) -> EnvOptions {
    EnvOptions {
        obs,
        image_size: 224,
        robot: RobotOptions {
            controller: Some(twin.command_address().to_string()),
            reward: Some(reward.into()),
            ..RobotOptions::default()
        },
        ..EnvOptions::default()
    }
}

/// The robot config `fowm-server twin --robot-config-out` writes for `twin`.
fn config_of(twin: &Twin) -> RobotConfig {
    let (controller, side) = (twin.command_address().to_string(), twin.side_address().to_string());
    RobotConfig::for_twin(&controller, &side, twin.side_token())
}

/// A real task's env on `twin`, within the twin's robot config.
fn real(task: &str, twin: &Twin, options: &EnvOptions) -> Result<Box<dyn Env>, Error> {
    real_within(task, config_of(twin), options)
}

fn real_within(
    task: &str,
    config: RobotConfig,
    options: &EnvOptions,
) -> Result<Box<dyn Env>, Error> {
    Ok(Box::new(RealXarmEnv::with_config(task, options, Arc::new(config))?))
}

fn side_of(twin: &Twin) -> SideChannel {
    SideChannel::new(twin.side_address().to_string(), twin.side_token())
}

fn success(info: &fowm_envs::Info) -> bool {
    matches!(info.get("is_success"), Some(InfoValue::Bool(true)))
}

/// Runs the scripted expert for at most `steps` steps; returns (first reward, best reward, success).
fn expert_episode(env: &mut Box<dyn fowm_envs::Env>, seed: u64, steps: usize) -> (f64, f64, bool) {
    env.reset(Some(seed)).unwrap();
    let (mut first, mut best) = (None, f64::MIN);
    for _ in 0..steps {
        let action = env.expert_action().unwrap();
        let outcome = env.step(&action).unwrap();
        first.get_or_insert(outcome.reward);
        best = best.max(outcome.reward);
        if success(&outcome.info) {
            return (first.unwrap(), best, true);
        }
    }
    (first.unwrap(), best, false)
}

#[test]
fn the_scripted_expert_reaches_the_target_in_the_twin() {
    let twin = twin(TwinScene::Reach);
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::All, "twin")).unwrap();
    assert_eq!(env.spec().action_space.as_box().unwrap().shape, vec![2]);
    let reset = env.reset(Some(0)).unwrap();
    assert_eq!(reset.obs.get("rgb").unwrap().shape(), [3, 224, 224]);
    assert_eq!(reset.obs.get("state").unwrap().shape(), [8]);
    for seed in 0..3 {
        let (first, best, solved) = expert_episode(&mut env, seed, 40);
        assert!(solved, "seed {seed}: best reward {best}");
        assert_eq!(first, 0.0, "seed {seed}: not above the target at the start");
    }
}

#[test]
fn the_scripted_expert_picks_and_lifts_in_the_twin() {
    let twin = twin(TwinScene::Pick);
    let mut env = real(PICK, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    assert_eq!(env.spec().action_space.as_box().unwrap().shape, vec![4]);
    for seed in 0..2 {
        let (_, best, solved) = expert_episode(&mut env, seed, 50);
        assert!(solved, "seed {seed}: best reward {best}");
    }
}

#[test]
fn targets_never_leave_the_safety_cube_for_100000_random_actions() {
    use rand::{Rng, SeedableRng};
    let limits = SafetyLimits::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut position = [0.0f64, 0.0, 0.0];
    let wild = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e30, -1e30];
    for i in 0..100_000 {
        let action: [f64; 3] = std::array::from_fn(|_| match rng.random_range(0..10) {
            0 => wild[rng.random_range(0..wild.len())],
            1 => rng.random_range(-1e6..1e6),
            _ => rng.random_range(-1.5..1.5),
        });
        // Every few steps the arm is somewhere else (pushed by hand, a stale pose).
        if i % 97 == 0 {
            position = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
        }
        position = limits.next_target(position, action);
        assert!(limits.contains(position, 0.0), "step {i}: {position:?} after {action:?}");
    }
}

#[test]
fn the_twin_arm_stays_in_the_cube_whatever_the_actions() {
    use rand::{Rng, SeedableRng};
    let twin = twin(TwinScene::Pick);
    let mut env = real(PICK, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    let limits = SafetyLimits::default();
    env.reset(Some(1)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for _ in 0..40 {
        let action: Vec<f32> = (0..4).map(|_| rng.random_range(-1e3..1e3)).collect();
        let outcome = env.step(&action).unwrap();
        let state = outcome.obs.get("state").unwrap().as_f32().unwrap().to_vec();
        let tcp = [0, 1, 2].map(|i| state[i] as f64 + limits.centre[i]);
        assert!(limits.contains(tcp, 0.01), "{tcp:?}");
    }
}

#[test]
fn the_watchdog_stops_the_arm_when_steps_stop_and_the_episode_goes_on() {
    let twin = twin(TwinScene::Reach);
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    env.reset(Some(2)).unwrap();
    env.step(&[0.5, 0.0]).unwrap();
    assert_ne!(twin.with_arm(|a| a.state()), robot_state::STOPPING);
    std::thread::sleep(std::time::Duration::from_millis(800));
    assert_eq!(twin.with_arm(|a| a.state()), robot_state::STOPPING, "stopped by the watchdog");
    let outcome = env.step(&[0.5, 0.0]).unwrap();
    assert_eq!(outcome.info.get("watchdog_stops"), Some(&InfoValue::Int(1)));
    assert_ne!(twin.with_arm(|a| a.state()), robot_state::STOPPING, "running again");
}

#[test]
fn a_controller_error_after_a_watchdog_stop_is_never_cleared_by_a_step() {
    let twin = twin(TwinScene::Reach);
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    for round in 0..2 {
        env.reset(Some(2)).unwrap();
        env.step(&[0.5, 0.0]).unwrap();
        let stopped = || twin.with_arm(|a| a.state()) == robot_state::STOPPING;
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while !stopped() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        assert!(stopped(), "round {round}: the watchdog stopped the arm");
        // A fault while stopped (after the first trip, and again after a later one).
        twin.with_arm(|a| a.fault(22));
        let err = env.step(&[0.5, 0.0]).unwrap_err();
        assert_eq!(err.code, ErrorCode::RobotError, "round {round}: {err}");
        assert!(err.message.contains("error code 22"), "{err}");
        assert_eq!(twin.with_arm(|a| a.error_code), 22, "round {round}: still set");
        assert_eq!(env.step(&[0.5, 0.0]).unwrap_err().code, ErrorCode::EpisodeOver);
        assert_eq!(twin.with_arm(|a| a.error_code), 22, "a step does not clear it");
        let reset = env.reset(Some(2)).unwrap();
        assert_eq!(reset.info.get("cleared_error_code"), Some(&InfoValue::Int(22)));
        assert_eq!(twin.with_arm(|a| a.error_code), 0, "only the reset cleared it");
        env.step(&[0.5, 0.0]).unwrap();
    }
}

#[test]
fn a_controller_error_or_disconnect_ends_the_episode_and_reset_recovers() {
    let twin = twin(TwinScene::Reach);
    let (command, side) = (twin.command_address().port(), twin.side_address().port());
    let token = twin.side_token().to_owned();
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    env.reset(Some(0)).unwrap();
    twin.with_arm(|a| a.fault(31));
    let err = env.step(&[0.2, 0.2]).unwrap_err();
    assert_eq!(err.code, ErrorCode::RobotError, "{err}");
    assert!(err.message.contains("error code 31"), "{err}");
    assert_eq!(env.step(&[0.0, 0.0]).unwrap_err().code, ErrorCode::EpisodeOver);
    let reset = env.reset(Some(0)).unwrap();
    assert_eq!(reset.info.get("cleared_error_code"), Some(&InfoValue::Int(31)), "read back");
    env.step(&[0.1, 0.0]).unwrap();
    // The controller goes away mid-episode.
    twin.shutdown();
    let err = env.step(&[0.1, 0.0]).unwrap_err();
    assert_eq!(err.code, ErrorCode::RobotError, "{err}");
    assert!(err.message.contains("connection"), "{err}");
    // It comes back on the same ports: the next reset reconnects.
    let _back = restart(TwinScene::Reach, 10.0, command, side, Some(&token));
    env.reset(Some(0)).unwrap();
    env.step(&[0.1, 0.0]).unwrap();
}

#[test]
fn an_emergency_stop_stops_the_arm_and_ends_the_episode() {
    let twin = twin(TwinScene::Reach);
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::State, "twin")).unwrap();
    env.reset(Some(0)).unwrap();
    env.emergency_stop().unwrap();
    assert_eq!(twin.with_arm(|a| a.state()), robot_state::STOPPING);
    assert_eq!(env.step(&[0.1, 0.0]).unwrap_err().code, ErrorCode::EpisodeOver);
    env.reset(Some(0)).unwrap();
}

#[test]
fn one_env_per_arm_under_any_name_and_only_allowed_controllers() {
    let twin = twin(TwinScene::Reach);
    let port = twin.command_address().port();
    let named = |controller: &str| {
        let mut options = options(&twin, ObsMode::State, "twin");
        options.robot.controller = Some(controller.into());
        options
    };
    let mut config = config_of(&twin);
    config.controllers = vec![format!("127.0.0.1:{port}"), format!("localhost:{port}")];
    let first = real_within(REACH, config.clone(), &named(&format!("127.0.0.1:{port}"))).unwrap();
    let err =
        real_within(REACH, config.clone(), &named(&format!("localhost:{port}"))).err().unwrap();
    assert_eq!(err.code, ErrorCode::Busy, "the same arm by another name: {err}");
    // Not listed exactly: refused before anything is connected to.
    for other in [format!("127.0.0.1:0{port}"), "127.0.0.1:22".into(), "192.168.1.207:502".into()] {
        let err = real_within(REACH, config.clone(), &named(&other)).err().unwrap();
        assert_eq!(err.code, ErrorCode::BadRequest, "{other}: {err}");
        assert!(err.message.contains("not one this server allows"), "{other}: {err}");
    }
    drop(first);
    let mut camera = options(&twin, ObsMode::State, "twin");
    camera.robot.camera = Some("/dev/sda".into());
    assert!(real(REACH, &twin, &camera).err().unwrap().message.contains("/dev/sda"));
    let mut reward = options(&twin, ObsMode::State, "magic");
    reward.robot.camera = None;
    assert!(real(REACH, &twin, &reward).err().unwrap().message.contains("magic"));
    let sim_with_robot =
        EnvOptions { robot: named("127.0.0.1:502").robot, ..EnvOptions::default() };
    assert!(make_with("xarm/reach", &sim_with_robot).err().unwrap().message.contains("real tasks"));
    // The process's own config (no --robot-config): no arm at all.
    let err = make_with(REACH, &options(&twin, ObsMode::State, "operator")).err().unwrap();
    assert!(err.message.contains("not one this server allows (none)"), "{err}");
}

#[test]
fn twin_cameras_rewards_and_side_channels_need_a_twin_config() {
    let twin = twin(TwinScene::Reach);
    let mut plain = config_of(&twin);
    plain.twin = false;
    for (camera, reward) in [(None, Some("twin")), (Some("twin"), Some("operator")), (None, None)] {
        let mut options = options(&twin, ObsMode::State, "operator");
        options.robot.camera = camera.map(str::to_owned);
        options.robot.reward = reward.map(str::to_owned);
        let err = real_within(REACH, plain.clone(), &options).err().unwrap();
        assert_eq!(err.code, ErrorCode::BadRequest, "{camera:?} {reward:?}: {err}");
    }
    let mut side = options(&twin, ObsMode::State, "twin");
    side.robot.side_channel = Some(format!("127.0.0.1:{}", twin.command_address().port()));
    let err = real(REACH, &twin, &side).err().unwrap();
    assert!(err.message.contains("is not the twin's side channel"), "{err}");
    // Without the token the side channel turns a local process away.
    let mut stranger = SideChannel::new(twin.side_address().to_string(), "0".repeat(32));
    assert!(stranger.truth().is_err());
    assert!(stranger.fault(22).is_err());
    assert_eq!(twin.with_arm(|a| a.error_code), 0, "no fault was injected");
    assert!(side_of(&twin).truth().is_ok());
    assert!(twin.side_address().ip().is_loopback());
}

#[test]
fn vision_and_operator_rewards_follow_the_rendered_scene() {
    let twin = twin(TwinScene::Reach);
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::All, "vision")).unwrap();
    // The expert (twin truth) moves the prism over the target; vision must agree at both ends.
    env.reset(Some(0)).unwrap();
    let mut rewards = Vec::new();
    for _ in 0..30 {
        let action = env.expert_action().unwrap();
        rewards.push(env.step(&action).unwrap().reward);
    }
    assert_eq!(rewards[0], 0.0, "{rewards:?}");
    assert_eq!(*rewards.last().unwrap(), 1.0, "{rewards:?}");
    drop(env);

    // Pick: the vision provider on frames of the twin's pick scene, grasped and lifted by hand.
    let pick = twin_on(TwinScene::Pick, 1.0, 0, 0);
    let mut side = side_of(&pick);
    let mut vision = VisionReward::new(VisionCalibration::default());
    let frame = |side: &mut SideChannel| {
        let rgb = side.frame(224).unwrap();
        let mut chw = vec![0u8; rgb.len()];
        for i in 0..224 * 224 {
            for c in 0..3 {
                chw[c * 224 * 224 + i] = rgb[3 * i + c];
            }
        }
        chw
    };
    let image = frame(&mut side);
    fn input(image: &[u8], stuck: bool) -> RewardInput<'_> {
        RewardInput { task: RealTaskKind::Pick, image, size: 224, gripper_stuck: stuck }
    }
    assert_eq!(vision.reward(&input(&image, false)).unwrap().reward, 0.0);
    assert_eq!(vision.reward(&input(&image, true)).unwrap().reward, 0.5, "grasped, not lifted");
    pick.with_arm(|a| a.lift_object_by(0.1));
    let lifted = frame(&mut side);
    assert_eq!(vision.reward(&input(&lifted, true)).unwrap().reward, 1.0);

    // Operator: the label in force, reset to 0 with each episode.
    let mut env = real(REACH, &twin, &options(&twin, ObsMode::State, "operator")).unwrap();
    env.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
    OperatorBoard::label(Some(&twin.command_address().to_string()), 1.0).unwrap();
    let outcome = env.step(&[0.0, 0.0]).unwrap();
    assert_eq!(outcome.reward, 1.0);
    assert!(success(&outcome.info));
    env.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
}

#[test]
fn every_twin_scene_shows_its_object_to_the_camera() {
    use fowm_envs::real::reward::Colour;
    let calibration = VisionCalibration::default();
    for scene in TwinScene::ALL {
        let twin = twin_on(scene, 1.0, 0, 0);
        let mut side = side_of(&twin);
        side.arrange(5).unwrap();
        let truth = side.truth().unwrap();
        assert_eq!(truth.scene, scene.name());
        let rgb = side.frame(224).unwrap();
        let chw: Vec<u8> = (0..3).flat_map(|c| rgb.iter().skip(c).step_by(3).copied()).collect();
        let colour = if scene == TwinScene::PickOctagon { Colour::Green } else { Colour::Red };
        let object = calibration.blob(&chw, 224, colour);
        assert!(object.is_some(), "{}: no {colour:?} object in view", scene.name());
        let target = calibration.blob(&chw, 224, Colour::Blue);
        assert_eq!(target.is_some(), scene.holds_object(), "{}: the blue target", scene.name());
        if scene == TwinScene::ReachTwoPrisms {
            let plain = twin_on(TwinScene::Reach, 1.0, 0, 0);
            let mut side = side_of(&plain);
            side.arrange(5).unwrap();
            let rgb = side.frame(224).unwrap();
            let chw: Vec<u8> =
                (0..3).flat_map(|c| rgb.iter().skip(c).step_by(3).copied()).collect();
            let one = calibration.blob(&chw, 224, Colour::Red).unwrap();
            assert!(object.unwrap().area > 1.5 * one.area, "a second red prism in view");
        }
    }
}
