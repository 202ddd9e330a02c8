//! Evaluation: episodes from given seeds without exploration noise; each episode's return,
//! success and length, and their mean return and success rate (an episode succeeds if success
//! held at any of its steps, as the original's `evaluate`). Each episode seeds the env, the
//! planner's generator and libtorch's from its own seed, so an evaluation is a function of the
//! agent and its seeds alone, and evaluating draws nothing from training's random streams.
//! Training evaluates each round from other start states ([`round_seeds`]: per run seed and
//! step), `fowm-agent eval` from fixed ones ([`FIXED_SEEDS`], or `--seed`), so checkpoints
//! compare on the same episodes. Videos (`Video`) change nothing either: rendering only reads
//! the env's state.

use crate::actor::Actor;
use crate::learner::Learner;
use crate::planner::PlanStats;
use crate::video::{Recording, Video};
use fowm_common::progress::{Display, Progress};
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
    /// The planner's diagnostics, means over the episode's plans (empty when π acts alone).
    /// The share of the final elites that were π's samples.
    pub pi_elite_share: Option<f64>,
    /// The final elites' mean uncertainty penalty λ (Σ γ^t u_t + γ^H u_H).
    pub penalty: Option<f64>,
    /// The final elites' mean |penalised return|.
    pub abs_value: Option<f64>,
    /// The sum over the episode of the model's reward R(z, a) for the actions taken.
    pub predicted_return: Option<f64>,
    /// The mean |R(z, a) − r| between the model's and the env's reward of each step.
    pub reward_error: Option<f64>,
    /// The mean distance ‖a − a*‖ between the agent's action and the scripted expert's a* in
    /// the same state (only when asked for, and the env has an expert).
    pub expert_gap: Option<f64>,
}

impl EpisodeRecord {
    /// The column names of the fields (a test checks them against serde).
    pub const COLUMNS: [&str; 11] = [
        "episode",
        "seed",
        "episode_reward",
        "episode_success",
        "episode_length",
        "pi_elite_share",
        "penalty",
        "abs_value",
        "predicted_return",
        "reward_error",
        "expert_gap",
    ];

    /// A record of no steps yet.
    fn start(episode: usize, seed: u64) -> Self {
        Self {
            episode,
            seed,
            episode_reward: 0.0,
            episode_success: false,
            episode_length: 0,
            pi_elite_share: None,
            penalty: None,
            abs_value: None,
            predicted_return: None,
            reward_error: None,
            expert_gap: None,
        }
    }
}

/// Sums of the planner's per-step diagnostics over an episode.
#[derive(Default)]
struct PlanSums {
    plans: usize,
    policy_elite_share: f64,
    penalty: f64,
    abs_value: f64,
    predicted_return: f64,
    reward_error: f64,
}

impl PlanSums {
    /// Adds one step's plan `stats` and the env's `reward` for its action.
    fn add(&mut self, stats: &PlanStats, reward: f64) {
        self.plans += 1;
        self.policy_elite_share += stats.policy_elite_share;
        self.penalty += stats.penalty;
        self.abs_value += stats.abs_value;
        self.predicted_return += stats.predicted_reward;
        self.reward_error += (stats.predicted_reward - reward).abs();
    }

    /// The episode's means into `record` (nothing when no step was planned).
    fn record(&self, record: &mut EpisodeRecord) {
        if self.plans == 0 {
            return;
        }
        let n = self.plans as f64;
        record.pi_elite_share = Some(self.policy_elite_share / n);
        record.penalty = Some(self.penalty / n);
        record.abs_value = Some(self.abs_value / n);
        record.predicted_return = Some(self.predicted_return);
        record.reward_error = Some(self.reward_error / n);
    }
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

    /// The mean over the episodes of a diagnostic (none unless every episode has it).
    pub fn mean_of(&self, field: impl Fn(&EpisodeRecord) -> Option<f64>) -> Option<f64> {
        let values: Option<Vec<f64>> = self.episodes.iter().map(field).collect();
        values.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64)
    }
}

/// The first episode seed of `fowm-agent eval` unless `--seed` says otherwise: episode i starts
/// from seed 1 000 000 + i.
pub const FIXED_SEEDS: u64 = 1_000_000;

/// The first episode seed of a run's evaluation round at `step` of `phase` (offline: 0, online:
/// 1), episode i starting from it + i: a different set of start states for every round and every
/// run seed, each a multiple of 2¹⁶ at or above 2⁶² so that the rounds' 65 536 seeds never meet
/// each other's (but by a hash collision) nor training's and collection's seeds (below 2⁶²).
pub fn round_seeds(run_seed: u64, phase: u64, step: u64) -> u64 {
    let mut x = run_seed ^ phase.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.rotate_left(32);
    for _ in 0..2 {
        // SplitMix64's finaliser.
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
    }
    (x | 1 << 62) & !0xFFFF
}

/// How to evaluate: episodes, progress display, videos, and whether to compare each action with
/// the env's scripted expert.
pub struct EvalPlan<'a> {
    pub episodes: usize,
    pub display: Display,
    /// Write each episode's video here once it ends (the folder must be prepared).
    pub video: Option<&'a Video>,
    /// Record each episode's mean ‖a − a*‖ to the expert's action (envs without one: none).
    pub expert_gap: bool,
    /// Episode i starts from seed `first_seed + i`.
    pub first_seed: u64,
}

