//! The agent's hyperparameters: one typed config whose defaults are the paper's xArm values
//! (REFERENCE.md §3), layered from a task preset (agent/configs/), a `--config FILE` and
//! `--set key=value` overrides. Keys use the reference implementation's names; unknown keys and bad
//! values are errors that name them.

use crate::method::Method;
use anyhow::Context;
use serde::{Deserialize, Serialize};

/// Every hyperparameter of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    // Budgets and evaluation.
    /// Gradient updates on the offline dataset before any env step.
    pub offline_steps: usize,
    /// Online agent steps (one update per step).
    pub train_steps: usize,
    /// Evaluate every this many steps (updates offline, agent steps online).
    pub eval_freq: usize,
    /// Evaluate the offline phase every this many updates instead (0: `eval_freq`).
    pub offline_eval_freq: usize,
    pub eval_episodes: usize,
    /// Save a checkpoint every this many steps (0: only at the end of each phase).
    pub save_freq: usize,
    // Env.
    pub action_repeat: u32,
    pub img_size: u32,
    // Optimisation.
    pub batch_size: usize,
    pub lr: f64,
    /// π's own Adam learning rate (0: `lr`, as the original).
    pub pi_lr: f64,
    pub grad_clip_norm: f64,
    pub discount: f64,
    /// Temporal weighting ρ of the per-step losses over the horizon.
    pub rho: f64,
    pub consistency_coef: f64,
    pub reward_coef: f64,
    pub value_coef: f64,
    /// Polyak step of the target network (0.01: target ← 0.99 target + 0.01 online).
    pub tau: f64,
    /// Update the target network every this many updates.
    pub update_freq: usize,
    // FOWM and IQL.
    pub expectile: f64,
    /// AWR temperature β.
    #[serde(rename = "A_scaling")]
    pub a_scaling: f64,
    /// Clamp of the AWR weights exp(β A).
    pub awr_clamp: f64,
    /// The policy loss over the first this many steps of the horizon (0: all, the original);
    /// 1 trains π on the encoder's latents only, none of the model's imagined ones.
    pub policy_steps: usize,
    /// Uncertainty coefficient λ of the planner (0 is TD-MPC's planner).
    pub uncertainty_cost: f64,
    /// FOWM's Q target r + γV(z′) with V by expectile regression and π by AWR (true, the paper);
    /// false: TD-MPC's target r + γ Q̄(z′, π(z′)) and policy loss in FOWM's runs (the ablation
    /// "TD-MPC targets"; planning and sampling stay FOWM's). Other methods ignore it.
    pub expectile_v: bool,
    /// Online steps of uniform random actions before planning starts (TD-MPC from scratch).
    pub seed_steps: usize,
    /// The planner's std floor against the step: a number, `linear(from, to, steps)`, or empty
    /// for `min_std` (the original's `std_schedule`).
    pub std_schedule: String,
    /// The planning horizon against the step (at most `horizon`): a number,
    /// `linear(from, to, steps)`, or empty for `horizon` (the original's `horizon_schedule`).
    pub horizon_schedule: String,
    // Planner.
    pub horizon: usize,
    pub iterations: usize,
    pub num_samples: usize,
    pub num_elites: usize,
    /// Fraction of the population that follows the policy prior.
    pub mixture_coef: f64,
    pub min_std: f64,
    pub max_std: f64,
    /// 0: the CEM starts each plan at the previous plan (zero at an episode's start) with std
    /// `max_std`, as the original. Positive: it starts at π's own mean sequence through the
    /// model, with this std, so the planner searches near the policy (for narrow data).
    pub prior_std: f64,
    pub temperature: f64,
    pub momentum: f64,
    /// Standardise state observations by the offline dataset's per-feature mean and std before
    /// the encoder (a run without a dataset, or false: raw states, as the original).
    pub normalise_state: bool,
    /// Plan with a bfloat16 copy of the model (fast on CPUs with AMX and on GPUs; returns stay
    /// float32). Used there only, unless `bf16_any_cpu`.
    pub planner_bf16: bool,
    /// Updates run matmuls and convolutions in bfloat16 from the float32 weights (autocast: the
    /// weights, their gradients and the optimiser stay float32). Used on CPUs with AMX only,
    /// unless `bf16_any_cpu`.
    pub update_bf16: bool,
    /// `planner_bf16` and `update_bf16` on any CPU, AMX or not (much slower without; for
    /// precision experiments, whose bfloat16 rounding is the same on every CPU).
    pub bf16_any_cpu: bool,
    // Rewards.
    /// Rewards are stored for replay scaled so that the offline dataset's episode returns span
    /// this much: r × range / (max − min episode return), the authors' normaliser for the D4RL
    /// locomotion tasks (1000); 0: as the env gives them. Evaluation returns stay the env's.
    pub reward_return_range: f64,
    /// Added to every stored reward after the scaling (the authors' AntMaze normaliser r − 1).
    pub reward_shift: f64,
    // Replay.
    /// Capacity of the online buffer, in agent steps.
    pub buffer_size: usize,
    pub per_alpha: f64,
    pub per_beta: f64,
    /// Fraction of each online batch drawn from the offline data.
    pub offline_ratio: f64,
    /// Online batches balanced between the offline data and the online episodes
    /// (`offline_ratio`); `false` is the original's `balanced_sampling: false`: online episodes
    /// join the offline data in one buffer (of max(dataset, `buffer_size`) steps, oldest out
    /// first), sampled as one with prioritised replay.
    pub balanced_sampling: bool,
    /// Random-shift augmentation pad in pixels; -1 (the default) resolves to image size / 21
    /// (rounded down), as the original's `RandomShiftsAug`: 4 at 84², 10 at 224².
    pub shift_pad: i64,
    // Architecture.
    pub num_q: usize,
    pub mlp_dim: i64,
    pub latent_dim: i64,
    pub enc_dim: i64,
    pub num_channels: i64,
}

