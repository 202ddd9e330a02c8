//! Evaluation: episodes from fixed seeds without exploration noise; their mean return and
//! success rate (an episode succeeds if success held at any of its steps, as the original's
//! `evaluate`). Each episode seeds the env, the planner's generator and libtorch's from its own
//! seed, so an evaluation is a function of the agent alone: the same model scores the same
//! whenever it is evaluated, and evaluating draws nothing from training's random streams.

use crate::actor::Actor;
use crate::learner::Learner;
use fowm_data::progress::{Display, Progress};
use fowm_envs::{Env, InfoValue};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
/// as `display` says. Leaves libtorch's generator seeded from the last episode's seed.
pub fn evaluate(
    env: &mut dyn Env,
    learner: &Learner,
    actor: &mut Actor,
    episodes: usize,
    display: Display,
) -> anyhow::Result<Evaluation> {
    let mut progress = Progress::new(display, "eval", episodes as u64, "episodes");
    let (mut total_reward, mut successes) = (0.0, 0);
    for i in 0..episodes {
        let seed = evaluation_seed(i);
        let mut obs = env.reset(Some(seed))?.obs;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        tch::manual_seed(seed as i64);
        actor.reset();
        let mut succeeded = false;
        loop {
            let action = actor.act(learner, &obs, false, &mut rng)?;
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
