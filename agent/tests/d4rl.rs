//! The D4RL hopper in the agent: a fall is a terminal step whose TD target does not bootstrap,
//! the time limit is not; the authors' reward normaliser scales the offline data and the online
//! episodes alike; and a short run on the hopper logs D4RL's normalised score.

use fowm_agent::learner::losses;
use fowm_agent::replay::{Buffers, Layout, ReplayBuffer, StoredEpisode};
use fowm_agent::rewards::RewardTransform;
use fowm_agent::{train, Config, Method, TrainOptions};
use fowm_data::collect::{collect, CollectPlan, Target};
use fowm_data::source::EnvSource;
use fowm_data::{Dataset, Episode};
use fowm_envs::d4rl::{hopper, normalized_score, HopperEnv};
use fowm_envs::{Env, EnvOptions, ObsMode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// One hopper episode under `policy` (given the observation), as fowm-data records it.
fn run_episode(
    env: &mut HopperEnv,
    seed: u64,
    mut policy: impl FnMut(&[f32]) -> Vec<f32>,
) -> Episode {
    let first = env.reset(Some(seed)).unwrap().obs;
    let mut episode = Episode::start(&first).unwrap();
    let mut obs = first;
    loop {
        let action = policy(obs.get("state").unwrap().as_f32().unwrap());
        let step = env.step(&action).unwrap();
        episode.push(&action, &step).unwrap();
        if step.terminated || step.truncated {
            return episode;
        }
        obs = step.obs;
    }
}

fn layout() -> Layout {
    Layout { state_dim: hopper::OBS_DIM, rgb_shape: None, action_dim: hopper::ACTION_DIM }
}

#[test]
fn a_fall_ends_bootstrapping_and_the_time_limit_does_not() {
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let fallen =
        run_episode(&mut env, 0, |_| (0..3).map(|_| rng.random_range(-1.0..=1.0)).collect());
    // Holding the joints at zero stands until the time limit.
    let standing = run_episode(&mut env, 1, |s| {
        (0..3).map(|j| (-2.0 * s[2 + j] - 0.2 * s[8 + j]).clamp(-1.0, 1.0)).collect()
    });
    assert!(fallen.len() < 200 && standing.len() == hopper::EPISODE_STEPS as usize);
    let (fallen, standing) =
        (StoredEpisode::from_episode(&fallen), StoredEpisode::from_episode(&standing));
    let last = fallen.len() - 1;
    assert_eq!(fallen.terminated[last], 1.0, "the fall is terminal");
    assert!(fallen.terminated[..last].iter().all(|&t| t == 0.0));
    assert!(standing.terminated.iter().all(|&t| t == 0.0), "the time limit is not terminal");

    let (fallen_len, standing_len) = (fallen.len(), standing.len());
    let mut buffer = ReplayBuffer::new(layout(), 5, 0.6, None);
    buffer.push(fallen).unwrap();
    buffer.push(standing).unwrap();
    // The windows that start at each episode's last step.
    let sample = buffer.gather(&[fallen_len - 1, fallen_len + standing_len - 1], 0.4).unwrap();
    assert_eq!(sample.terminated[0], vec![1.0, 0.0]);
    assert_eq!(sample.done[0], vec![1.0, 1.0]);
    // r + γ (1 − terminated) V′: the fall's target is its reward alone, the time limit's bootstraps.
    let rewards = Tensor::from_slice(&sample.rewards[0]);
    let terminated = Tensor::from_slice(&sample.terminated[0]);
    let target =
        losses::td_target(&rewards, &terminated, &Tensor::from_slice(&[10.0f32, 10.0]), 0.99);
    let target = Vec::<f32>::try_from(target).unwrap();
    assert!((target[0] - sample.rewards[0][0]).abs() < 1e-6, "{target:?}");
    assert!((target[1] - (sample.rewards[0][1] + 9.9)).abs() < 1e-4, "{target:?}");
}

fn random_hopper_dataset(dir: &Path, episodes: usize) -> Dataset {
    random_dataset("d4rl/hopper", dir, Target::Episodes(episodes))
}

/// A dataset of uniform random actions on `task`.
fn random_dataset(task: &str, dir: &Path, target: Target) -> Dataset {
    let plan = CollectPlan {
        task: task.into(),
        options: EnvOptions { obs: ObsMode::State, action_repeat: 1, ..Default::default() },
        policy: "random".into(),
        seed: 0,
        target,
        envs: 1,
        source: EnvSource::InProcess,
        command: "test".into(),
    };
    collect(&plan, dir, false, None, |_| {}).unwrap();
    Dataset::open(dir).unwrap()
}

#[test]
fn rewards_are_scaled_so_that_the_datasets_returns_span_the_range() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = random_hopper_dataset(&dir.path().join("data"), 12);
    let returns: Vec<f64> = dataset.episodes().map(|e| e.episode_return()).collect();
    let spread = returns.iter().copied().fold(f64::MIN, f64::max)
        - returns.iter().copied().fold(f64::MAX, f64::min);
    let mut config = Config::resolve("d4rl/hopper", Method::Fowm, None, &[]).unwrap();
    assert_eq!(config.reward_return_range, 1000.0, "the hopper preset's normaliser");
    let transform = RewardTransform::for_run(&config, Some(&dataset)).unwrap();
    assert!((transform.scale - 1000.0 / spread).abs() < 1e-9, "{transform:?}, spread {spread}");
    assert_eq!(transform.shift, 0.0);

    let offline = ReplayBuffer::from_dataset(&dataset, layout(), 5, 0.6).unwrap();
    let mut buffers =
        Buffers::new(Some(offline), layout(), 5, 0.6, 10_000, true).with_rewards(transform);
    let first = dataset.episodes().next().unwrap();
    let stored = buffers.offline.as_ref().unwrap().gather(&[0], 0.4).unwrap();
    let expected = first.rewards()[0] as f64 * transform.scale;
    assert!(
        (stored.rewards[0][0] as f64 - expected).abs() < 1e-3,
        "{} vs {expected}",
        stored.rewards[0][0]
    );
    // An online episode is stored scaled alike.
    let mut env = HopperEnv::new(ObsMode::State).unwrap();
    let online = run_episode(&mut env, 5, |_| vec![0.0; 3]);
    let raw = online.rewards[0] as f64;
    buffers.push_online(StoredEpisode::from_episode(&online)).unwrap();
    let stored = buffers.online.gather(&[0], 0.4).unwrap();
    assert!((stored.rewards[0][0] as f64 - raw * transform.scale).abs() < 1e-3);

    // AntMaze's r − 1, and no dataset: unscaled.
    config.reward_shift = -1.0;
    let shifted = RewardTransform::for_run(&config, None).unwrap();
    assert_eq!(shifted, RewardTransform { scale: 1.0, shift: -1.0 });
    let mut rewards = [0.0f32, 1.0];
    shifted.apply(&mut rewards);
    assert_eq!(rewards, [-1.0, 0.0]);
}