impl Default for Config {
    /// The paper's xArm values (REFERENCE.md §3, seed Table 5), derived keys resolved.
    fn default() -> Self {
        Self::unresolved().derived()
    }
}

impl Config {
    /// The defaults with derived keys unresolved (`shift_pad` -1), the base the loaders lay
    /// presets, files and `--set`s over before resolving.
    fn unresolved() -> Self {
        Self {
            offline_steps: 25_000,
            train_steps: 25_000,
            eval_freq: 500,
            offline_eval_freq: 0,
            eval_episodes: 20,
            save_freq: 0,
            action_repeat: 2,
            img_size: 84,
            batch_size: 256,
            lr: 3e-4,
            pi_lr: 0.0,
            grad_clip_norm: 10.0,
            discount: 0.9,
            rho: 0.5,
            consistency_coef: 20.0,
            reward_coef: 0.5,
            value_coef: 0.1,
            tau: 0.01,
            update_freq: 2,
            expectile: 0.9,
            a_scaling: 3.0,
            awr_clamp: 100.0,
            policy_steps: 0,
            uncertainty_cost: 1.0,
            expectile_v: true,
            seed_steps: 0,
            std_schedule: String::new(),
            horizon_schedule: String::new(),
            horizon: 5,
            iterations: 6,
            num_samples: 512,
            num_elites: 50,
            mixture_coef: 0.1,
            min_std: 0.05,
            max_std: 2.0,
            prior_std: 0.0,
            temperature: 0.5,
            momentum: 0.1,
            normalise_state: true,
            planner_bf16: true,
            update_bf16: true,
            bf16_any_cpu: false,
            reward_return_range: 0.0,
            reward_shift: 0.0,
            buffer_size: 10_000,
            per_alpha: 0.6,
            per_beta: 0.4,
            offline_ratio: 0.5,
            balanced_sampling: true,
            shift_pad: AUTO_SHIFT_PAD,
            num_q: 5,
            mlp_dim: 512,
            latent_dim: 50,
            enc_dim: 256,
            num_channels: 32,
        }
    }
}

/// `shift_pad`'s default: the original's pad, image size / 21.
const AUTO_SHIFT_PAD: i64 = -1;

