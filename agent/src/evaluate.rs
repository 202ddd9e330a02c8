//! Evaluation: episodes from fixed seeds without exploration noise; their mean return and
//! success rate (an episode succeeds if success held at any of its steps, as the original's
//! `evaluate`).

use crate::actor::Actor;
use crate::learner::Learner;
use fowm_data::progress::{Display, Progress};
use fowm_envs::{Env, InfoValue};
use rand::Rng;

/// One evaluation's figures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluation {
    pub episode_reward: f64,
    pub success_rate: f64,
}

/// The seed of evaluation episode `i`: apart from every training and collection seed.
fn evaluation_seed(i: usize) -> u64 {
    1_000_000 + i as u64
}

/// Runs `episodes` evaluation episodes (seeds 1 000 000 + i, no exploration), showing progress
/// as `display` says.
pub fn evaluate(
    env: &mut dyn Env,
    learner: &Learner,
    actor: &mut Actor,
    episodes: usize,
    display: Display,
    rng: &mut impl Rng,
) -> anyhow::Result<Evaluation> {
    let mut progress = Progress::new(display, "eval", episodes as u64, "episodes");
    let (mut total_reward, mut successes) = (0.0, 0);
    for i in 0..episodes {
        let mut obs = env.reset(Some(evaluation_seed(i)))?.obs;
        actor.reset();
        let mut succeeded = false;
        loop {
            let action = actor.act(learner, &obs, false, rng)?;
            let step = env.step(&action)?;
            total_reward += step.reward;
            succeeded |= matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
            obs = step.obs;
            if step.terminated || step.truncated {
                successes += succeeded as usize;
                break;
            }
        }
        progress.set(i as u64 + 1);
        progress.note(format!("success {successes}/{}", i + 1));
    }
    progress.finish();
    let n = episodes.max(1) as f64;
    Ok(Evaluation { episode_reward: total_reward / n, success_rate: successes as f64 / n })
}
