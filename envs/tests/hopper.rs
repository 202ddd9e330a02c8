//! The D4RL hopper: its physics falls and terminates under random actions and stands under a
//! joint-holding controller until the time limit truncates; rewards, observations and health at
//! states built by hand.

use fowm_envs::d4rl::hopper::{self, HopperEnv};
use fowm_envs::{make, Env, ErrorCode, ObsMode, StepOutcome};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The standing pose's qpos (root x, height, pitch, three joints) and zero velocities.
const STANDING: [f64; 6] = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0];

fn state(outcome: &StepOutcome) -> Vec<f32> {
    outcome.obs.get("state").unwrap().as_f32().unwrap().to_vec()
}

fn step(env: &mut HopperEnv, action: &[f32]) -> StepOutcome {
    env.step(action).unwrap()
}

#[test]
fn random_actions_make_it_fall_and_terminate_without_truncation() {
    let mut env = make("d4rl/hopper").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for seed in 0..5 {
        env.reset(Some(seed)).unwrap();
        let mut steps = 0;
        let last = loop {
            let action: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..=1.0)).collect();
            let outcome = env.step(&action).unwrap();
            steps += 1;
            if outcome.terminated || outcome.truncated {
                break outcome;
            }
        };
        assert!(last.terminated && !last.truncated, "seed {seed}: ended by the time limit");
        assert!(steps < 200, "seed {seed}: a random hopper falls within 200 steps, not {steps}");
        let s = state(&last);
        let (height, pitch) = (s[0] as f64, s[1] as f64);
        assert!(
            height <= hopper::MIN_HEIGHT || pitch.abs() >= hopper::MAX_PITCH,
            "seed {seed}: terminated at height {height}, pitch {pitch}"
        );
        let err = env.step(&[0.0; 3]).unwrap_err();
        assert_eq!(err.code, ErrorCode::EpisodeOver);
    }
}

#[test]
fn holding_the_joints_stands_until_the_time_limit_truncates() {
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    env.reset(Some(3)).unwrap();
    let mut total = 0.0;
    for t in 1..=hopper::EPISODE_STEPS {
        // A PD controller holding the three joints at zero: the body stands on its foot.
        let obs = env.observation();
        let s: Vec<f64> =
            obs.get("state").unwrap().as_f32().unwrap().iter().map(|&x| x as f64).collect();
        let action: Vec<f32> =
            (0..3).map(|j| (-2.0 * s[2 + j] - 0.2 * s[8 + j]).clamp(-1.0, 1.0) as f32).collect();
        let outcome = step(&mut env, &action);
        total += outcome.reward;
        assert!(!outcome.terminated, "fell at step {t}: {:?}", state(&outcome));
        assert_eq!(outcome.truncated, t == hopper::EPISODE_STEPS, "step {t}");
    }
    // Standing still earns the alive bonus and little else.
    assert!((total - 1000.0).abs() < 20.0, "return {total}");
}

