//! Evaluation: episodes from fixed seeds without exploration noise; each episode's return,
//! success and length, and their mean return and success rate (an episode succeeds if success
//! held at any of its steps, as the original's `evaluate`). Each episode seeds the env, the
//! planner's generator and libtorch's from its own seed, so an evaluation is a function of the
//! agent alone: the same model scores the same whenever it is evaluated, and evaluating draws
//! nothing from training's random streams. Videos (`Video`) change nothing either: rendering
//! only reads the env's state.

use crate::actor::Actor;
use crate::learner::Learner;
use crate::video::{Recording, Video};
use fowm_data::progress::{Display, Progress};
use fowm_envs::{Env, InfoValue};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// One evaluation episode's figures (a row of eval_episodes.csv after the step).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EpisodeRecord {
    /// The episode's index in the evaluation.
    pub episode: usize,
    pub seed: u64,
    /// The episode's return (the sum of its rewards).
    pub episode_reward: f64,
    /// Whether success held at any of its steps (0 or 1 in CSV files).
    #[serde(serialize_with = "zero_or_one")]
    pub episode_success: bool,
    /// Agent steps (a video has one frame more: the reset's).
    pub episode_length: usize,
}

impl EpisodeRecord {
    /// The column names of the fields (a test checks them against serde).
    pub const COLUMNS: [&str; 5] =
        ["episode", "seed", "episode_reward", "episode_success", "episode_length"];
}

fn zero_or_one<S: serde::Serializer>(value: &bool, serializer: S) -> Result<S::Ok, S::Error> {
    serializer.serialize_u8(*value as u8)
}

/// One evaluation: its episodes and their means.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// The mean of the episodes' returns.
    pub episode_reward: f64,
    /// The share of episodes that succeeded.
    pub success_rate: f64,
    pub episodes: Vec<EpisodeRecord>,
}

impl Evaluation {
    /// The evaluation of `episodes`, with their means (0 without episodes).
    pub fn of(episodes: Vec<EpisodeRecord>) -> Self {
        let n = episodes.len().max(1) as f64;
        let returns: f64 = episodes.iter().map(|e| e.episode_reward).sum();
        let successes = episodes.iter().filter(|e| e.episode_success).count();
        Self { episode_reward: returns / n, success_rate: successes as f64 / n, episodes }
    }
}

/// The seed of evaluation episode `i`: apart from every training and collection seed.
fn evaluation_seed(i: usize) -> u64 {
    1_000_000 + i as u64
}

/// Runs `episodes` evaluation episodes (seeds 1 000 000 + i, no exploration), showing progress
/// as `display` says, and with `video` writes each episode's video once it ends (the folder must
/// be prepared). Leaves libtorch's generator seeded from the last episode's seed.
pub fn evaluate(
    env: &mut dyn Env,
    learner: &Learner,
    actor: &mut Actor,
    episodes: usize,
    display: Display,
    video: Option<&Video>,
) -> anyhow::Result<Evaluation> {
    let mut progress = Progress::new(display, "eval", episodes as u64, "episodes");
    let mut records = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let seed = evaluation_seed(i);
        let mut obs = env.reset(Some(seed))?.obs;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        actor.refresh(learner)?;
        tch::manual_seed(seed as i64);
        actor.reset();
        let mut recording = video.map(|v| Recording::new(v.size));
        if let Some(recording) = &mut recording {
            recording.capture(env)?;
        }
        let mut record = EpisodeRecord {
            episode: i,
            seed,
            episode_reward: 0.0,
            episode_success: false,
            episode_length: 0,
        };
        loop {
            let action = actor.act(learner, &obs, false, &mut rng)?;
            let step = env.step(&action)?;
            if let Some(recording) = &mut recording {
                recording.capture(env)?;
            }
            record.episode_reward += step.reward;
            record.episode_length += 1;
            record.episode_success |=
                matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
            obs = step.obs;
            if step.terminated || step.truncated {
                break;
            }
        }
        if let (Some(video), Some(recording)) = (video, &recording) {
            recording.write(&video.path(i, seed), video.frame_delay)?;
        }
        records.push(record);
        let successes = records.iter().filter(|e| e.episode_success).count();
        progress.set(i as u64 + 1);
        progress.note(format!("success {successes}/{}", i + 1));
    }
    progress.finish();
    Ok(Evaluation::of(records))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_columns_are_its_serialised_field_names() {
        let mut writer = csv::Writer::from_writer(vec![]);
        let record = EpisodeRecord {
            episode: 1,
            seed: 1_000_001,
            episode_reward: 2.5,
            episode_success: true,
            episode_length: 25,
        };
        writer.serialize(record).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        assert_eq!(text, format!("{}\n1,1000001,2.5,1,25\n", EpisodeRecord::COLUMNS.join(",")));
    }

    #[test]
    fn means_are_over_the_episodes() {
        let record = |episode_reward, episode_success| EpisodeRecord {
            episode: 0,
            seed: 0,
            episode_reward,
            episode_success,
            episode_length: 1,
        };
        let e = Evaluation::of(vec![record(1.0, true), record(2.0, false)]);
        assert_eq!((e.episode_reward, e.success_rate), (1.5, 0.5));
        assert_eq!(Evaluation::of(vec![]).success_rate, 0.0);
    }
}
