//! The end-to-end learning test: FOWM on state-based xarm/reach, from a noisy scripted dataset
//! (about half successful), reaches ≥ 80 % success after a short offline phase and online phase,
//! at reduced network and planner sizes so that it runs in CI on 2 CPU cores.

use fowm_agent::{train, Config, Method, Phase, TrainOptions};
use fowm_data::collect::{collect, CollectPlan, Target};
use fowm_data::source::EnvSource;
use fowm_envs::{EnvOptions, ObsMode};

/// The small settings the test (and `make run`) use.
pub const SMALL: &[&str] = &[
    "mlp_dim=128",
    "batch_size=64",
    "num_samples=64",
    "num_elites=8",
    "iterations=2",
    "eval_episodes=20",
];

#[test]
fn fowm_learns_reach_from_a_noisy_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let plan = CollectPlan {
        task: "xarm/reach".into(),
        options: EnvOptions { obs: ObsMode::State, action_repeat: 2, ..Default::default() },
        policy: "scripted:noise=mixed".into(),
        seed: 0,
        target: Target::Episodes(100),
        envs: 2,
        source: EnvSource::InProcess,
        command: "test".into(),
    };
    let manifest = collect(&plan, &data, false, None, |_| {}).unwrap();
    let rate = manifest.success_rate.unwrap();
    assert!((0.3..=0.8).contains(&rate), "the dataset is of mixed quality: {rate}");

    let mut sets: Vec<String> = SMALL.iter().map(|s| s.to_string()).collect();
    sets.extend(["offline_steps=300", "train_steps=100", "eval_freq=300"].map(String::from));
    let config = Config::resolve("xarm/reach", Method::Fowm, None, &sets).unwrap();
    let out = dir.path().join("run");
    let options =
        TrainOptions::new("xarm/reach", Method::Fowm, Some(data.clone()), out.clone(), config);
    let summary = train(&options).unwrap();
    let phases: Vec<(usize, Phase)> =
        summary.evaluations.iter().map(|(at, _)| (at.step, at.phase)).collect();
    assert_eq!(phases, [(0, Phase::Offline), (300, Phase::Offline), (400, Phase::Online)]);
    let last = &summary.evaluations.last().unwrap().1;
    assert!(
        last.success_rate >= 0.8,
        "success after offline + online training: {:.2}",
        last.success_rate
    );
    for file in [
        "config.toml",
        "run.toml",
        "metrics.csv",
        "eval.csv",
        "eval_episodes.csv",
        "checkpoint.safetensors",
        "curve.png",
    ] {
        assert!(out.join(file).exists(), "{file} missing");
    }
    // The states were standardised by the dataset's per-feature mean, kept in the checkpoint.
    let (_, _, learner) =
        fowm_agent::load_agent(&out.join("checkpoint.safetensors"), tch::Device::Cpu).unwrap();
    let norm = learner.model.state_norm().expect("a state standardisation from the dataset");
    let dataset = fowm_data::Dataset::open(&data).unwrap();
    let (mut sum, mut rows) = (vec![0.0f64; 0], 0usize);
    for episode in dataset.episodes() {
        let fowm_data::ObsSlice::F32(states) = episode.obs("state", fowm_proto::DType::Float32)
        else {
            panic!("float32 states")
        };
        let dim = states.len() / (episode.len() + 1);
        sum.resize(dim, 0.0);
        for row in states.chunks(dim) {
            rows += 1;
            row.iter().zip(&mut sum).for_each(|(x, s)| *s += *x as f64);
        }
    }
    let mean = Vec::<f32>::try_from(&norm.mean).unwrap();
    assert_eq!(mean.len(), sum.len());
    for (m, s) in mean.iter().zip(&sum) {
        assert!((*m as f64 - s / rows as f64).abs() < 1e-4, "{m} vs {}", s / rows as f64);
    }
    assert!(learner.target.state_norm().is_some(), "the target standardises too");
    let eval = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert!(eval.starts_with("step,env_step,phase,episode_reward,episode_success\n"), "{eval}");
    let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let online_rows = metrics.lines().filter(|l| l.contains(",online,")).count();
    assert_eq!(online_rows, 4, "one row per online episode (100 steps = 4 × 25)");
}
