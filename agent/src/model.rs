//! TOLD, the TD-MPC world model: encoder h (state MLP, image conv net, or both summed), latent
//! dynamics d, reward R, policy π, an ensemble of Q heads and a state value V. A run keeps two: the
//! online model and its Polyak-averaged target.

use crate::fused_step::FusedStep;
use crate::nets::{self, ConvEncoder, Ensemble, Mlp};
use anyhow::Context;
use fowm_lab::config::Config;
use rand::Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Named parameter tensors (what an optimiser steps).
pub type Variables = Vec<(String, Tensor)>;

/// What the model observes: a state vector, an image (channels first), or both.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsSpec {
    pub state_dim: Option<i64>,
    pub rgb_shape: Option<[i64; 3]>,
}

impl ObsSpec {
    /// From observation fields (`state` float32 [n], `rgb` uint8 [c, h, w]).
    pub fn from_fields(
        fields: &std::collections::BTreeMap<String, fowm_data::FieldSpec>,
    ) -> anyhow::Result<Self> {
        let state_dim = fields.get("state").map(|f| f.row_len() as i64);
        let rgb_shape = match fields.get("rgb") {
            Some(f) => {
                anyhow::ensure!(
                    f.shape.len() == 3,
                    "observation rgb must be 3×H×W, got {:?}",
                    f.shape
                );
                Some([f.shape[0] as i64, f.shape[1] as i64, f.shape[2] as i64])
            }
            None => None,
        };
        let unknown: Vec<&String> =
            fields.keys().filter(|k| *k != "state" && *k != "rgb").collect();
        anyhow::ensure!(
            unknown.is_empty(),
            "the agent observes `state` and `rgb`; it cannot use {unknown:?}"
        );
        anyhow::ensure!(state_dim.is_some() || rgb_shape.is_some(), "no observation to learn from");
        Ok(Self { state_dim, rgb_shape })
    }
}

/// A batch of observations: `state` [B, n] float32 and/or `rgb` [B, c, h, w] uint8.
pub struct ObsBatch {
    pub state: Option<Tensor>,
    pub rgb: Option<Tensor>,
}

impl ObsBatch {
    pub fn to_device(&self, device: Device) -> Self {
        Self {
            state: self.state.as_ref().map(|t| t.to_device(device)),
            rgb: self.rgb.as_ref().map(|t| t.to_device(device)),
        }
    }
}

/// What the planner needs of a world model (TOLD, or a toy model in tests).
pub trait LatentModel {
    fn action_dim(&self) -> i64;
    /// h: observations to latents [B, L].
    fn encode(&self, obs: &ObsBatch) -> Tensor;
    /// d and R: the next latent and the reward [B, 1].
    fn next(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor);
    /// π: actions in [−1, 1].
    fn pi(&self, z: &Tensor) -> Tensor;
    /// Every Q head: [heads, B, 1].
    fn q_all(&self, z: &Tensor, a: &Tensor) -> Tensor;
    /// d and R (with `dynamics`) and every Q head (with `q`) as one [`FusedStep`] of the weights
    /// now, where the model has one; `None`: the planner composes `next` and `q_all`.
    fn fused_step(&self, _dynamics: bool, _q: bool) -> Option<FusedStep> {
        None
    }
}

impl LatentModel for Told {
    fn action_dim(&self) -> i64 {
        self.action_dim
    }
    fn encode(&self, obs: &ObsBatch) -> Tensor {
        Told::encode(self, obs)
    }
    fn next(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        Told::next(self, z, a)
    }
    fn pi(&self, z: &Tensor) -> Tensor {
        Told::pi(self, z)
    }
    fn q_all(&self, z: &Tensor, a: &Tensor) -> Tensor {
        Told::q_all(self, z, a)
    }
    fn fused_step(&self, dynamics: bool, q: bool) -> Option<FusedStep> {
        FusedStep::new(dynamics.then_some((&self.dynamics, &self.reward)), q.then_some(&self.q))
    }
}

