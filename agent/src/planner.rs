//! The planner: MPPI over action sequences in the world model's latent space (TD-MPC's), with a
//! share of the population following the policy prior, elites, temperature-weighted refits,
//! momentum, a warm start from the previous plan (or, with `prior_std`, a start at π's own
//! sequence), and std bounds. The return of a sequence is
//! Σ_t γ^t (R_t − λ u_t) + γ^H (Q(z_H, π(z_H)) − λ u_H) with u the Q-ensemble's std; λ = 0 is
//! TD-MPC's planner.

use crate::fused_step::FusedStep;
use crate::model::{ensemble_std, min_of_two, HeadPairs, LatentModel, ObsBatch, RecordedPairs};
use fowm_lab::config::{Config, Schedules};
use rand::Rng;
use std::collections::VecDeque;
use tch::{Device, Kind, Tensor};

/// Where the planner's random draws come from: any [`Rng`] (its normal noise from libtorch's
/// generator, its head pairs and final elite from the rng), or the draws another implementation
/// made, replayed in order ([`RecordedDraws`], in parity tests).
pub trait PlanDraws: HeadPairs {
    /// Standard normal float32 draws of `shape`.
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor;
    /// An index drawn with probability ∝ `weights` (the elite the plan returns).
    fn choose(&mut self, weights: &[f32]) -> usize;
}

impl<R: Rng> PlanDraws for R {
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor {
        Tensor::randn(shape, (Kind::Float, device))
    }

    fn choose(&mut self, weights: &[f32]) -> usize {
        let mut u = self.random::<f32>() * weights.iter().sum::<f32>();
        let chosen = weights.iter().position(|&p| {
            u -= p;
            u <= 0.0
        });
        chosen.unwrap_or(weights.len() - 1)
    }
}

/// Draws another implementation made (head pairs, normal noise, elite choices), each kind
/// replayed in its order; a normal draw of another shape than the one recorded panics.
#[derive(Default)]
pub struct RecordedDraws {
    pub pairs: RecordedPairs,
    pub normals: VecDeque<Tensor>,
    pub choices: VecDeque<usize>,
}

impl From<RecordedPairs> for RecordedDraws {
    fn from(pairs: RecordedPairs) -> Self {
        Self { pairs, ..Self::default() }
    }
}

impl RecordedDraws {
    /// Whether every recorded draw was used.
    pub fn is_used_up(&self) -> bool {
        self.pairs.0.is_empty() && self.normals.is_empty() && self.choices.is_empty()
    }
}

impl HeadPairs for RecordedDraws {
    fn next_pair(&mut self, heads: i64) -> [i64; 2] {
        self.pairs.next_pair(heads)
    }
}

impl PlanDraws for RecordedDraws {
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor {
        let draw = self.normals.pop_front().expect("a recorded normal draw for every one made");
        assert_eq!(draw.size(), shape, "the recorded normal draw's shape");
        draw.to_kind(Kind::Float).to_device(device)
    }

    fn choose(&mut self, weights: &[f32]) -> usize {
        let chosen = self.choices.pop_front().expect("a recorded choice for every one made");
        assert!(chosen < weights.len(), "recorded choice {chosen} of {} weights", weights.len());
        chosen
    }
}

/// What one planner iteration computes.
pub struct Refit {
    /// [H, A]
    pub mean: Tensor,
    /// [H, A]
    pub std: Tensor,
    /// [H, elites, A]
    pub elites: Tensor,
    /// [elites]
    pub elite_index: Tensor,
    /// [elites, 1]
    pub score: Tensor,
}

/// Diagnostics of one plan, from its last iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlanStats {
    /// The share of the final elites that were π's samples.
    pub policy_elite_share: f64,
    /// The final elites' mean uncertainty penalty λ (Σ_t γ^t u_t + γ^H u_H).
    pub penalty: f64,
    /// The final elites' mean |penalised return|.
    pub abs_value: f64,
    /// The model's reward R(z₀, a) for the action returned.
    pub predicted_reward: f64,
}