#[test]
fn the_reward_is_forward_velocity_plus_alive_bonus_minus_control_cost() {
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    // Moving forward at 2 m/s in the air, joints still: the root keeps its speed for one step.
    env.set_state(&STANDING, &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let outcome = step(&mut env, &[0.0; 3]);
    assert!((outcome.reward - 3.0).abs() < 1e-9, "reward {}", outcome.reward);
    let action = [0.5f32, -1.0, 0.25];
    env.set_state(&STANDING, &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let outcome = step(&mut env, &action);
    let x_velocity = match outcome.info["x_velocity"] {
        fowm_envs::InfoValue::Float(v) => v,
        ref other => panic!("x_velocity is {other:?}"),
    };
    let cost = 1e-3 * (0.25 + 1.0 + 0.0625);
    assert!((outcome.reward - (x_velocity + 1.0 - cost)).abs() < 1e-9, "reward {}", outcome.reward);
    assert!(matches!(outcome.info["is_success"], fowm_envs::InfoValue::Bool(false)));
    // Actions beyond the bounds are clipped before they cost.
    env.set_state(&STANDING, &[0.0; 6]).unwrap();
    let clipped = step(&mut env, &[5.0, 0.0, 0.0]);
    env.set_state(&STANDING, &[0.0; 6]).unwrap();
    let bound = step(&mut env, &[1.0, 0.0, 0.0]);
    assert_eq!(clipped.reward, bound.reward);
}

#[test]
fn unhealthy_states_terminate_and_healthy_ones_do_not() {
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    let cases: [(&str, [f64; 6], [f64; 6], bool); 5] = [
        ("standing", STANDING, [0.0; 6], false),
        ("low", [0.0, 0.6, 0.0, 0.0, 0.0, 0.0], [0.0; 6], true),
        ("pitched forward", [0.0, 1.25, 0.3, 0.0, 0.0, 0.0], [0.0; 6], true),
        ("pitched back", [0.0, 1.25, -0.3, 0.0, 0.0, 0.0], [0.0; 6], true),
        ("spinning joint", STANDING, [0.0, 0.0, 0.0, 0.0, 150.0, 0.0], true),
    ];
    for (what, qpos, qvel, fallen) in cases {
        env.set_state(&qpos, &qvel).unwrap();
        let outcome = step(&mut env, &[0.0; 3]);
        assert_eq!(outcome.terminated, fallen, "{what}: {:?}", state(&outcome));
        assert!(!outcome.truncated, "{what}");
    }
    // The root's x is unbounded: a hopper far along the track is healthy.
    env.set_state(&[500.0, 1.25, 0.0, 0.0, 0.0, 0.0], &[0.0; 6]).unwrap();
    assert!(env.is_healthy());
}

#[test]
fn observations_are_qpos_without_x_and_clipped_velocities() {
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    let obs = env
        .set_state(&[7.0, 1.2, 0.05, -0.1, -0.2, 0.3], &[1.0, -2.0, 3.0, 50.0, -50.0, 4.0])
        .unwrap();
    let s = obs.get("state").unwrap().as_f32().unwrap();
    assert_eq!(s, &[1.2, 0.05, -0.1, -0.2, 0.3, 1.0, -2.0, 3.0, 10.0, -10.0, 4.0]);
    assert_eq!(env.spec().max_episode_steps, 1000);
    assert!((env.spec().step_seconds - 0.008).abs() < 1e-12);
}

#[test]
fn resets_are_seeded_and_near_the_standing_pose() {
    let mut a = make("d4rl/hopper").unwrap();
    let mut b = make("d4rl/hopper").unwrap();
    let first = a.reset(Some(11)).unwrap().obs;
    assert_eq!(first, b.reset(Some(11)).unwrap().obs);
    assert_ne!(first, a.reset(Some(12)).unwrap().obs);
    let s = first.get("state").unwrap().as_f32().unwrap();
    let standing = [1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    for (i, (&x, &base)) in s.iter().zip(&standing).enumerate() {
        assert!((x as f64 - base).abs() <= hopper::RESET_NOISE + 1e-7, "element {i}: {x}");
    }
}

#[test]
fn only_state_observations_are_offered() {
    let err = HopperEnv::new(ObsMode::Rgb).err().unwrap();
    assert!(err.message.contains("d4rl/hopper observes its state only"), "{}", err.message);
    let options = fowm_envs::EnvOptions { obs: ObsMode::All, ..Default::default() };
    assert!(fowm_envs::make_with("d4rl/hopper", &options).is_err());
    let err = fowm_envs::make_xarm("d4rl/hopper").err().unwrap();
    assert!(err.message.contains("not an xArm task"), "{}", err.message);
    assert_eq!(fowm_envs::episode_steps("d4rl/hopper").unwrap(), 1000);
    assert_eq!(fowm_envs::episode_steps("xarm/push").unwrap(), 50);
}

#[test]
fn the_camera_follows_the_body() {
    // The body's pixels: its orange (red well above blue), unlike the green floor and grey sky.
    fn body_pixels(frame: &fowm_envs::Array) -> usize {
        let p = frame.as_u8().unwrap();
        let n = p.len() / 3;
        (0..n).filter(|&i| p[i] as i32 - p[2 * n + i] as i32 > 60).count()
    }
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    env.set_state(&STANDING, &[0.0; 6]).unwrap();
    let near = env.render(64).unwrap();
    assert_eq!(near.shape(), &[3, 64, 64]);
    let seen = body_pixels(&near);
    assert!(seen > 40, "the body covers {seen} pixels of 4096");
    // 50 m along the track the body is still in view, as large.
    env.set_state(&[50.0, 1.25, 0.0, 0.0, 0.0, 0.0], &[0.0; 6]).unwrap();
    let far = body_pixels(&env.render(64).unwrap());
    assert!(far.abs_diff(seen) * 5 < seen, "{far} body pixels far along, {seen} at the start");
}
