//! The bfloat16 A/B (`fowm-agent compare-precision`): a trained agent planning with its float32
//! model (autocast off) against the bfloat16 planner copy training uses — the overlap of the final
//! elites and the distance of the chosen actions on fixed observations from the run's dataset (the
//! same seeds for both), and evaluation success over the same episodes; then updates with bfloat16
//! autocast against float32 ones from the same checkpoint and batches, measured against the spread
//! that another batch order alone gives.

use crate::actor::Actor;
use crate::checkpoint::load_agent;
use crate::evaluate::{distance, evaluate, EvalPlan, Evaluation};
use crate::model::ObsBatch;
use crate::planner::Planner;
use crate::replay::{Buffers, Layout};
use anyhow::Context;
use fowm_common::progress::{Display, Progress};
use fowm_data::source::EnvMaker;
use fowm_data::{Dataset, ObsSlice};
use fowm_envs::DType;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// What the comparison measured.
#[derive(Debug)]
pub struct PrecisionReport {
    pub states: usize,
    /// Mean share of the final elites both precisions chose.
    pub elite_overlap: f64,
    /// Mean and largest Euclidean distance of the chosen actions.
    pub action_distance: (f64, f64),
    /// The same two figures for float32 against float32 with other seeds: planning's own noise.
    pub seed_elite_overlap: f64,
    pub seed_action_distance: f64,
    pub float32: Evaluation,
    pub bfloat16: Evaluation,
    pub episodes: usize,
    pub updates: UpdateDrift,
}

/// Where `count` updates from the checkpoint take the weights: ‖w_bf16 − w_fp32‖ (bfloat16
/// autocast against float32, same batches) and ‖w_fp32 − w'_fp32‖ (float32 with another batch
/// order), each relative to ‖w_fp32 − w_0‖, the distance the float32 updates moved.
#[derive(Debug)]
pub struct UpdateDrift {
    pub count: usize,
    /// None where the CPU has no AMX-BF16 (autocast is off there anyway).
    pub bfloat16_vs_float32: Option<f64>,
    pub other_batches_vs_float32: f64,
}

/// Observations spread evenly over `dataset` (every `total / count`-th step), each as a batch of
/// one; each episode's observations are read once.
fn fixed_observations(dataset: &Dataset, count: usize) -> anyhow::Result<Vec<ObsBatch>> {
    let m = &dataset.manifest;
    let total: usize = dataset.episodes().map(|e| e.len()).sum();
    anyhow::ensure!(total > 0, "the run's dataset holds no steps");
    let stride = (total / count.max(1)).max(1);
    let row = |slice: &ObsSlice, key: &str, t: usize| -> Option<Tensor> {
        let spec = m.observations.get(key)?;
        let len = spec.row_len();
        let shape: Vec<i64> =
            std::iter::once(1).chain(spec.shape.iter().map(|&d| d as i64)).collect();
        Some(match slice {
            ObsSlice::F32(v) => Tensor::from_slice(&v[t * len..(t + 1) * len]).reshape(&shape),
            ObsSlice::U8(v) => Tensor::from_slice(&v[t * len..(t + 1) * len]).reshape(&shape),
        })
    };
    let (mut picked, mut index) = (Vec::with_capacity(count), 0);
    for episode in dataset.episodes() {
        let (state, rgb) = (episode.obs("state", DType::Float32), episode.obs("rgb", DType::Uint8));
        for t in 0..episode.len() {
            if index % stride == 0 && picked.len() < count {
                picked.push(ObsBatch { state: row(&state, "state", t), rgb: row(&rgb, "rgb", t) });
            }
            index += 1;
        }
    }
    Ok(picked)
}