/// A model's fused steps for one plan: d, R (and the Q heads when the planner penalises
/// uncertainty) along the horizon, the Q heads at its end; `None`: composed ops.
struct FusedSteps {
    step: Option<FusedStep>,
    terminal: Option<FusedStep>,
}

/// Planner settings (from the config) and its warm-start memory.
pub struct Planner {
    pub horizon: i64,
    pub iterations: usize,
    pub num_samples: i64,
    pub policy_samples: i64,
    pub num_elites: i64,
    pub temperature: f64,
    pub momentum: f64,
    /// The std of π's exploration noise.
    pub min_std: f64,
    /// The lower bound of the refit std (`std_schedule` at the current step).
    pub std_floor: f64,
    pub max_std: f64,
    /// Positive: each plan's CEM starts at π's mean sequence with this std (0: the original's
    /// start, the previous plan with std `max_std`).
    pub prior_std: f64,
    pub discount: f64,
    /// λ: the uncertainty coefficient.
    pub uncertainty_cost: f64,
    previous_mean: Option<Tensor>,
    /// The last plan's final elites (indices into its population), for comparisons.
    pub last_elites: Option<Tensor>,
    /// What the last plan saw (none before the first plan, or with no iterations).
    pub last_stats: Option<PlanStats>,
    schedules: Schedules,
}

impl Planner {
    pub fn new(config: &Config, uncertainty_cost: f64) -> Self {
        Self {
            horizon: config.horizon as i64,
            iterations: config.iterations,
            num_samples: config.num_samples as i64,
            policy_samples: config.policy_samples() as i64,
            num_elites: config.num_elites as i64,
            temperature: config.temperature,
            momentum: config.momentum,
            min_std: config.min_std,
            std_floor: config.schedules().std_at(0),
            max_std: config.max_std,
            prior_std: config.prior_std,
            discount: config.discount,
            uncertainty_cost,
            previous_mean: None,
            last_elites: None,
            last_stats: None,
            schedules: config.schedules(),
        }
    }

    /// Follows the config's schedules to `step` (updates so far): the std floor and the horizon.
    pub fn at_step(&mut self, step: usize) {
        self.std_floor = self.schedules.std_at(step);
        self.horizon = self.schedules.horizon_at(step) as i64;
    }

    /// The last plan's final CEM mean [H, A], the next plan's warm start.
    pub fn previous_mean(&self) -> Option<&Tensor> {
        self.previous_mean.as_ref()
    }

    /// Forgets the previous plan (call at the start of an episode).
    pub fn reset(&mut self) {
        self.previous_mean = None;
    }

    /// π's action with exploration noise of std `std` as the original's `TOLD.pi(z, std)`: the
    /// noise clipped to ±0.3, the action to ±(1 − 10⁻⁶) (a truncated normal); no noise at 0.
    fn noisy_pi(
        model: &impl LatentModel,
        z: &Tensor,
        std: f64,
        draws: &mut impl PlanDraws,
    ) -> Tensor {
        let a = model.pi(z).to_kind(Kind::Float);
        if std <= 0.0 {
            return a;
        }
        let eps = 1e-6;
        let noise = draws.normal(&a.size(), a.device());
        (&a + (noise * std).clamp(-0.3, 0.3)).clamp(-1.0 + eps, 1.0 - eps)
    }

    /// The penalised return of each action sequence `actions` [H, N, A] from latents `z` [N, L].
    pub fn estimate_value(
        &self,
        model: &impl LatentModel,
        z: &Tensor,
        actions: &Tensor,
        draws: &mut impl PlanDraws,
    ) -> Tensor {
        self.penalised_value(model, &self.fused_steps(model), z, actions, draws).0
    }

    /// The model's fused steps for this planner (see [`FusedSteps`]).
    fn fused_steps(&self, model: &impl LatentModel) -> FusedSteps {
        FusedSteps {
            step: model.fused_step(true, self.uncertainty_cost > 0.0),
            terminal: model.fused_step(false, true),
        }
    }