/// The preset shipped for a task (transfer variants use push's), as TOML text.
pub fn preset(task: &str) -> Option<&'static str> {
    match task {
        "xarm/reach" => Some(include_str!("../../configs/reach.toml")),
        "xarm/lift" | "xarm/pick" => Some(include_str!("../../configs/lift.toml")),
        "xarm/peg_in_box" => Some(include_str!("../../configs/peg_in_box.toml")),
        t if t.starts_with("xarm/push") => Some(include_str!("../../configs/push.toml")),
        "d4rl/hopper" => Some(include_str!("../../configs/hopper.toml")),
        "d4rl/antmaze-medium" => Some(include_str!("../../configs/antmaze.toml")),
        "real/xarm7-reach" | "real/xarm7-pick" => Some(include_str!("../../configs/real.toml")),
        _ => None,
    }
}

impl Config {
    /// Resolves a run's config: defaults, the task preset, the method preset, `file`, then each
    /// `key=value` of `sets`.
    pub fn resolve(
        task: &str,
        method: Method,
        file: Option<&std::path::Path>,
        sets: &[String],
    ) -> anyhow::Result<Self> {
        let mut table =
            toml::Table::try_from(Config::unresolved()).expect("the defaults serialise");
        if let Some(text) = preset(task) {
            overlay(
                &mut table,
                parse_table(text).with_context(|| format!("the preset of {task}"))?,
                &format!("the preset of {task}"),
            )?;
        }
        let origin = format!("the preset of --method {method}");
        overlay(
            &mut table,
            parse_table(method.preset(task)).with_context(|| origin.clone())?,
            &origin,
        )?;
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read --config {}", path.display()))?;
            let parsed =
                parse_table(&text).with_context(|| format!("--config {}", path.display()))?;
            overlay(&mut table, parsed, &format!("--config {}", path.display()))?;
        }
        for set in sets {
            overlay_set(&mut table, set)?;
        }
        let config = Config::derived(
            toml::Value::Table(table).try_into().map_err(typed).context("the resolved config")?,
        );
        config.validate()?;
        Ok(config)
    }

    /// A config from TOML text over the defaults (keys it lacks keep their defaults: runs written
    /// before a key existed still load); unknown keys and bad values are errors naming `origin`.
    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        let mut table =
            toml::Table::try_from(Config::unresolved()).expect("the defaults serialise");
        overlay(&mut table, parse_table(text).with_context(|| origin.to_owned())?, origin)?;
        let config = Config::derived(
            toml::Value::Table(table)
                .try_into()
                .map_err(typed)
                .with_context(|| origin.to_owned())?,
        );
        config.validate()?;
        Ok(config)
    }

    /// This config with `--set key=value` overrides of how the agent acts ([`ACTING_KEYS`]: the
    /// planner's settings), for evaluating a trained agent otherwise; other keys are refused, naming
    /// them, as they would not match the trained networks.
    pub fn with_acting_sets(&self, sets: &[String]) -> anyhow::Result<Self> {
        let mut table = toml::Table::try_from(self.clone()).expect("a config serialises");
        for set in sets {
            let key = set.split_once('=').map_or(set.as_str(), |(k, _)| k).trim();
            anyhow::ensure!(
                ACTING_KEYS.contains(&key),
                "--set {set}: {key:?} is not a setting of how a trained agent acts (one of {})",
                ACTING_KEYS.join(", ")
            );
            overlay_set(&mut table, set)?;
        }
        let config = Config::derived(
            toml::Value::Table(table).try_into().map_err(typed).context("the config")?,
        );
        config.validate()?;
        Ok(config)
    }

    /// `self` with the values derived from others filled in: `shift_pad` -1 becomes
    /// `img_size / 21`.
    fn derived(mut self) -> Self {
        if self.shift_pad == AUTO_SHIFT_PAD {
            self.shift_pad = i64::from(self.img_size / 21);
        }
        self
    }

    /// Rejects values the agent cannot run with, naming the key.
    pub fn validate(&self) -> anyhow::Result<()> {
        let checks: &[(&str, bool, &str)] = &[
            ("batch_size", self.batch_size >= 2, "at least 2"),
            ("horizon", self.horizon >= 1, "at least 1"),
            ("policy_steps", self.policy_steps <= self.horizon, "at most horizon (0: all)"),
            ("iterations", self.iterations >= 1, "at least 1"),
            ("num_samples", self.num_samples >= 1, "at least 1"),
            (
                "num_elites",
                self.num_elites >= 1 && self.num_elites <= self.num_samples + self.policy_samples(),
                "in 1..=population",
            ),
            ("num_q", self.num_q >= 2, "at least 2 (the Q estimate is the min of two)"),
            ("discount", (0.0..=1.0).contains(&self.discount), "in [0, 1]"),
            ("rho", (0.0..=1.0).contains(&self.rho), "in [0, 1]"),
            ("tau", (0.0..=1.0).contains(&self.tau), "in [0, 1]"),
            ("expectile", self.expectile > 0.0 && self.expectile < 1.0, "in (0, 1)"),
            ("offline_ratio", (0.0..=1.0).contains(&self.offline_ratio), "in [0, 1]"),
            ("mixture_coef", (0.0..=1.0).contains(&self.mixture_coef), "in [0, 1]"),
            ("momentum", (0.0..1.0).contains(&self.momentum), "in [0, 1)"),
            (
                "min_std",
                self.min_std > 0.0 && self.min_std <= self.max_std,
                "positive and at most max_std",
            ),
            (
                "prior_std",
                self.prior_std >= 0.0 && self.prior_std <= self.max_std,
                "in [0, max_std]",
            ),
            ("lr", self.lr > 0.0 && self.lr.is_finite(), "positive"),
            ("pi_lr", self.pi_lr >= 0.0 && self.pi_lr.is_finite(), "at least 0 (0: lr)"),
            ("temperature", self.temperature > 0.0, "positive"),
            ("uncertainty_cost", self.uncertainty_cost >= 0.0, "at least 0"),
            ("per_alpha", self.per_alpha >= 0.0, "at least 0"),
            ("per_beta", (0.0..=1.0).contains(&self.per_beta), "in [0, 1]"),
            ("eval_freq", self.eval_freq >= 1, "at least 1"),
            ("update_freq", self.update_freq >= 1, "at least 1"),
            ("buffer_size", self.buffer_size >= 1, "at least 1"),
            (
                "reward_return_range",
                self.reward_return_range >= 0.0 && self.reward_return_range.is_finite(),
                "at least 0 (0: unscaled)",
            ),
            ("reward_shift", self.reward_shift.is_finite(), "a finite number"),
            ("action_repeat", (1..=50).contains(&self.action_repeat), "in 1..=50"),
            ("shift_pad", self.shift_pad >= 0, "at least 0 (or -1: img_size / 21)"),
            ("mlp_dim", self.mlp_dim >= 1, "at least 1"),
            ("latent_dim", self.latent_dim >= 1, "at least 1"),
            ("enc_dim", self.enc_dim >= 1, "at least 1"),
            ("num_channels", self.num_channels >= 1, "at least 1"),
        ];
        for (key, ok, expected) in checks {
            anyhow::ensure!(*ok, "config key {key} must be {expected}");
        }
        for (key, text) in
            [("std_schedule", &self.std_schedule), ("horizon_schedule", &self.horizon_schedule)]
        {
            Schedule::parse(text).with_context(|| format!("config key {key}"))?;
        }
        Ok(())
    }

    /// The planner's schedules, parsed (the config was validated, so both parse).
    pub fn schedules(&self) -> Schedules {
        let parse = |text: &str| Schedule::parse(text).ok().flatten();
        Schedules {
            std: parse(&self.std_schedule),
            horizon: parse(&self.horizon_schedule),
            min_std: self.min_std,
            max_horizon: self.horizon,
        }
    }

    /// Trajectories of the population that follow the policy prior.
    pub fn policy_samples(&self) -> usize {
        (self.mixture_coef * self.num_samples as f64) as usize
    }

    /// How often the offline phase evaluates (updates): `offline_eval_freq`, or `eval_freq`
    /// where it is 0.
    pub fn offline_eval_every(&self) -> usize {
        match self.offline_eval_freq {
            0 => self.eval_freq,
            n => n,
        }
    }

    /// π's learning rate: `pi_lr`, or `lr` where it is 0.
    pub fn policy_lr(&self) -> f64 {
        if self.pi_lr > 0.0 {
            self.pi_lr
        } else {
            self.lr
        }
    }

    /// The resolved config as TOML (written to RUN/config.toml).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config serialises")
    }
}

