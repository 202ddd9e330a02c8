//! A diverged simulation ends the episode with `simulation_unstable`; a MuJoCo error panics in the
//! thread that hit it instead of ending the process.

use fowm_envs::sim::{physics, XarmEnv};
use fowm_envs::{make_xarm, Env, ErrorCode};
use mujoco_rs::prelude::{MjData, MjModel};
use std::sync::Arc;

/// Steps once after `corrupt` and checks that the episode ended with `simulation_unstable` naming
/// `what`, and that a reset recovers.
fn assert_unstable_then_recovers(env: &mut XarmEnv, what: &str, corrupt: impl Fn(&mut XarmEnv)) {
    env.reset(Some(0)).unwrap();
    env.step(&[0.0, 0.0, 0.0]).unwrap();
    corrupt(env);
    let err = env.step(&[0.0, 0.0, 0.0]).unwrap_err();
    assert_eq!(err.code, ErrorCode::SimulationUnstable, "{err}");
    assert!(err.message.contains(what), "{}", err.message);
    assert!(err.message.contains("t = 0.100 s"), "{}", err.message);
    let err = env.step(&[0.0, 0.0, 0.0]).unwrap_err();
    assert_eq!(err.code, ErrorCode::EpisodeOver, "{err}");
    env.reset(Some(0)).unwrap();
    for _ in 0..3 {
        env.step(&[0.5, 0.0, -0.5]).unwrap();
    }
}

#[test]
fn a_diverged_state_ends_the_episode_and_reset_recovers() {
    let mut env = make_xarm("xarm/reach").unwrap();
    assert_unstable_then_recovers(&mut env, "QVEL", |env| env.sim_mut().data.qvel_mut()[0] = 1e11);
    assert_unstable_then_recovers(&mut env, "QPOS", |env| {
        env.sim_mut().data.qpos_mut()[1] = f64::NAN
    });
}

#[test]
fn a_bad_control_is_flagged() {
    let mut env = make_xarm("xarm/lift").unwrap();
    env.reset(Some(0)).unwrap();
    let data = &mut env.sim_mut().data;
    data.ctrl_mut()[0] = f64::NAN;
    let err = physics::step_checked(data, 5).unwrap_err();
    assert_eq!(err.code, ErrorCode::SimulationUnstable);
    assert!(err.message.contains("CTRL"), "{}", err.message);
}

#[test]
fn a_mujoco_error_panics_in_its_thread_and_the_process_goes_on() {
    physics::install_error_handler();
    // Too little arena for one step: mj_step's stack allocation fails with mju_error.
    let xml = r#"<mujoco><size memory="4K"/><worldbody>
        <body><freejoint/><geom size="0.1"/></body><body pos="0 0 0.1"><freejoint/><geom size="0.1"/></body>
        </worldbody></mujoco>"#;
    let model = Arc::new(MjModel::from_xml_string(xml).unwrap());
    let mut data = MjData::new(model);
    let panic = std::thread::spawn(move || physics::step(&mut data)).join().unwrap_err();
    let message = panic.downcast_ref::<String>().expect("a formatted panic message");
    assert!(message.starts_with("MuJoCo error: mj_stackAlloc: out of memory"), "{message}");
    // The process, and MuJoCo in it, still work.
    let mut env = make_xarm("xarm/reach").unwrap();
    env.reset(Some(1)).unwrap();
    env.step(&[0.0, 1.0, 0.0]).unwrap();
}