    /// Each sequence's penalised return (as [`Planner::estimate_value`]) and its uncertainty
    /// penalty λ (Σ_t γ^t u_t + γ^H u_H), both [N, 1] float32, with the model's fused steps
    /// prepared.
    fn penalised_value(
        &self,
        model: &impl LatentModel,
        fused: &FusedSteps,
        z: &Tensor,
        actions: &Tensor,
        draws: &mut impl PlanDraws,
    ) -> (Tensor, Tensor) {
        let mut z = z.shallow_clone();
        let penalised = self.uncertainty_cost > 0.0;
        // Returns accumulate in float32 whatever precision the model computes in.
        let float = |t: Tensor| t.to_kind(Kind::Float);
        let mut value = Tensor::zeros([z.size()[0], 1], (Kind::Float, z.device()));
        let mut penalty = Tensor::zeros([z.size()[0], 1], (Kind::Float, z.device()));
        let mut discount = 1.0;
        for t in 0..self.horizon {
            let a = actions.get(t);
            let (next, reward, qs) = match &fused.step {
                Some(step) => {
                    let out = step.run(&z, &a);
                    (out.next.expect("d"), out.reward.expect("R"), out.qs)
                }
                None => {
                    let (next, reward) = model.next(&z, &a);
                    (next, reward, penalised.then(|| model.q_all(&z, &a)))
                }
            };
            value += float(reward) * discount;
            if let Some(qs) = qs {
                let cost = float(ensemble_std(&qs)) * (self.uncertainty_cost * discount);
                value -= &cost;
                penalty += cost;
            }
            z = next;
            discount *= self.discount;
        }
        let a = Self::noisy_pi(model, &z, self.min_std, draws);
        let qs = match &fused.terminal {
            Some(terminal) => terminal.run(&z, &a).qs.expect("the Q heads"),
            None => model.q_all(&z, &a),
        };
        let qs = float(qs);
        let cost = ensemble_std(&qs) * self.uncertainty_cost;
        let terminal = min_of_two(&qs, draws) - &cost;
        (value + terminal * discount, penalty + cost * discount)
    }

    /// One iteration's refit from the sampled `actions` [H, N, A] and their `value` [N, 1]: the
    /// elites, their softmax scores (temperature), and the new mean (with momentum from `mean`)
    /// and std (clamped to [std_floor, max_std]), as in the original's `TDMPC.plan`.
    pub fn refit(&self, actions: &Tensor, value: &Tensor, mean: &Tensor) -> Refit {
        let (elite_value, elite_index) = value.squeeze_dim(1).topk(self.num_elites, 0, true, true);
        let elites = actions.index_select(1, &elite_index);
        let best = elite_value.max();
        let score = ((elite_value - best) * self.temperature).exp().unsqueeze(1);
        let score = &score / score.sum(Kind::Float);
        let weights = score.unsqueeze(0);
        let total = score.sum(Kind::Float) + 1e-9;
        let new_mean = (&weights * &elites).sum_dim_intlist(1, false, Kind::Float) / &total;
        let new_std = ((&weights * (&elites - new_mean.unsqueeze(1)).square()).sum_dim_intlist(
            1,
            false,
            Kind::Float,
        ) / &total)
            .sqrt()
            .clamp(self.std_floor, self.max_std);
        let mean = mean * self.momentum + new_mean * (1.0 - self.momentum);
        Refit { mean, std: new_std, elites, elite_index, score }
    }

    /// Plans from one observation and returns the action: the mean of the chosen elite in
    /// evaluation, plus exploration noise of the elites' std otherwise. Its random draws come
    /// from `draws` (an [`Rng`], in production).
    pub fn plan(
        &mut self,
        model: &impl LatentModel,
        obs: &ObsBatch,
        explore: bool,
        draws: &mut impl PlanDraws,
    ) -> Vec<f32> {
        tch::no_grad(|| self.plan_inner(model, obs, explore, draws))
    }