/// A value against the step: constant, or linear from `from` to `to` over `steps` then constant
/// (the original's `linear_schedule`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Schedule {
    Constant(f64),
    Linear { from: f64, to: f64, steps: f64 },
}

impl Schedule {
    /// `""` (no schedule), a number, or `linear(from, to, steps)`.
    pub fn parse(text: &str) -> anyhow::Result<Option<Self>> {
        let text = text.trim();
        if text.is_empty() {
            return Ok(None);
        }
        if let Ok(value) = text.parse::<f64>() {
            return Ok(Some(Schedule::Constant(value)));
        }
        let usage = || format!("{text:?} is not a number or linear(from, to, steps)");
        let inner =
            text.strip_prefix("linear(").and_then(|t| t.strip_suffix(')')).with_context(usage)?;
        let numbers: Vec<f64> = inner
            .split(',')
            .map(|n| n.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .ok()
            .with_context(usage)?;
        match numbers[..] {
            [from, to, steps] if steps > 0.0 => Ok(Some(Schedule::Linear { from, to, steps })),
            _ => Err(anyhow::anyhow!(usage())),
        }
    }

    pub fn at(self, step: usize) -> f64 {
        match self {
            Schedule::Constant(value) => value,
            Schedule::Linear { from, to, steps } => {
                let mix = (step as f64 / steps).clamp(0.0, 1.0);
                (1.0 - mix) * from + mix * to
            }
        }
    }
}

/// The planner's std floor and horizon against the step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Schedules {
    std: Option<Schedule>,
    horizon: Option<Schedule>,
    min_std: f64,
    max_horizon: usize,
}