/// The world model.
pub struct Told {
    pub vs: nn::VarStore,
    state_encoder: Option<Mlp>,
    rgb_encoder: Option<ConvEncoder>,
    dynamics: Mlp,
    reward: Mlp,
    policy: Mlp,
    q: Ensemble,
    v: Mlp,
    pub action_dim: i64,
    pub num_q: i64,
    obs_spec: ObsSpec,
    config: Config,
    /// Standardises state observations before the state encoder; `None`: raw states.
    state_norm: Option<StateNorm>,
}

/// A fixed per-feature standardisation of state observations, (s − mean) / std in float32
/// whatever the model's precision (not a trained weight: set once, from the offline data).
#[derive(Debug)]
pub struct StateNorm {
    /// [state_dim] float32
    pub mean: Tensor,
    /// [state_dim] float32, at least [`StateNorm::MIN_STD`]
    pub std: Tensor,
}

impl StateNorm {
    /// The smallest std divided by: a feature (nearly) constant in the data is centred, not blown
    /// up.
    pub const MIN_STD: f64 = 1e-2;

    /// The standardisation of `states` [N, state_dim] by their per-feature mean and std.
    pub fn of_states(states: &Tensor) -> Self {
        let states = states.to_kind(Kind::Float);
        let mean = states.mean_dim(0, false, Kind::Float);
        let std = states.std_dim(0, false, false).clamp_min(Self::MIN_STD);
        Self { mean, std }
    }

    fn apply(&self, s: &Tensor) -> Tensor {
        ((s.to_kind(Kind::Float) - &self.mean) / &self.std).to_kind(s.kind())
    }

    fn to_device(&self, device: Device) -> Self {
        Self { mean: self.mean.to_device(device), std: self.std.to_device(device) }
    }
}

impl Clone for StateNorm {
    fn clone(&self) -> Self {
        Self { mean: self.mean.copy(), std: self.std.copy() }
    }
}

impl Told {
    pub fn new(
        obs: &ObsSpec,
        action_dim: i64,
        config: &Config,
        device: Device,
    ) -> anyhow::Result<Self> {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (latent, hidden) = (config.latent_dim, config.mlp_dim);
        let state_encoder = obs.state_dim.map(|n| {
            Mlp::new(
                &(&root / "encoder_state"),
                n,
                &nets::state_encoder(config.enc_dim, latent),
                false,
            )
        });
        let rgb_encoder = match obs.rgb_shape {
            Some([c, h, w]) => {
                anyhow::ensure!(h == w, "images must be square, got {h}×{w}");
                Some(ConvEncoder::new(&(&root / "encoder_rgb"), c, h, config.num_channels, latent)?)
            }
            None => None,
        };
        let za = latent + action_dim;
        let value_head = nets::value_head(hidden);
        let mut model = Self {
            state_encoder,
            rgb_encoder,
            dynamics: Mlp::new(
                &(&root / "dynamics"),
                za,
                &nets::normalised(nets::mish_mlp(hidden, latent)),
                false,
            ),
            reward: Mlp::new(&(&root / "reward"), za, &nets::mish_mlp(hidden, 1), true),
            policy: Mlp::new(&(&root / "pi"), latent, &nets::mish_mlp(hidden, action_dim), false),
            q: Ensemble::new(&(&root / "q"), config.num_q as i64, za, &value_head, true),
            v: Mlp::new(&(&root / "v"), latent, &value_head, false),
            action_dim,
            num_q: config.num_q as i64,
            obs_spec: obs.clone(),
            config: config.clone(),
            state_norm: None,
            vs,
        };
        model.set_autocast(
            config.update_bf16
                && device == Device::Cpu
                && crate::runtime::bf16_pays_off(device, config.bf16_any_cpu),
        );
        Ok(model)
    }

    /// Runs every matmul and convolution of the float32 weights in bfloat16 (autocast), or not.
    pub fn set_autocast(&mut self, on: bool) {
        for mlp in [&mut self.dynamics, &mut self.reward, &mut self.policy, &mut self.v]
            .into_iter()
            .chain(self.state_encoder.as_mut())
        {
            mlp.autocast = on;
        }
        self.q.autocast = on;
        if let Some(conv) = self.rgb_encoder.as_mut() {
            conv.autocast = on;
        }
    }

