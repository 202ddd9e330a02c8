//! How a trained agent acts on one observation: planning with its model (FOWM, TD-MPC) or with
//! its policy (IQL).

use crate::learner::{Learner, Method};
use crate::model::{ObsBatch, Told};
use crate::planner::Planner;
use crate::runtime::bf16_pays_off;
use anyhow::Context;
use fowm_envs::Observation;
use fowm_lab::config::Config;
use rand::Rng;
use tch::{Device, Tensor};

/// Observations of one env step as a batch of one.
pub fn obs_batch(obs: &Observation, device: Device) -> anyhow::Result<ObsBatch> {
    let state = obs
        .get("state")
        .map(|a| Tensor::from_slice(&a.to_f32_vec()).unsqueeze(0).to_device(device));
    let rgb = match obs.get("rgb") {
        Some(a) => {
            let shape: Vec<i64> =
                std::iter::once(1).chain(a.shape().iter().map(|&s| s as i64)).collect();
            Some(
                Tensor::from_slice(a.as_u8().context("rgb observations must be uint8")?)
                    .reshape(shape)
                    .to_device(device),
            )
        }
        None => None,
    };
    Ok(ObsBatch { state, rgb })
}

/// How an agent acts: planning (with the method's λ) or its policy (IQL). With `planner_bf16`,
/// where bfloat16 pays off ([`crate::runtime::bf16_pays_off`]), it plans with a bfloat16 copy of
/// the model, refreshed whenever the model has been updated.
pub struct Actor {
    pub planner: Option<Planner>,
    pub min_std: f64,
    bf16: bool,
    bf16_any_cpu: bool,
    /// The bfloat16 copy and the update count it was taken at.
    planning_copy: Option<(Told, usize)>,
}

impl Actor {
    pub fn new(method: Method, config: &Config) -> Self {
        Self {
            planner: method.plans().then(|| Planner::new(config, method.uncertainty_cost(config))),
            min_std: config.min_std,
            bf16: config.planner_bf16,
            bf16_any_cpu: config.bf16_any_cpu,
            planning_copy: None,
        }
    }

    /// This actor acting with π's mean action alone (tanh π(h(o)), no planning, no noise when
    /// evaluating): what the policy prior has learnt, beside what the planner makes of it.
    pub fn policy_only(mut self) -> Self {
        self.planner = None;
        self.planning_copy = None;
        self
    }

    pub fn reset(&mut self) {
        if let Some(p) = &mut self.planner {
            p.reset();
        }
    }

    /// Brings the bfloat16 planning copy up to the model's updates (with `planner_bf16`; `act`
    /// does it too). Making the copy the first time draws from libtorch's generator (its layers'
    /// initialisation), so callers that seed the generator for what follows refresh first.
    pub fn refresh(&mut self, learner: &Learner) -> anyhow::Result<()> {
        let device = learner.model.vs.device();
        if !self.bf16 || self.planner.is_none() || !bf16_pays_off(device, self.bf16_any_cpu) {
            return Ok(());
        }
        match &mut self.planning_copy {
            Some((_, at)) if *at == learner.updates => {}
            Some((copy, at)) => {
                learner.model.copy_weights_into(copy);
                *at = learner.updates;
            }
            None => {
                self.planning_copy =
                    Some((learner.model.copy_in(tch::Kind::BFloat16)?, learner.updates))
            }
        }
        Ok(())
    }

    pub fn act(
        &mut self,
        learner: &Learner,
        obs: &Observation,
        explore: bool,
        rng: &mut impl Rng,
    ) -> anyhow::Result<Vec<f32>> {
        let batch = obs_batch(obs, learner.model.vs.device())?;
        self.refresh(learner)?;
        if let Some(planner) = &mut self.planner {
            // The schedules (std floor, horizon) follow the updates made so far.
            planner.at_step(learner.updates);
        }
        Ok(match (&mut self.planner, &self.planning_copy) {
            (Some(planner), Some((copy, _))) => planner.plan(copy, &batch, explore, rng),
            (Some(planner), None) => planner.plan(&learner.model, &batch, explore, rng),
            (None, _) => learner.policy_action(&batch, if explore { self.min_std } else { 0.0 }),
        })
    }
}