impl Schedules {
    /// The std floor at `step` (`std_schedule`, else `min_std`).
    pub fn std_at(&self, step: usize) -> f64 {
        self.std.map_or(self.min_std, |s| s.at(step))
    }

    /// The planning horizon at `step` (`horizon_schedule`, at most `horizon`; at least 1).
    pub fn horizon_at(&self, step: usize) -> usize {
        let h = self.horizon.map_or(self.max_horizon as f64, |s| s.at(step));
        (h as usize).clamp(1, self.max_horizon)
    }
}

fn parse_table(text: &str) -> anyhow::Result<toml::Table> {
    text.parse::<toml::Table>().map_err(|e| anyhow::anyhow!("{e}"))
}

/// The keys `eval --set` may override: the planner's, which change how a trained agent acts and
/// not what it learnt.
pub const ACTING_KEYS: &[&str] = &[
    "horizon",
    "iterations",
    "num_samples",
    "num_elites",
    "mixture_coef",
    "min_std",
    "max_std",
    "prior_std",
    "temperature",
    "momentum",
    "uncertainty_cost",
    "planner_bf16",
];

/// Overlays one `key=value` (a TOML value, or else a string) onto `table`.
fn overlay_set(table: &mut toml::Table, set: &str) -> anyhow::Result<()> {
    let (key, value) =
        set.split_once('=').with_context(|| format!("--set {set:?} is not key=value"))?;
    let (key, value) = (key.trim(), value.trim());
    let value = parse_table(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_owned()));
    overlay(table, toml::Table::from_iter([(key.to_owned(), value)]), &format!("--set {set}"))
}

/// A typed conversion's error as "config key KEY: what is wrong" (toml puts the key on a line of
/// its own, and names Rust's types).
fn typed(e: toml::de::Error) -> anyhow::Error {
    let text = e.to_string();
    let mut lines = text.lines();
    let what = lines.next().unwrap_or_default();
    let what = ["u32", "u64", "usize"].iter().fold(what.to_owned(), |what, rust| {
        what.replace(&format!("expected {rust}"), "expected a whole number ≥ 0")
    });
    match lines.find_map(|l| l.strip_prefix("in `").and_then(|l| l.strip_suffix('`'))) {
        Some(key) => anyhow::anyhow!("config key {key}: {what}"),
        None => anyhow::anyhow!("{text}"),
    }
}