    /// A copy of this model whose weights are stored in `kind` (e.g. bfloat16 for planning on
    /// CPUs with AMX); keep it current with [`Told::copy_weights_into`].
    pub fn copy_in(&self, kind: Kind) -> anyhow::Result<Told> {
        let mut copy = Told::new(&self.obs_spec, self.action_dim, &self.config, self.vs.device())?;
        copy.vs.set_kind(kind);
        self.copy_weights_into(&mut copy);
        Ok(copy)
    }

    /// The names of the weights that hold a NaN or an infinity (none in a healthy model).
    pub fn non_finite_weights(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .vs
            .variables()
            .into_iter()
            .filter(|(_, t)| !crate::checkpoint::is_finite(t))
            .map(|(name, _)| name)
            .collect();
        names.sort();
        names
    }

    /// Copies every weight (and the state standardisation) into `other` (same structure),
    /// converting precision.
    pub fn copy_weights_into(&self, other: &mut Told) {
        other.state_norm.clone_from(&self.state_norm);
        let source = self.vs.variables();
        tch::no_grad(|| {
            for (name, mut t) in other.vs.variables() {
                t.copy_(&source[&name]);
            }
        });
    }

    /// h: observations to latents [B, latent] (the mean of the image and state embeddings, as the
    /// original's `TOLD.encode`).
    pub fn encode(&self, obs: &ObsBatch) -> Tensor {
        let state = self.state_encoder.as_ref().zip(obs.state.as_ref()).map(|(e, s)| {
            match &self.state_norm {
                Some(norm) => e.forward(&norm.apply(s)),
                None => e.forward(s),
            }
        });
        let rgb = self.rgb_encoder.as_ref().zip(obs.rgb.as_ref()).map(|(e, x)| e.forward(x));
        match (state, rgb) {
            (Some(s), Some(r)) => (s + r) * 0.5,
            (Some(z), None) | (None, Some(z)) => z,
            (None, None) => panic!("an observation batch without the model's inputs"),
        }
    }

    /// The state standardisation in use (`None`: raw states).
    pub fn state_norm(&self) -> Option<&StateNorm> {
        self.state_norm.as_ref()
    }

    /// The length of the state observations the model reads (none: pixels alone).
    pub fn state_dim(&self) -> Option<i64> {
        self.obs_spec.state_dim
    }

    /// Standardises state observations with `norm` from now on (`None`: raw states again).
    pub fn set_state_norm(&mut self, norm: Option<StateNorm>) -> anyhow::Result<()> {
        if let Some(norm) = &norm {
            let dim = self
                .obs_spec
                .state_dim
                .context("a state standardisation for a model without state input")?;
            anyhow::ensure!(
                norm.mean.size() == [dim] && norm.std.size() == [dim],
                "a state standardisation of shape {:?} for states of {dim} features",
                norm.mean.size()
            );
            let finite = |t: &Tensor| t.isfinite().all().int64_value(&[]) == 1;
            anyhow::ensure!(
                finite(&norm.mean) && finite(&norm.std) && norm.std.min().double_value(&[]) > 0.0,
                "a state standardisation with a mean or std that is not finite, or a std not above 0"
            );
        }
        self.state_norm = norm.map(|n| n.to_device(self.vs.device()));
        Ok(())
    }

    /// d and R: the next latent and the predicted reward [B, 1] of taking `a` in `z`.
    pub fn next(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let za = latent_action(z, a);
        (self.dynamics.forward(&za), self.reward.forward(&za))
    }

    /// π: the policy's action in [−1, 1].
    pub fn pi(&self, z: &Tensor) -> Tensor {
        self.policy.forward(z).tanh()
    }

    /// Every Q head at (z, a): [heads, B, 1].
    pub fn q_all(&self, z: &Tensor, a: &Tensor) -> Tensor {
        self.q.forward(&latent_action(z, a))
    }

    /// The Q heads `heads` at (z, a), computing only those: [heads.len(), B, 1].
    pub fn q_heads(&self, z: &Tensor, a: &Tensor, heads: &[i64]) -> Tensor {
        self.q.forward_heads(&latent_action(z, a), Some(heads))
    }

