//! The learners, each a short composition of shared pieces: the world-model rollout with its
//! consistency, reward and Q losses; FOWM's expectile V and AWR policy; TD-MPC's own Q target and
//! policy loss; and IQL (no world model: encoder, Q ensemble, V and π on single transitions).

use crate::adam::Adam;
use crate::model::{HeadPairs, ObsBatch, ObsSpec, StateNorm, Told};
use crate::replay::{random_shift, Batch};
use fowm_lab::config::Config;
use fowm_lab::run::RunInfo;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Reduction, Tensor};

pub use fowm_lab::Method;

/// The loss pieces, as the paper writes them.
pub mod losses {
    use tch::{Kind, Tensor};

    /// Expectile regression of `diff` = target − prediction: |τ − 1(diff < 0)| · diff².
    pub fn expectile(diff: &Tensor, tau: f64) -> Tensor {
        let weight = (diff.lt(0.0).to_kind(Kind::Float) * -1.0 + tau).abs();
        weight * diff.square()
    }

    /// AWR weights exp(β (Q − V)), clamped at `clamp`.
    pub fn awr_weights(q: &Tensor, v: &Tensor, beta: f64, clamp: f64) -> Tensor {
        ((q - v) * beta).exp().clamp_max(clamp)
    }

    /// The TD target r + γ (1 − terminal) · next_value.
    pub fn td_target(
        reward: &Tensor,
        terminated: &Tensor,
        next_value: &Tensor,
        discount: f64,
    ) -> Tensor {
        reward + (terminated * -1.0 + 1.0) * next_value * discount
    }

    /// The log-likelihood of `eps` = π(z) − a under a unit Gaussian, summed over the last axis
    /// (the original's `h.gaussian_logprob(eps, 0)`): −½ Σ eps² − ½ log(2π) · dim.
    pub fn gaussian_log_prob(eps: &Tensor) -> Tensor {
        let dim = *eps.size().last().expect("a non-scalar") as f64;
        eps.square().sum_dim_intlist(-1, true, Kind::Float) * -0.5
            - 0.5 * (2.0 * std::f64::consts::PI).ln() * dim
    }

    /// ρ^t for t = 0..horizon.
    pub fn temporal_weights(rho: f64, horizon: usize) -> Vec<f64> {
        (0..horizon).map(|t| rho.powi(t as i32)).collect()
    }
}

