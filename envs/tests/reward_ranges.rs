#![cfg(feature = "sim")]
//! Each task's declared reward range holds its rewards: random and full-scale actions, the scripted
//! expert, with and without an action repeat (whose range is the sum of its repeats').

use fowm_envs::{make_with, EnvOptions};
use rand::{Rng, SeedableRng};

#[test]
fn rewards_stay_inside_each_tasks_declared_range() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for task in ["xarm/reach", "xarm/push", "xarm/lift", "xarm/peg_in_box", "xarm/push-sphere"] {
        for action_repeat in [1, 2] {
            let options = EnvOptions { action_repeat, ..EnvOptions::default() };
            let mut env = make_with(task, &options).unwrap();
            let (low, high) = env.reward_range();
            assert!(low.is_finite() && high.is_finite() && low < high, "{task}: {low}..{high}");
            let dims = env.spec().action_space.as_box().unwrap().shape[0];
            for episode in 0..3u64 {
                env.reset(Some(episode)).unwrap();
                loop {
                    let action: Vec<f32> = match episode {
                        0 => env.expert_action().unwrap(),
                        1 => (0..dims).map(|_| rng.random_range(-1.0..=1.0)).collect(),
                        _ => (0..dims).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 }).collect(),
                    };
                    let outcome = env.step(&action).unwrap();
                    let r = outcome.reward;
                    assert!(
                        low <= r && r <= high,
                        "{task} ×{action_repeat}: {r} outside {low}..{high}"
                    );
                    if outcome.truncated || outcome.terminated {
                        break;
                    }
                }
            }
        }
    }
}