    /// The paper's Q estimate: the minimum of two distinct heads chosen at random, computing only
    /// those two ([B, 1]).
    pub fn q_min(&self, z: &Tensor, a: &Tensor, pairs: &mut impl HeadPairs) -> Tensor {
        let qs = self.q_heads(z, a, &pairs.next_pair(self.num_q));
        qs.get(0).min_other(&qs.get(1))
    }

    /// V(z): [B, 1].
    pub fn v(&self, z: &Tensor) -> Tensor {
        self.v.forward(z)
    }

    /// The variables of π (its own optimiser) and of everything else.
    pub fn split_variables(&self) -> (Variables, Variables) {
        let mut all: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all.into_iter().partition(|(name, _)| name.starts_with("pi."))
    }

    /// target ← (1 − τ) target + τ self, for every variable (τ = 1 copies).
    pub fn polyak_into(&self, target: &mut Told, tau: f64) {
        self.lerp_into(target, tau, |_| true);
    }

    /// The target update of the original (`h.ema` of `_encoder` and `_Qs`): target ← (1 − τ)
    /// target + τ self for the encoders and the Q ensemble only; the target's other networks keep
    /// their initial weights (the targets use only its encoders and Qs).
    pub fn ema_into(&self, target: &mut Told, tau: f64) {
        self.lerp_into(target, tau, |name| name.starts_with("encoder_") || name.starts_with("q."));
    }

    fn lerp_into(&self, target: &mut Told, tau: f64, chosen: impl Fn(&str) -> bool) {
        let source = self.vs.variables();
        tch::no_grad(|| {
            for (name, mut t) in target.vs.variables() {
                if chosen(&name) {
                    let _ = t.lerp_(&source[&name], tau);
                }
            }
        });
    }
}

/// The input of d, R and Q: [z, a] along the last axis, in z's precision.
pub(crate) fn latent_action(z: &Tensor, a: &Tensor) -> Tensor {
    Tensor::cat(&[z, &a.to_kind(z.kind())], -1)
}

/// Q estimate: the minimum of two distinct heads chosen at random ([heads, B, 1] → [B, 1]).
pub fn min_of_two(qs: &Tensor, pairs: &mut impl HeadPairs) -> Tensor {
    let [i, j] = pairs.next_pair(qs.size()[0]);
    qs.get(i).min_other(&qs.get(j))
}

/// Where the two heads of each min-of-two Q estimate come from: any random generator (training),
/// or [`RecordedPairs`] (replaying the pairs another implementation drew, in parity tests).
pub trait HeadPairs {
    /// Two distinct heads of `heads`.
    fn next_pair(&mut self, heads: i64) -> [i64; 2];
}

impl<R: Rng> HeadPairs for R {
    fn next_pair(&mut self, heads: i64) -> [i64; 2] {
        random_pair(heads, self)
    }
}

/// Head pairs given in advance, handed out in order.
#[derive(Clone, Debug, Default)]
pub struct RecordedPairs(pub std::collections::VecDeque<[i64; 2]>);

impl HeadPairs for RecordedPairs {
    fn next_pair(&mut self, heads: i64) -> [i64; 2] {
        let pair = self.0.pop_front().expect("a recorded head pair for every Q estimate");
        assert!(pair[0] != pair[1] && pair.iter().all(|h| (0..heads).contains(h)), "{pair:?}");
        pair
    }
}

/// Two distinct head indices of `heads`, uniformly at random.
pub fn random_pair(heads: i64, rng: &mut impl Rng) -> [i64; 2] {
    let i = rng.random_range(0..heads);
    [i, (i + rng.random_range(1..heads)) % heads]
}

/// Uncertainty: the standard deviation over the heads ([heads, B, 1] → [B, 1]).
pub fn ensemble_std(qs: &Tensor) -> Tensor {
    qs.std_dim(0, true, false)
}

/// A float tensor on `device` from a slice, shaped `shape`.
pub fn tensor_f32(values: &[f32], shape: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(values).reshape(shape).to_kind(Kind::Float).to_device(device)
}
