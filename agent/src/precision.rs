//! The bfloat16 A/B (`fowm-agent compare-precision`): a trained agent planning with its float32
//! model against the bfloat16 planner copy training uses — the overlap of the final elites and
//! the distance of the chosen actions on fixed observations from the run's dataset (the same
//! seeds for both), and evaluation success over the same episodes.

use crate::actor::Actor;
use crate::checkpoint::load_agent;
use crate::evaluate::{evaluate, Evaluation};
use crate::model::ObsBatch;
use crate::planner::Planner;
use anyhow::Context;
use fowm_data::progress::{Display, Progress};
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
    pub float32: Evaluation,
    pub bfloat16: Evaluation,
    pub episodes: usize,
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

/// Runs the comparison for the agent at `checkpoint` on `states` dataset observations and
/// `episodes` evaluation episodes per precision.
pub fn compare(
    checkpoint: &Path,
    states: usize,
    episodes: usize,
    maker: &EnvMaker,
) -> anyhow::Result<PrecisionReport> {
    let (info, config, learner) = load_agent(checkpoint, Device::Cpu)?;
    anyhow::ensure!(learner.method.plans(), "--method {} does not plan", learner.method);
    let dataset_path =
        info.dataset.as_ref().context("the run has no dataset to take states from")?;
    let observations = fixed_observations(&Dataset::open(dataset_path)?, states)?;
    let copy = learner.model.copy_in(Kind::BFloat16)?;
    let mut planner = Planner::new(&config, learner.method.uncertainty_cost(&config));
    let (mut overlap, mut distances) = (0.0, Vec::new());
    let mut progress = Progress::new(Display::Auto, "states", observations.len() as u64, "states");
    for (i, obs) in observations.iter().enumerate() {
        let mut plan = |bf16: bool| {
            tch::manual_seed(i as i64);
            let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
            planner.reset();
            let action = match bf16 {
                true => planner.plan(&copy, obs, false, &mut rng),
                false => planner.plan(&learner.model, obs, false, &mut rng),
            };
            let elites =
                Vec::<i64>::try_from(planner.last_elites.as_ref().expect("elites")).unwrap();
            (action, elites)
        };
        let ((a32, e32), (a16, e16)) = (plan(false), plan(true));
        overlap += e16.iter().filter(|e| e32.contains(e)).count() as f64 / e32.len() as f64;
        distances
            .push(a32.iter().zip(&a16).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt());
        progress.set(i as u64 + 1);
    }
    progress.finish();
    let evaluation = |bf16: bool| -> anyhow::Result<Evaluation> {
        let mut env = maker.make(&info.task, &info.env_options(&config))?;
        let config = crate::Config { planner_bf16: bf16, ..config.clone() };
        let mut actor = Actor::new(learner.method, &config);
        let mut rng = ChaCha8Rng::seed_from_u64(info.seed);
        tch::manual_seed(info.seed as i64);
        evaluate(env.as_mut(), &learner, &mut actor, episodes, Display::Auto, &mut rng)
    };
    let n = observations.len().max(1) as f64;
    Ok(PrecisionReport {
        states: observations.len(),
        elite_overlap: overlap / n,
        action_distance: (
            distances.iter().sum::<f64>() / n,
            distances.iter().copied().fold(0.0, f64::max),
        ),
        float32: evaluation(false)?,
        bfloat16: evaluation(true)?,
        episodes,
    })
}