/// Declares [`UpdateMetrics`] from its list of figures: each becomes a field and a CSV column,
/// and takes part in sums and means, so adding a figure is one line here.
macro_rules! update_metrics {
    ($($(#[$doc:meta])* $name:ident),* $(,)?) => {
        /// Figures of one update (or their mean over several); one metrics.csv column each.
        #[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
        pub struct UpdateMetrics {
            $($(#[$doc])* pub $name: f64,)*
        }

        impl UpdateMetrics {
            /// The figures' names, in column order.
            pub const NAMES: &'static [&'static str] = &[$(stringify!($name)),*];

            fn values_mut(&mut self) -> impl Iterator<Item = &mut f64> {
                [$(&mut self.$name),*].into_iter()
            }

            fn values(&self) -> impl Iterator<Item = f64> {
                [$(self.$name),*].into_iter()
            }
        }
    };
}

update_metrics! {
    consistency_loss,
    reward_loss,
    /// The Q ensemble's TD loss.
    value_loss,
    /// The V (expectile) loss.
    v_loss,
    pi_loss,
    /// The gradient norm before clipping.
    grad_norm,
}

impl UpdateMetrics {
    /// Each figure with its name.
    pub fn named(&self) -> Vec<(&'static str, f64)> {
        Self::NAMES.iter().copied().zip(self.values()).collect()
    }

    /// Adds `other`'s figures to these.
    pub fn add(&mut self, other: &Self) {
        self.values_mut().zip(other.values()).for_each(|(sum, value)| *sum += value);
    }

    /// These figures divided by `n` (a mean of `n` updates; none when `n` is 0).
    pub fn mean_of(mut self, n: usize) -> Self {
        self.values_mut().for_each(|value| *value /= n.max(1) as f64);
        self
    }
}

/// A learner: the online model, its target, two optimisers (π and the rest), the update count.
pub struct Learner {
    pub method: Method,
    pub config: Config,
    pub model: Told,
    pub target: Told,
    pub model_optim: Adam,
    pub pi_optim: Adam,
    pub updates: usize,
    /// Updates with a non-finite loss or gradient: their non-finite steps were not applied.
    pub skipped_updates: u64,
    rng: ChaCha8Rng,
}

fn scalar(t: &Tensor) -> f64 {
    t.double_value(&[])
}

fn mean(t: &Tensor) -> f64 {
    scalar(&t.mean(Kind::Float))
}

/// Per-sample priorities from a [B, 1] tensor of TD errors, capped at 10⁴ as the losses are.
fn new_priorities(priority: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(priority.clamp_max(1e4).squeeze_dim(1).to_kind(Kind::Double))
        .expect("a [B, 1] priority tensor")
}

impl Learner {
    pub fn new(method: Method, config: Config, model: Told, mut target: Told, seed: u64) -> Self {
        model.polyak_into(&mut target, 1.0);
        let (pi, rest) = model.split_variables();
        let model_optim = Adam::new(rest, config.lr);
        let pi_optim = Adam::new(pi, config.policy_lr());
        Self {
            method,
            model,
            target,
            model_optim,
            pi_optim,
            updates: 0,
            skipped_updates: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            config,
        }
    }

    /// A fresh learner (online model and target) for the run `info` describes, seeded with its
    /// seed.
    pub fn for_run(info: &RunInfo, config: &Config, device: tch::Device) -> anyhow::Result<Self> {
        let spec = ObsSpec::from_fields(&info.observations)?;
        tch::manual_seed(info.seed as i64);
        let model = Told::new(&spec, info.action_dim, config, device)?;
        let target = Told::new(&spec, info.action_dim, config, device)?;
        Ok(Self::new(info.method, config.clone(), model, target, info.seed))
    }

    /// Standardises state observations with `norm` in the model and its target.
    pub fn set_state_norm(&mut self, norm: StateNorm) -> anyhow::Result<()> {
        self.target.set_state_norm(Some(norm.clone()))?;
        self.model.set_state_norm(Some(norm))
    }

    /// Whether the world-model update uses FOWM's V target, expectile V and AWR π (FOWM unless
    /// its config turns `expectile_v` off), else TD-MPC's target and policy loss.
    fn expectile_v(&self) -> bool {
        self.method == Method::Fowm && self.config.expectile_v
    }

    /// Augments images (random shift) and returns the batch's observations.
    fn augmented(&mut self, batch: &Batch) -> Vec<ObsBatch> {
        let pad = self.config.shift_pad;
        batch
            .obs
            .iter()
            .map(|o| ObsBatch {
                state: o.state.as_ref().map(|s| s.shallow_clone()),
                rgb: o.rgb.as_ref().map(|r| random_shift(r, pad, &mut self.rng)),
            })
            .collect()
    }

    /// One gradient update on `batch`; returns its figures and the new priority of each sample.
    pub fn update(&mut self, batch: &Batch) -> (UpdateMetrics, Vec<f64>) {
        let mut pairs = ChaCha8Rng::from_rng(&mut self.rng);
        self.update_with(batch, &mut pairs)
    }

    /// As [`Learner::update`], drawing the heads of every min-of-two Q estimate from `pairs`.
    /// As in the original, the target's encoders and Q ensemble move towards the model's at
    /// updates 0, `update_freq`, 2 `update_freq`, ...
    pub fn update_with(
        &mut self,
        batch: &Batch,
        pairs: &mut impl HeadPairs,
    ) -> (UpdateMetrics, Vec<f64>) {
        let obs = self.augmented(batch);
        let (metrics, priorities) = match self.method {
            Method::Iql => self.update_iql(&obs, batch, pairs),
            _ => self.update_world_model(&obs, batch, pairs),
        };
        if self.updates.is_multiple_of(self.config.update_freq) {
            self.model.ema_into(&mut self.target, self.config.tau);
        }
        self.updates += 1;
        if !metrics.values().all(f64::is_finite) {
            // The optimisers kept the parameters; the samples keep their priorities.
            self.skipped_updates += 1;
            return (metrics, Vec::new());
        }
        (metrics, priorities)
    }

    /// The world-model update of the original `TDMPC.update` (FOWM; TD-MPC with its own target
    /// and policy loss): the latent rollout's consistency, reward and Q losses and V's expectile
    /// loss (V trains the model too), each step weighted by ρ^t and masked after an episode ends,
    /// the importance-weighted mean scaled by 1/H for the gradient; then π on the detached
    /// rollout.
    fn update_world_model(
        &mut self,
        obs: &[ObsBatch],
        batch: &Batch,
        pairs: &mut impl HeadPairs,
    ) -> (UpdateMetrics, Vec<f64>) {
        let c = self.config.clone();
        let horizon = c.horizon as i64;
        let fowm = self.expectile_v();
        let b = batch.weights.size()[0];
        let device = batch.weights.device();
        // ρ^t as [H, 1, 1]; tensors of all steps are [H, B, ·], and [H·B, ·] when they go through
        // a network (rows t·B .. (t+1)·B are step t).
        let rho = Tensor::from_slice(&losses::temporal_weights(c.rho, c.horizon))
            .to_kind(Kind::Float)
            .to_device(device)
            .view([horizon, 1, 1]);
        let loss_mask = batch.loss_mask();
        let steps = |t: &Tensor| t.reshape([horizon, b, -1]);
        // Over steps, weighted by ρ^t and masked: [H, B, k] → [B, k].
        let over_steps =
            |t: &Tensor| (t * &rho * &loss_mask).sum_dim_intlist(0, false, Kind::Float);
        let actions = batch.actions.narrow(0, 0, horizon);
        let rewards = batch.rewards.narrow(0, 0, horizon);

        // Targets, without gradients: the target encoder's next latents and the TD targets.
        let (next_latents, td_targets) = tch::no_grad(|| {
            let next_obs = concat_obs(&obs[1..=c.horizon]);
            let latents = steps(&self.target.encode(&next_obs));
            let z_next = self.model.encode(&next_obs);
            let next_value = if fowm {
                self.model.v(&z_next)
            } else {
                let a = self.model.pi(&z_next);
                let a = (&a + a.randn_like() * c.min_std).clamp(-1.0, 1.0);
                self.target.q_min(&z_next, &a, pairs)
            };
            let terminated = batch.terminated.narrow(0, 0, horizon);
            (latents, losses::td_target(&rewards, &terminated, &steps(&next_value), c.discount))
        });

        // The latent rollout: d and R step by step; then Q of every step in one pass.
        let mut z = self.model.encode(&obs[0]);
        let mut latents = vec![z.shallow_clone()];
        let mut predicted_rewards = Vec::with_capacity(c.horizon);
        for t in 0..horizon {
            let (next, reward) = self.model.next(&z, &actions.get(t));
            z = next;
            latents.push(z.shallow_clone());
            predicted_rewards.push(reward);
        }
        let z_rollout = Tensor::cat(&latents[..c.horizon], 0);
        let a_rollout = actions.reshape([horizon * b, -1]);
        let qs = self.model.q_all(&z_rollout, &a_rollout).reshape([c.num_q as i64, horizon, b, 1]);
        let td_error = &qs - &td_targets;
        let consistency = over_steps(
            &Tensor::stack(&latents[1..], 0).mse_loss(&next_latents, Reduction::None).mean_dim(
                -1,
                true,
                Kind::Float,
            ),
        );
        let reward_loss =
            over_steps(&Tensor::stack(&predicted_rewards, 0).mse_loss(&rewards, Reduction::None));
        let value_loss = over_steps(&td_error.square().sum_dim_intlist(0, false, Kind::Float));
        let priority = over_steps(&td_error.abs().sum_dim_intlist(0, false, Kind::Float));

        // FOWM: V by expectile regression towards the target's Q estimate at the dataset actions,
        // through the rollout's latents (V's loss trains the encoder and dynamics too).
        let v_loss = if fowm {
            let detached = z_rollout.detach();
            let q = steps(&tch::no_grad(|| self.target.q_min(&detached, &a_rollout, pairs)));
            let v = steps(&self.model.v(&z_rollout));
            over_steps(&losses::expectile(&(&q - &v), c.expectile))
        } else {
            Tensor::zeros([b, 1], (Kind::Float, device))
        };
        let total = &consistency * c.consistency_coef
            + &reward_loss * c.reward_coef
            + (&value_loss + &v_loss) * c.value_coef;
        let weighted = (total.squeeze_dim(1) * batch.weights.view([-1])).mean(Kind::Float);
        self.model_optim.zero_grad();
        // The original scales this gradient by 1/H (a hook on the weighted loss).
        (&weighted / c.horizon as f64).backward();
        let grad_norm = self.model_optim.step(c.grad_clip_norm);
        // A non-finite model gradient skips the whole update, π's included.
        let pi_loss = if grad_norm.is_finite() {
            self.update_policy(&z_rollout.detach(), &actions, &rho, pairs)
        } else {
            f64::NAN
        };
        let metrics = UpdateMetrics {
            consistency_loss: mean(&consistency),
            reward_loss: mean(&reward_loss),
            value_loss: mean(&value_loss),
            v_loss: mean(&v_loss),
            pi_loss,
            grad_norm,
        };
        (metrics, new_priorities(&priority))
    }

    /// The policy update on the rollout's latents `z` [H·B, L] (no gradient into the model):
    /// FOWM's advantage-weighted regression (`TDMPC.update_pi` of the original: the mean over
    /// steps of ρ^t · the batch mean of exp(β (Q − V)) clamped, times the Gaussian log-likelihood
    /// of the dataset action) or TD-MPC's Σ_t ρ^t · the batch mean of −Q(z, π(z)). Returns the loss.
    fn update_policy(
        &mut self,
        z: &Tensor,
        actions: &Tensor,
        rho: &Tensor,
        pairs: &mut impl HeadPairs,
    ) -> f64 {
        let c = &self.config;
        let (all_steps, b) = (actions.size()[0], actions.size()[1]);
        // The first `policy_steps` steps only (the encoder's latents are step 0).
        let horizon = match c.policy_steps {
            0 => all_steps,
            n => (n as i64).min(all_steps),
        };
        let (z, actions, rho) = if horizon < all_steps {
            (
                &z.narrow(0, 0, horizon * b),
                &actions.narrow(0, 0, horizon),
                &rho.narrow(0, 0, horizon),
            )
        } else {
            (z, actions, rho)
        };
        let steps = |t: &Tensor| t.reshape([horizon, b, -1]);
        let pi = steps(&self.model.pi(z));
        let pi_loss = if self.expectile_v() {
            let flat_actions = actions.reshape([horizon * b, -1]);
            let weights = tch::no_grad(|| {
                let q = self.target.q_min(z, &flat_actions, pairs);
                losses::awr_weights(&q, &self.model.v(z), c.a_scaling, c.awr_clamp)
            });
            let log_probs = losses::gaussian_log_prob(&(&pi - actions));
            let per_step =
                (steps(&weights) * log_probs).mean_dim(&[1i64, 2][..], true, Kind::Float);
            -(per_step * rho).mean(Kind::Float)
        } else {
            let q = steps(&self.model.q_min(z, &pi.reshape([horizon * b, -1]), pairs));
            (-q.mean_dim(&[1i64, 2][..], true, Kind::Float) * rho).sum(Kind::Float)
        };
        self.pi_optim.zero_grad();
        pi_loss.backward();
        self.pi_optim.step(c.grad_clip_norm);
        self.model_optim.zero_grad();
        scalar(&pi_loss)
    }

    fn update_iql(
        &mut self,
        obs: &[ObsBatch],
        batch: &Batch,
        pairs: &mut impl HeadPairs,
    ) -> (UpdateMetrics, Vec<f64>) {
        let c = self.config.clone();
        let (a, r, done) = (batch.actions.get(0), batch.rewards.get(0), batch.terminated.get(0));
        let td_target = tch::no_grad(|| {
            losses::td_target(&r, &done, &self.model.v(&self.model.encode(&obs[1])), c.discount)
        });
        let z = self.model.encode(&obs[0]);
        let qs = self.model.q_all(&z, &a);
        let value_loss = (&qs - &td_target).square().sum_dim_intlist(0, false, Kind::Float);
        let priority = (&qs - &td_target).abs().sum_dim_intlist(0, false, Kind::Float);
        let z_detached = z.detach();
        let q_target = tch::no_grad(|| self.target.q_min(&z_detached, &a, pairs));
        let v_loss = losses::expectile(&(&q_target - self.model.v(&z_detached)), c.expectile);
        let loss = ((&value_loss + &v_loss) * &batch.weights).mean(Kind::Float);
        self.model_optim.zero_grad();
        loss.backward();
        let grad_norm = self.model_optim.step(c.grad_clip_norm);
        if !grad_norm.is_finite() {
            // Skipped whole, π's update included.
            let metrics = UpdateMetrics { grad_norm, pi_loss: f64::NAN, ..Default::default() };
            return (metrics, Vec::new());
        }
        let weights = tch::no_grad(|| {
            losses::awr_weights(&q_target, &self.model.v(&z_detached), c.a_scaling, c.awr_clamp)
        });
        let pi_loss = (weights
            * (self.model.pi(&z_detached) - &a).square().sum_dim_intlist(-1, true, Kind::Float))
        .mean(Kind::Float);
        self.pi_optim.zero_grad();
        pi_loss.backward();
        self.pi_optim.step(c.grad_clip_norm);
        let metrics = UpdateMetrics {
            value_loss: mean(&value_loss),
            v_loss: mean(&v_loss),
            pi_loss: scalar(&pi_loss),
            grad_norm,
            ..Default::default()
        };
        let priorities = new_priorities(&priority);
        (metrics, priorities)
    }

    /// IQL's action: π at the encoded observation, plus `std` Gaussian noise when exploring.
    pub fn policy_action(&self, obs: &ObsBatch, std: f64) -> Vec<f32> {
        tch::no_grad(|| {
            let a = self.model.pi(&self.model.encode(obs)).squeeze_dim(0);
            let a = if std > 0.0 { (&a + a.randn_like() * std).clamp(-1.0, 1.0) } else { a };
            Vec::<f32>::try_from(a.to_device(tch::Device::Cpu)).expect("an action")
        })
    }
}

/// The observations of several steps as one batch, rows step by step.
fn concat_obs(steps: &[ObsBatch]) -> ObsBatch {
    let cat = |pick: fn(&ObsBatch) -> Option<&Tensor>| -> Option<Tensor> {
        let parts: Option<Vec<&Tensor>> = steps.iter().map(pick).collect();
        parts.map(|p| Tensor::cat(&p, 0))
    };
    ObsBatch { state: cat(|o| o.state.as_ref()), rgb: cat(|o| o.rgb.as_ref()) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ObsSpec;
    use crate::replay::{sample_balanced, Layout, ReplayBuffer, StoredEpisode};

    /// One update of a fresh tiny `method` learner (seed 0) with `sets` on a fixed batch.
    fn one_update(method: Method, sets: &[&str]) -> UpdateMetrics {
        let (mut learner, batch) = tiny_learner_and_batch(method, sets);
        learner.update(&batch).0
    }

    /// Held by each test while it seeds and uses libtorch's global random generator: tests run
    /// on parallel threads, and interleaved draws would give two "equal" learners other weights.
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn torch_rng() -> std::sync::MutexGuard<'static, ()> {
        TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A fresh tiny `method` learner (seed 0) with `sets`, and a fixed batch (horizon 2).
    fn tiny_learner_and_batch(method: Method, sets: &[&str]) -> (Learner, Batch) {
        let mut sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        sets.extend(
            ["mlp_dim=16", "enc_dim=16", "latent_dim=8", "horizon=2", "batch_size=4"]
                .map(String::from),
        );
        let config = Config::resolve("xarm/reach", method, None, &sets).unwrap();
        let spec = ObsSpec { state_dim: Some(3), rgb_shape: None };
        tch::manual_seed(0);
        let model = Told::new(&spec, 2, &config, tch::Device::Cpu).unwrap();
        let target = Told::new(&spec, 2, &config, tch::Device::Cpu).unwrap();
        let learner = Learner::new(method, config, model, target, 0);
        let layout = Layout { state_dim: 3, rgb_shape: None, action_dim: 2 };
        let mut buffer = ReplayBuffer::new(layout, 2, 0.6, None);
        let steps = 5;
        let obs: Vec<f32> = (0..3 * (steps + 1)).map(|i| (i as f32 * 0.37).sin()).collect();
        let actions: Vec<f32> = (0..2 * steps).map(|i| (i as f32 * 0.71).cos()).collect();
        let rewards: Vec<f32> = (0..steps).map(|i| i as f32 * 0.1).collect();
        buffer
            .push(StoredEpisode::new(obs, Vec::new(), actions, rewards, vec![0.0; steps]))
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch =
            sample_balanced(Some(&buffer), None, 4, 1.0, 0.4, tch::Device::Cpu, &mut rng).unwrap();
        (learner, batch)
    }

    /// π's parameters after one FOWM update with `sets`, with the batch's actions after the
    /// first step replaced by others if `other_later_actions`.
    fn pi_after_update(sets: &[&str], other_later_actions: bool) -> Vec<f32> {
        let (mut learner, mut batch) = tiny_learner_and_batch(Method::Fowm, sets);
        if other_later_actions {
            let later = batch.actions.narrow(0, 1, 1);
            batch.actions = Tensor::cat(&[batch.actions.narrow(0, 0, 1), -later * 0.5], 0);
        }
        learner.update(&batch);
        let (pi, _) = learner.model.split_variables();
        pi.iter()
            .flat_map(|(_, t)| Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap())
            .collect()
    }

    #[test]
    fn policy_steps_1_trains_pi_on_the_first_step_alone() {
        let _rng = torch_rng();
        // With every step, π also regresses the later steps' actions (on imagined latents).
        assert_ne!(pi_after_update(&[], false), pi_after_update(&[], true));
        // With the first step only, those actions (and the latents the model imagines from
        // them) do not reach π.
        let first_only = ["policy_steps=1"];
        assert_eq!(pi_after_update(&first_only, false), pi_after_update(&first_only, true));
    }

    #[test]
    fn fowm_without_expectile_v_updates_as_tdmpc_does() {
        let _rng = torch_rng();
        let fowm = one_update(Method::Fowm, &[]);
        assert!(fowm.v_loss > 0.0, "FOWM trains V: {fowm:?}");
        let ablated = one_update(Method::Fowm, &["expectile_v=false"]);
        assert_eq!(ablated.v_loss, 0.0, "no V loss with TD-MPC targets");
        // The same update as TD-MPC (+offline)'s, figure by figure.
        assert_eq!(format!("{ablated:?}"), format!("{:?}", one_update(Method::TdmpcOffline, &[])));
        assert_ne!(format!("{ablated:?}"), format!("{fowm:?}"));
    }
}
