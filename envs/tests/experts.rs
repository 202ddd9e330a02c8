//! The scripted experts solve every task and variant: the end-to-end proof that physics, gripper,
//! workspace clamp and rewards are right. With their mixed-quality noise they land in a middle band.
//!
//! One test per task, so that the harness runs them in parallel.

use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{make_xarm, task_ids, Env, InfoValue};

/// Fraction of `episodes` seeded episodes in which `expert` (noise `noise`) succeeds at the final step.
fn success_rate(env: &mut dyn Env, episodes: u64, noise: f64) -> f64 {
    let mut expert = ScriptedExpert::new(noise, 7);
    let mut successes = 0;
    for seed in 0..episodes {
        env.reset(Some(seed)).unwrap();
        loop {
            let action = expert.perturb(env.expert_action().unwrap());
            let step = env.step(&action).unwrap();
            if step.truncated {
                successes +=
                    matches!(step.info.get("is_success"), Some(InfoValue::Bool(true))) as u32;
                break;
            }
        }
    }
    successes as f64 / episodes as f64
}

fn check_expert(task: &str) {
    let mut env = make_xarm(task).unwrap();
    let rate = success_rate(&mut env, 100, 0.0);
    assert!(rate >= 0.9, "{task}: expert success {rate:.2} < 0.90 over 100 episodes");
    let noise = env.mixed_quality_noise();
    let noisy = success_rate(&mut env, 30, noise);
    assert!(
        (0.15..=0.85).contains(&noisy),
        "{task}: noisy expert success {noisy:.2} outside [0.15, 0.85]"
    );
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
    // The real tasks' expert runs on the twin (tests/twin_tasks.rs); the D4RL tasks have none
    // (their data come from trained agents or D4RL's files).
    let mut registered: Vec<_> =
        task_ids().into_iter().filter(|t| t.starts_with("xarm/")).collect();
    registered.sort();
    let mut tested = TESTED.to_vec();
    tested.sort();
    assert_eq!(registered, tested);
}

/// At the agent's action repeat (2: each action held two env steps) the experts of the four base
/// tasks still solve them, and the repeat-2 noise level gives mixed-quality data.
#[test]
fn experts_plan_for_held_actions() {
    use fowm_envs::{make_with, EnvOptions};
    for task in ["xarm/reach", "xarm/push", "xarm/lift", "xarm/peg_in_box"] {
        let options = EnvOptions { action_repeat: 2, ..Default::default() };
        let mut probe = make_xarm(task).unwrap();
        probe.sim_mut().expert_hold_steps = 2;
        let mixed = probe.mixed_quality_noise();
        assert!(
            mixed < make_xarm(task).unwrap().mixed_quality_noise(),
            "{task}: held actions need less noise"
        );
        for (noise, band) in [(0.0, 0.9..=1.0), (mixed, 0.15..=0.85)] {
            let rate = success_rate(make_with(task, &options).unwrap().as_mut(), 30, noise);
            assert!(
                band.contains(&rate),
                "{task}, action repeat 2, noise {noise}: success {rate:.2} outside {band:?}"
            );
        }
    }
}

/// The push expert comes down behind the object once and pushes it home without lifting off
/// between pushes (at the agent's action repeat): few mode switches, so that a learner can
/// imitate it from its data. An expert that rose and re-approached whenever its pads drifted a
/// centimetre off the push line was one that behaviour cloning could not follow (issue 26).
#[test]
fn the_push_expert_comes_down_once_and_pushes_without_lifting_off() {
    use fowm_envs::{make_with, EnvOptions};
    let options = EnvOptions { action_repeat: 2, ..Default::default() };
    let mut env = make_with("xarm/push", &options).unwrap();
    let (episodes, mut lifted) = (40, 0);
    for seed in 0..episodes {
        let mut obs = env.reset(Some(seed)).unwrap().obs;
        let (mut was_low, mut lifted_off) = (false, false);
        loop {
            // From the state's eef − object (25..28) and object − goal (28..31): low behind the
            // object is at its height, on the far side from the goal.
            let state = obs.get("state").and_then(|a| a.as_f32()).unwrap().to_vec();
            let (eef_obj, obj_goal) = (&state[25..28], &state[28..31]);
            let ahead = -(eef_obj[0] * obj_goal[0] + eef_obj[1] * obj_goal[1])
                / obj_goal[0].hypot(obj_goal[1]);
            lifted_off |= was_low && eef_obj[2] > 0.05;
            was_low |= eef_obj[2] < 0.03 && ahead < -0.03;
            let action = env.expert_action().unwrap();
            let step = env.step(&action).unwrap();
            let success = matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
            if success || step.truncated {
                break;
            }
            obs = step.obs;
        }
        lifted += lifted_off as u32;
    }
    assert!(
        lifted <= 2,
        "the push expert lifted off between pushes in {lifted}/{episodes} episodes"
    );
}