/// A short FOWM run on `task` with tiny networks from the dataset `data`, into `out`; `extra` are
/// `--set`s applied last.
fn short_run(task: &str, data: PathBuf, out: PathBuf, extra: &[&str]) -> fowm_agent::Summary {
    let mut sets: Vec<String> = [
        "offline_steps=40",
        "train_steps=60",
        "eval_freq=60",
        "offline_eval_freq=40",
        "mlp_dim=32",
        "enc_dim=32",
        "latent_dim=16",
        "batch_size=16",
        "num_samples=16",
        "num_elites=4",
    ]
    .map(String::from)
    .into();
    sets.extend(extra.iter().map(|set| set.to_string()));
    let config = Config::resolve(task, Method::Fowm, None, &sets).unwrap();
    let options = TrainOptions::new(task, Method::Fowm, Some(data), out, config);
    train(&options).unwrap()
}

#[test]
fn a_short_hopper_run_logs_the_normalised_score() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    random_hopper_dataset(&data, 30);
    let out = dir.path().join("run");
    let summary = short_run("d4rl/hopper", data, out.clone(), &["eval_episodes=2"]);
    assert!(summary.evaluations.len() >= 3, "{:?}", summary.evaluations.len());
    let mut reader = csv::Reader::from_path(out.join("eval.csv")).unwrap();
    let header: Vec<String> = reader.headers().unwrap().iter().map(String::from).collect();
    assert_eq!(header.last().map(String::as_str), Some("normalized_score"), "{header:?}");
    for row in reader.records() {
        let row = row.unwrap();
        let (reward, score): (f64, f64) = (row[3].parse().unwrap(), row[5].parse().unwrap());
        let expected = normalized_score("d4rl/hopper", reward).unwrap();
        assert!((score - expected).abs() < 1e-6, "{score} vs {expected}");
    }
    for (_, evaluation) in &summary.evaluations {
        assert!(summary.score(evaluation).is_some());
    }
}

#[test]
fn a_short_antmaze_run_stores_rewards_shifted_and_scores_its_successes() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let dataset = random_dataset("d4rl/antmaze-medium", &data, Target::Steps(1200));
    let config = Config::resolve("d4rl/antmaze-medium", Method::Fowm, None, &[]).unwrap();
    let transform = RewardTransform::for_run(&config, Some(&dataset)).unwrap();
    assert_eq!(transform, RewardTransform { scale: 1.0, shift: -1.0 }, "the mazes' r − 1");
    // A random ant never reaches the goal: every stored reward is 0 − 1.
    let layout = Layout { state_dim: 29, rgb_shape: None, action_dim: 8 };
    let buffers = Buffers::for_run(Some(&dataset), layout, &config).unwrap();
    let stored = buffers.offline.as_ref().unwrap().gather(&[0, 500, 999], 0.4).unwrap();
    assert!(dataset.episodes().all(|e| e.rewards().iter().all(|&r| r == 0.0)));
    assert_eq!(stored.rewards[0], vec![-1.0; 3]);
    let out = dir.path().join("run");
    // Offline only, one-iteration plans: an ant's episode is 1000 planned steps, an evaluation one
    // episode (before the updates and after them).
    let quick = ["eval_episodes=1", "train_steps=0", "iterations=1"];
    let summary = short_run("d4rl/antmaze-medium", data, out.clone(), &quick);
    assert_eq!(summary.evaluations.len(), 2);
    let text = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert!(text.lines().next().unwrap().ends_with(",normalized_score"), "{text}");
    for (_, evaluation) in &summary.evaluations {
        // A return is 0 or 1 (reaching the goal ends the episode): the score is the success rate.
        assert_eq!(summary.score(evaluation), Some(100.0 * evaluation.success_rate));
    }
}