    /// The CEM's starting mean [H, A]: the previous plan shifted by one step (the horizon may
    /// have grown since), zero where there is none.
    fn warm_start(&self, h: i64, a_dim: i64, device: tch::Device) -> Tensor {
        let mean = Tensor::zeros([h, a_dim], (Kind::Float, device));
        if let Some(previous) = &self.previous_mean {
            let kept = (h - 1).min(previous.size()[0] - 1);
            mean.narrow(0, 0, kept).copy_(&previous.narrow(0, 1, kept));
        }
        mean
    }

    /// π's actions [H, B, A] (exploration noise of std `std`) along the model's rollout from
    /// the latents `z` [B, L].
    fn policy_rollout(
        model: &impl LatentModel,
        z: &Tensor,
        h: i64,
        std: f64,
        draws: &mut impl PlanDraws,
    ) -> Tensor {
        let mut z = z.shallow_clone();
        let steps: Vec<Tensor> = (0..h)
            .map(|_| {
                let a = Self::noisy_pi(model, &z, std, draws);
                z = model.next(&z, &a).0;
                a
            })
            .collect();
        Tensor::stack(&steps, 0)
    }

    fn plan_inner(
        &mut self,
        model: &impl LatentModel,
        obs: &ObsBatch,
        explore: bool,
        draws: &mut impl PlanDraws,
    ) -> Vec<f32> {
        let (h, n, p, a_dim) =
            (self.horizon, self.num_samples, self.policy_samples, model.action_dim());
        let z0 = model.encode(obs);
        let device = z0.device();
        let policy_actions = (p > 0)
            .then(|| Self::policy_rollout(model, &z0.repeat([p, 1]), h, self.min_std, draws));
        let z = z0.repeat([n + p, 1]);
        let (mut mean, mut std) = if self.prior_std > 0.0 {
            let std = Tensor::full([h, a_dim], self.prior_std, (Kind::Float, device));
            (Self::policy_rollout(model, &z0, h, 0.0, draws).squeeze_dim(1), std)
        } else {
            (
                self.warm_start(h, a_dim, device),
                Tensor::full([h, a_dim], self.max_std, (Kind::Float, device)),
            )
        };
        let mut elites = Tensor::zeros([h, self.num_elites, a_dim], (Kind::Float, device));
        let mut score = Tensor::ones([self.num_elites, 1], (Kind::Float, device));
        let fused = self.fused_steps(model);
        let mut last = None;
        for _ in 0..self.iterations {
            let noise = draws.normal(&[h, n, a_dim], device);
            let mut actions = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1.0, 1.0);
            if let Some(pa) = &policy_actions {
                actions = Tensor::cat(&[actions, pa.shallow_clone()], 1);
            }
            let (value, penalty) = self.penalised_value(model, &fused, &z, &actions, draws);
            let value = value.nan_to_num(0.0, None, None);
            let refit = self.refit(&actions, &value, &mean);
            (mean, std, elites, score) = (refit.mean, refit.std, refit.elites, refit.score);
            last = Some((value, penalty, refit.elite_index.shallow_clone()));
            self.last_elites = Some(refit.elite_index);
        }
        let probabilities: Vec<f32> = Vec::<f32>::try_from(score.squeeze_dim(1)).expect("scores");
        let chosen = draws.choose(&probabilities) as i64;
        self.previous_mean = Some(mean);
        let mut action = elites.get(0).get(chosen);
        if explore {
            action = (&action + std.get(0) * draws.normal(&[a_dim], device)).clamp(-1.0, 1.0);
        }
        self.last_stats = last.map(|(value, penalty, elite_index)| {
            let mean_of = |t: &Tensor| t.index_select(0, &elite_index).mean(Kind::Float);
            let from_policy = elite_index.ge(n).to_kind(Kind::Float).mean(Kind::Float);
            let reward = model.next(&z0, &action.unsqueeze(0)).1;
            PlanStats {
                policy_elite_share: from_policy.double_value(&[]),
                penalty: mean_of(&penalty).double_value(&[]),
                abs_value: mean_of(&value.abs()).double_value(&[]),
                predicted_reward: reward.to_kind(Kind::Float).double_value(&[0, 0]),
            }
        });
        Vec::<f32>::try_from(action.to_device(tch::Device::Cpu)).expect("an action")
    }
}