/// Sets each key of `over` in `base`; a key `base` lacks is an error naming it and `origin`.
fn overlay(base: &mut toml::Table, over: toml::Table, origin: &str) -> anyhow::Result<()> {
    for (key, value) in over {
        let Some(slot) = base.get_mut(&key) else {
            let mut known: Vec<&str> = base.keys().map(String::as_str).collect();
            known.sort();
            anyhow::bail!("{origin}: unknown config key {key:?}; known keys: {}", known.join(", "));
        };
        // Integers may be given where floats are expected (`lr = 1`).
        *slot = match (&*slot, value) {
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (old, new) if std::mem::discriminant(old) != std::mem::discriminant(&new) => {
                anyhow::bail!(
                    "{origin}: config key {key:?} must be a {}, got {new}",
                    old.type_str()
                )
            }
            (_, new) => new,
        };
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offline_eval_freq_defaults_to_eval_freq_and_overrides_it_when_set() {
        let c =
            Config::resolve("xarm/push", Method::Fowm, None, &["eval_freq=250".into()]).unwrap();
        assert_eq!(c.offline_eval_every(), 250);
        let sets = ["eval_freq=250".into(), "offline_eval_freq=1000".into()];
        let c = Config::resolve("xarm/push", Method::Fowm, None, &sets).unwrap();
        assert_eq!((c.offline_eval_every(), c.eval_freq), (1000, 250));
    }

    #[test]
    fn a_value_of_the_wrong_range_names_its_key_in_words() {
        let err = Config::resolve("xarm/reach", Method::Fowm, None, &["img_size=-3".into()]);
        let err = format!("{:#}", err.unwrap_err());
        assert!(
            err.contains(
                "config key img_size: invalid value: integer `-3`, expected a whole number ≥ 0"
            ),
            "{err}"
        );
    }

    #[test]
    fn pi_lr_defaults_to_lr_and_overrides_it_when_set() {
        let c = Config::resolve("xarm/push", Method::Fowm, None, &[]).unwrap();
        assert_eq!(c.policy_lr(), c.lr);
        let c = Config::resolve("xarm/push", Method::Fowm, None, &["pi_lr=1e-3".into()]).unwrap();
        assert_eq!((c.policy_lr(), c.lr), (1e-3, 3e-4));
        let err = Config::resolve("xarm/push", Method::Fowm, None, &["pi_lr=-1".into()]);
        assert!(format!("{:#}", err.unwrap_err()).contains("pi_lr"));
    }

    #[test]
    fn presets_parse_and_overrides_are_checked() {
        for task in fowm_envs::task_ids() {
            Config::resolve(task, Method::Fowm, None, &[])
                .unwrap_or_else(|e| panic!("{task}: {e:#}"));
        }
        let c = Config::resolve(
            "xarm/reach",
            Method::Fowm,
            None,
            &["horizon=3".into(), "lr = 1".into(), "A_scaling=10".into()],
        )
        .unwrap();
        assert_eq!((c.horizon, c.lr, c.a_scaling), (3, 1.0, 10.0));
        let err = format!(
            "{:#}",
            Config::resolve("xarm/reach", Method::Fowm, None, &["horizn=3".into()]).unwrap_err()
        );
        assert!(err.contains("unknown config key \"horizn\"") && err.contains("horizon"), "{err}");
        let err = format!(
            "{:#}",
            Config::resolve("xarm/reach", Method::Fowm, None, &["horizon=fast".into()])
                .unwrap_err()
        );
        assert!(err.contains("\"horizon\" must be a integer"), "{err}");
        let err = format!(
            "{:#}",
            Config::resolve("xarm/reach", Method::Fowm, None, &["expectile=1.5".into()])
                .unwrap_err()
        );
        assert!(err.contains("expectile must be in (0, 1)"), "{err}");
        let err = format!(
            "{:#}",
            Config::resolve("xarm/reach", Method::Fowm, None, &["horizon".into()]).unwrap_err()
        );
        assert!(err.contains("is not key=value"), "{err}");
        let err = format!(
            "{:#}",
            Config::resolve("xarm/reach", Method::Fowm, None, &["policy_steps=6".into()])
                .unwrap_err()
        );
        assert!(err.contains("policy_steps must be at most horizon"), "{err}");
        for bad in ["reward_return_range=-1", "reward_shift=nan"] {
            let err = format!(
                "{:#}",
                Config::resolve("d4rl/hopper", Method::Fowm, None, &[bad.into()]).unwrap_err()
            );
            let key = bad.split('=').next().unwrap();
            assert!(err.contains(&format!("config key {key} must be")), "{bad}: {err}");
        }
    }

    #[test]
    fn method_presets_and_schedules() {
        let tdmpc = Config::resolve("xarm/push", Method::Tdmpc, None, &[]).unwrap();
        let s = tdmpc.schedules();
        assert_eq!((tdmpc.seed_steps, s.std_at(0), s.std_at(12_500)), (5000, 0.5, 0.275));
        assert_eq!((s.horizon_at(0), s.horizon_at(12_500), s.horizon_at(99_999)), (1, 3, 5));
        let iql = Config::resolve("xarm/lift", Method::Iql, None, &[]).unwrap();
        assert_eq!((iql.expectile, iql.a_scaling), (0.95, 10.0));
        // On D4RL, IQL keeps the task presets' values (the IQL paper's).
        let iql = Config::resolve("d4rl/hopper", Method::Iql, None, &[]).unwrap();
        assert_eq!((iql.expectile, iql.a_scaling), (0.7, 3.0));
        let iql = Config::resolve("d4rl/antmaze-medium", Method::Iql, None, &[]).unwrap();
        assert_eq!((iql.expectile, iql.a_scaling), (0.9, 10.0));
        let fowm = Config::resolve("xarm/lift", Method::Fowm, None, &[]).unwrap();
        let s = fowm.schedules();
        assert_eq!((s.std_at(0), s.horizon_at(0), fowm.seed_steps), (0.05, 5, 0));
        let bad =
            Config::resolve("xarm/lift", Method::Fowm, None, &["std_schedule=linear(1, 2)".into()]);
        assert!(format!("{:#}", bad.unwrap_err()).contains("config key std_schedule"));
    }

    #[test]
    fn tdmpc_offline_samples_one_buffer_and_the_others_balanced_batches() {
        for (method, balanced) in [
            (Method::TdmpcOffline, false),
            (Method::Fowm, true),
            (Method::Iql, true),
            (Method::Tdmpc, true),
        ] {
            let c = Config::resolve("xarm/push", method, None, &[]).unwrap();
            assert_eq!(c.balanced_sampling, balanced, "{method}");
        }
    }

    #[test]
    fn the_shift_pad_scales_with_the_image_as_the_originals() {
        let pad = |task: &str, sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            Config::resolve(task, Method::Fowm, None, &sets).unwrap().shift_pad
        };
        assert_eq!(pad("xarm/push", &[]), 4, "int(84 / 21)");
        assert_eq!(Config::default().shift_pad, 4, "the defaults resolve it too");
        assert_eq!(pad("real/xarm7-reach", &[]), 10, "int(224 / 21)");
        assert_eq!(pad("xarm/push", &["img_size=64"]), 3);
        assert_eq!(pad("xarm/push", &["shift_pad=0"]), 0, "an explicit pad stays");
        let err = Config::resolve("xarm/push", Method::Fowm, None, &["shift_pad=-2".into()]);
        assert!(format!("{:#}", err.unwrap_err()).contains("shift_pad must be at least 0"));
    }

    #[test]
    fn resolved_configs_round_trip_through_toml() {
        let c = Config::resolve("xarm/push-sphere", Method::Fowm, None, &["num_samples=64".into()])
            .unwrap();
        let file = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(file.path(), c.to_toml()).unwrap();
        assert_eq!(Config::resolve("xarm/reach", Method::Fowm, Some(file.path()), &[]).unwrap(), c);
    }
}
