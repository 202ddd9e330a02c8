//! The scripted experts solve every task and variant: the end-to-end proof that physics, gripper,
//! workspace clamp and rewards are right. With their mixed-quality noise they land in a middle band.
//!
//! One test per task, so that the harness runs them in parallel.

use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{make_xarm, task_ids, Env, InfoValue};

/// Fraction of seeded episodes whose final step reports success.
fn success_rate(task: &str, episodes: u64, noise: Option<f64>) -> f64 {
    let mut env = make_xarm(task).unwrap();
    let noise = noise.unwrap_or_else(|| env.mixed_quality_noise());
    let mut expert = ScriptedExpert::new(noise, 7);
    let mut successes = 0;
    for seed in 0..episodes {
        env.reset(Some(seed)).unwrap();
        loop {
            let action = expert.act(&env);
            let step = env.step(&action).unwrap();
            if step.truncated {
                successes += matches!(step.info.get("is_success"), Some(InfoValue::Bool(true))) as u32;
                break;
            }
        }
    }
    successes as f64 / episodes as f64
}

fn check_expert(task: &str) {
    let rate = success_rate(task, 100, Some(0.0));
    assert!(rate >= 0.9, "{task}: expert success {rate:.2} < 0.90 over 100 episodes");
    let noisy = success_rate(task, 30, None);
    assert!((0.15..=0.85).contains(&noisy), "{task}: noisy expert success {noisy:.2} outside [0.15, 0.85]");
}

macro_rules! expert_tests {
    ($($name:ident => $task:literal),* $(,)?) => {
        $(#[test] fn $name() { check_expert($task) })*
        const TESTED: &[&str] = &[$($task),*];
    };
}

expert_tests! {
    reach => "xarm/reach",
    push => "xarm/push",
    lift => "xarm/lift",
    pick => "xarm/pick",
    peg_in_box => "xarm/peg_in_box",
    push_cube => "xarm/push-cube",
    push_cube_bright => "xarm/push-cube-bright",
    push_cube_obstacle => "xarm/push-cube-obstacle",
    push_sphere => "xarm/push-sphere",
    push_sphere_bright => "xarm/push-sphere-bright",
    push_sphere_obstacle => "xarm/push-sphere-obstacle",
    push_cylinder => "xarm/push-cylinder",
    push_cylinder_bright => "xarm/push-cylinder-bright",
    push_cylinder_obstacle => "xarm/push-cylinder-obstacle",
}

#[test]
fn every_registered_task_has_an_expert_test() {
    let mut registered = task_ids();
    registered.sort();
    let mut tested = TESTED.to_vec();
    tested.sort();
    assert_eq!(registered, tested);
}