impl EvalPlan<'_> {
    /// `episodes` episodes from [`FIXED_SEEDS`], progress shown as `display`, no videos, no
    /// expert comparison.
    pub fn episodes(episodes: usize, display: Display) -> Self {
        Self { episodes, display, video: None, expert_gap: false, first_seed: FIXED_SEEDS }
    }
}

/// Runs the plan's evaluation episodes (seeds `first_seed + i`, no exploration). Leaves
/// libtorch's generator seeded from the last episode's seed.
pub fn evaluate(
    env: &mut dyn Env,
    learner: &Learner,
    actor: &mut Actor,
    plan: &EvalPlan,
) -> anyhow::Result<Evaluation> {
    let (episodes, display, video) = (plan.episodes, plan.display, plan.video);
    let mut progress = Progress::new(display, "eval", episodes as u64, "episodes");
    let mut records = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let seed = plan.first_seed.wrapping_add(i as u64);
        let mut obs = env.reset(Some(seed))?.obs;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        actor.refresh(learner)?;
        tch::manual_seed(seed as i64);
        actor.reset();
        let mut record = EpisodeRecord::start(i, seed);
        let mut recording = video.map(|v| Recording::new(v.size));
        if let Some(recording) = &mut recording {
            recording.capture(env, &record)?;
        }
        let mut sums = PlanSums::default();
        let mut gap = plan.expert_gap.then_some((0.0, 0usize));
        loop {
            let action = actor.act(learner, &obs, false, &mut rng)?;
            if let Some((sum, steps)) = &mut gap {
                match env.expert_action() {
                    Ok(expert) => {
                        *sum += distance(&action, &expert);
                        *steps += 1;
                    }
                    Err(_) => gap = None,
                }
            }
            let step = env.step(&action)?;
            if let Some(stats) = actor.planner.as_ref().and_then(|p| p.last_stats.as_ref()) {
                sums.add(stats, step.reward);
            }
            record.episode_reward += step.reward;
            record.episode_length += 1;
            record.episode_success |=
                matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
            if let Some(recording) = &mut recording {
                recording.capture(env, &record)?;
            }
            obs = step.obs;
            if step.terminated || step.truncated {
                break;
            }
        }
        sums.record(&mut record);
        record.expert_gap = gap.filter(|g| g.1 > 0).map(|(sum, steps)| sum / steps as f64);
        if let (Some(video), Some(recording)) = (video, &recording) {
            recording.write(&video.path(i, seed, record.episode_success), video.frame_delay)?;
        }
        records.push(record);
        let successes = records.iter().filter(|e| e.episode_success).count();
        progress.set(i as u64 + 1);
        progress.note(format!("success {successes}/{}", i + 1));
    }
    progress.finish();
    Ok(Evaluation::of(records))
}

/// The Euclidean distance between two actions.
pub(crate) fn distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>().sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_round_and_run_seed_evaluates_from_its_own_start_states() {
        let mut seen = std::collections::BTreeSet::new();
        for run_seed in 0..8 {
            for phase in 0..2 {
                for step in (0..50_000).step_by(500) {
                    let first = round_seeds(run_seed, phase, step);
                    assert_eq!(
                        first,
                        round_seeds(run_seed, phase, step),
                        "a function of its inputs"
                    );
                    assert!(first >= 1 << 62 && first & 0xFFFF == 0, "{first:#x}");
                    assert!(
                        seen.insert(first),
                        "round ({run_seed}, {phase}, {step}) repeats a seed"
                    );
                }
            }
        }
    }

    #[test]
    fn episode_columns_are_its_serialised_field_names() {
        let mut writer = csv::Writer::from_writer(vec![]);
        let record = EpisodeRecord {
            episode_reward: 2.5,
            episode_success: true,
            episode_length: 25,
            pi_elite_share: Some(0.25),
            predicted_return: Some(-1.5),
            ..EpisodeRecord::start(1, 1_000_001)
        };
        writer.serialize(record).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        let row = "1,1000001,2.5,1,25,0.25,,,-1.5,,";
        assert_eq!(text, format!("{}\n{row}\n", EpisodeRecord::COLUMNS.join(",")));
    }

    #[test]
    fn means_are_over_the_episodes() {
        let record = |episode_reward, episode_success| EpisodeRecord {
            episode_reward,
            episode_success,
            episode_length: 1,
            penalty: Some(episode_reward / 10.0),
            ..EpisodeRecord::start(0, 0)
        };
        let e = Evaluation::of(vec![record(1.0, true), record(2.0, false)]);
        assert_eq!((e.episode_reward, e.success_rate), (1.5, 0.5));
        assert_eq!(e.mean_of(|r| r.penalty), Some(0.15000000000000002));
        assert_eq!(e.mean_of(|r| r.abs_value), None);
        assert_eq!(Evaluation::of(vec![]).success_rate, 0.0);
    }
}