/// Runs the comparison for the agent at `checkpoint` on `states` dataset observations,
/// `episodes` evaluation episodes per precision and `updates` updates per precision.
pub fn compare(
    checkpoint: &Path,
    states: usize,
    episodes: usize,
    updates: usize,
    maker: &EnvMaker,
) -> anyhow::Result<PrecisionReport> {
    let (info, config, mut learner) = load_agent(checkpoint, Device::Cpu)?;
    anyhow::ensure!(learner.method.plans(), "--method {} does not plan", learner.method);
    learner.model.set_autocast(false);
    let dataset_path =
        info.dataset.as_ref().context("the run has no dataset to take states from")?;
    let observations = fixed_observations(&Dataset::open(dataset_path)?, states)?;
    let copy = learner.model.copy_in(Kind::BFloat16)?;
    let mut planner = Planner::new(&config, learner.method.uncertainty_cost(&config));
    let (mut overlap, mut distances) = (0.0, Vec::new());
    let (mut seed_overlap, mut seed_distances) = (0.0, Vec::new());
    let shared =
        |a: &[i64], b: &[i64]| b.iter().filter(|e| a.contains(e)).count() as f64 / a.len() as f64;
    let mut progress = Progress::new(Display::Auto, "states", observations.len() as u64, "states");
    for (i, obs) in observations.iter().enumerate() {
        let mut plan = |bf16: bool, seed: u64| {
            tch::manual_seed(seed as i64);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            planner.reset();
            let action = match bf16 {
                true => planner.plan(&copy, obs, false, &mut rng),
                false => planner.plan(&learner.model, obs, false, &mut rng),
            };
            let elites =
                Vec::<i64>::try_from(planner.last_elites.as_ref().expect("elites")).unwrap();
            (action, elites)
        };
        let seed = i as u64;
        let ((a32, e32), (a16, e16)) = (plan(false, seed), plan(true, seed));
        let (other, other_elites) = plan(false, seed + 1_000_000);
        overlap += shared(&e32, &e16);
        seed_overlap += shared(&e32, &other_elites);
        distances.push(distance(&a32, &a16));
        seed_distances.push(distance(&a32, &other));
        progress.set(i as u64 + 1);
    }
    progress.finish();
    let evaluation = |bf16: bool| -> anyhow::Result<Evaluation> {
        let mut env = maker.make(&info.task, &info.env_options(&config))?;
        let config = crate::Config {
            planner_bf16: bf16,
            update_bf16: false,
            bf16_any_cpu: true,
            ..config.clone()
        };
        let mut actor = Actor::new(learner.method, &config);
        evaluate(env.as_mut(), &learner, &mut actor, &EvalPlan::episodes(episodes, Display::Auto))
    };
    let n = observations.len().max(1) as f64;
    Ok(PrecisionReport {
        states: observations.len(),
        elite_overlap: overlap / n,
        action_distance: (
            distances.iter().sum::<f64>() / n,
            distances.iter().copied().fold(0.0, f64::max),
        ),
        seed_elite_overlap: seed_overlap / n,
        seed_action_distance: seed_distances.iter().sum::<f64>() / n,
        float32: evaluation(false)?,
        bfloat16: evaluation(true)?,
        episodes,
        updates: update_drift(checkpoint, updates)?,
    })
}

/// The flattened weights of the model and π after `count` updates from `checkpoint` on batches of
/// its run's dataset drawn with `batch_seed`, with bfloat16 autocast or without.
fn weights_after_updates(
    checkpoint: &Path,
    count: usize,
    autocast: bool,
    batch_seed: u64,
) -> anyhow::Result<(Tensor, Tensor)> {
    let (info, config, mut learner) = load_agent(checkpoint, Device::Cpu)?;
    learner.model.set_autocast(autocast);
    let flat = |learner: &crate::learner::Learner| {
        let (pi, rest) = learner.model.split_variables();
        let all: Vec<Tensor> =
            pi.iter().chain(&rest).map(|(_, t)| t.detach().flatten(0, -1)).collect();
        Tensor::cat(&all, 0)
    };
    let start = flat(&learner);
    let dataset = Dataset::open(info.dataset.as_ref().context("the run has no dataset")?)?;
    let layout = Layout::of_fields(&info.observations, info.action_dim as usize);
    // The dataset alone, sampled without replacement (a buffer as full as its data).
    let offline_only =
        fowm_lab::Config { buffer_size: 1, balanced_sampling: true, ..config.clone() };
    let buffers = Buffers::for_run(Some(&dataset), layout, &offline_only)?;
    let mut rng = ChaCha8Rng::seed_from_u64(batch_seed);
    for k in 0..count {
        tch::manual_seed((batch_seed * 1_000_000 + k as u64) as i64);
        let batch = buffers.sample(
            config.batch_size,
            1.0,
            false,
            config.per_beta,
            Device::Cpu,
            &mut rng,
        )?;
        learner.update(&batch);
    }
    Ok((start, flat(&learner)))
}

/// [`UpdateDrift`] over `count` updates.
fn update_drift(checkpoint: &Path, count: usize) -> anyhow::Result<UpdateDrift> {
    let norm = |t: Tensor| t.norm().double_value(&[]);
    let (start, float32) = weights_after_updates(checkpoint, count, false, 1)?;
    let moved = norm(&float32 - &start).max(f64::MIN_POSITIVE);
    let (_, other) = weights_after_updates(checkpoint, count, false, 2)?;
    let bfloat16 = match crate::runtime::cpu_has_amx_bf16() {
        true => {
            Some(norm(&weights_after_updates(checkpoint, count, true, 1)?.1 - &float32) / moved)
        }
        false => None,
    };
    Ok(UpdateDrift {
        count,
        bfloat16_vs_float32: bfloat16,
        other_batches_vs_float32: norm(&other - &float32) / moved,
    })
}
