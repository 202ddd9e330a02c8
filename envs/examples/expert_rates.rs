//! Success rates and returns of the scripted experts, per task.
//!
//! `cargo run --release -p fowm-envs --example expert_rates -- [EPISODES] [NOISE|mixed] [TASK|all] [SEED_OFFSET] [ACTION_REPEAT]`
//! NOISE is the action noise's standard deviation (0 for the plain expert; `mixed`: the task's
//! mixed-quality noise at that action repeat). "final" counts episodes whose last step reports
//! success, "any" those that succeed at some step.

use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{make_with, make_xarm, task_ids, EnvOptions, InfoValue};
fn main() {
    let episodes: u64 = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(20);
    let noise = std::env::args().nth(2).unwrap_or_else(|| "0".into());
    let only = std::env::args().nth(3).filter(|s| s != "all");
    let offset: u64 = std::env::args().nth(4).map(|s| s.parse().unwrap()).unwrap_or(0);
    let action_repeat: u32 = std::env::args().nth(5).map(|s| s.parse().unwrap()).unwrap_or(1);
    for task in task_ids().into_iter().filter(|t| !t.starts_with("real/")) {
        if only.as_deref().is_some_and(|o| o != task) {
            continue;
        }
        let options = EnvOptions { action_repeat, ..Default::default() };
        let mut env = make_with(task, &options).unwrap();
        let noise = match noise.as_str() {
            "mixed" => {
                let mut probe = make_xarm(task).unwrap();
                probe.sim_mut().expert_hold_steps = action_repeat;
                probe.mixed_quality_noise()
            }
            n => n.parse().unwrap(),
        };
        let mut expert = ScriptedExpert::new(noise, 1);
        let (mut final_ok, mut any_ok, mut ret) = (0, 0, 0.0);
        for ep in 0..episodes {
            env.reset(Some(ep + offset)).unwrap();
            let mut any = false;
            loop {
                let a = expert.perturb(env.expert_action().unwrap());
                let s = env.step(&a).unwrap();
                ret += s.reward;
                let ok = matches!(s.info.get("is_success"), Some(InfoValue::Bool(true)));
                any |= ok;
                if s.truncated {
                    final_ok += ok as u32;
                    break;
                }
            }
            any_ok += any as u32;
        }
        println!(
            "{task:28} noise {noise:.3} final {:5.1}%  any {:5.1}%  mean return {:8.2}",
            100.0 * final_ok as f64 / episodes as f64,
            100.0 * any_ok as f64 / episodes as f64,
            ret / episodes as f64
        );
    }
}
