//! Collecting datasets: K envs (in-process or remote) run a policy in parallel, and finished
//! episodes are appended in episode order, so the data does not depend on K or on timing.
//!
//! The policies that act without learning live here (the scripted expert, random actions); a
//! trained agent (`checkpoint:PATH`) comes from fowm-agent through [`AgentPolicies`].

use crate::format::Manifest;
use crate::source::{EnvMaker, EnvSource};
use crate::{DatasetWriter, Episode};
use anyhow::Context;
use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{Env, EnvOptions, EnvSpec, Observation, Space};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

/// Which policy produces the data (`--policy`).
#[derive(Clone, Debug, PartialEq)]
pub enum PolicySpec {
    /// The task's scripted expert with Gaussian action noise.
    Scripted { noise: Noise },
    /// Uniform random actions within the action bounds.
    Random,
    /// A trained agent acting as in training, from a checkpoint (needs fowm-agent).
    Checkpoint(String),
}

/// The scripted expert's noise standard deviation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Noise {
    Fixed(f64),
    /// The task's documented σ at which the expert succeeds about half the time (docs/tasks.md).
    Mixed,
}

impl FromStr for PolicySpec {
    type Err = anyhow::Error;

    fn from_str(text: &str) -> anyhow::Result<Self> {
        let usage = "expected scripted, scripted:noise=X (X a number ≥ 0, or `mixed`), random or \
                     checkpoint:PATH (TD-MPC from scratch: `fowm-agent train --method tdmpc \
                     --keep-episodes DIR`)";
        match text.split_once(':') {
            None if text == "scripted" => Ok(PolicySpec::Scripted { noise: Noise::Fixed(0.0) }),
            None if text == "random" => Ok(PolicySpec::Random),
            Some(("scripted", option)) => {
                let value = option.strip_prefix("noise=").with_context(|| {
                    format!("policy {text:?}: unknown option {option:?}; {usage}")
                })?;
                let noise = match value {
                    "mixed" => Noise::Mixed,
                    number => match number.parse::<f64>() {
                        Ok(x) if x.is_finite() && x >= 0.0 => Noise::Fixed(x),
                        _ => anyhow::bail!(
                            "policy {text:?}: noise {number:?} is not a number ≥ 0 or `mixed`"
                        ),
                    },
                };
                Ok(PolicySpec::Scripted { noise })
            }
            Some(("checkpoint", path)) if !path.is_empty() => {
                Ok(PolicySpec::Checkpoint(path.to_owned()))
            }
            _ => anyhow::bail!("unknown policy {text:?}; {usage}"),
        }
    }
}

/// How much to collect.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    Episodes(usize),
    /// Whole episodes until at least this many steps.
    Steps(usize),
}

/// Everything a collection needs.
#[derive(Clone, Debug)]
pub struct CollectPlan {
    pub task: String,
    pub options: EnvOptions,
    pub policy: String,
    pub seed: u64,
    pub target: Target,
    pub envs: usize,
    pub source: EnvSource,
    /// The command line, recorded in the manifest.
    pub command: String,
}

/// A policy that acts in an env; reseeded for every episode from the run seed and the episode
/// index, so the data does not depend on which worker ran which episode.
pub trait Policy: Send {
    /// Resets the policy for a new episode.
    fn start_episode(&mut self, seed: u64);
    /// The action for `obs`, the env's latest observation.
    fn act(&mut self, env: &mut dyn Env, obs: &Observation) -> anyhow::Result<Vec<f32>>;
}

/// Trained agents as collection policies (`checkpoint:PATH`), provided by fowm-agent.
pub trait AgentPolicies: Sync {
    /// Fails unless the agent at `checkpoint` observes what `plan` records.
    fn check(&self, checkpoint: &Path, plan: &CollectPlan) -> anyhow::Result<()>;
    /// One worker's copy of the agent, acting as in training (with exploration noise).
    fn load(&self, checkpoint: &Path) -> anyhow::Result<Box<dyn Policy>>;
}

/// The task's scripted expert with Gaussian action noise.
struct Scripted {
    noise: f64,
    expert: ScriptedExpert,
}

impl Policy for Scripted {
    fn start_episode(&mut self, seed: u64) {
        self.expert = ScriptedExpert::new(self.noise, seed);
    }

    fn act(&mut self, env: &mut dyn Env, _obs: &Observation) -> anyhow::Result<Vec<f32>> {
        Ok(self.expert.perturb(env.expert_action()?))
    }
}

/// Uniform random actions within the action bounds.
struct Random(ChaCha8Rng);

impl Policy for Random {
    fn start_episode(&mut self, seed: u64) {
        self.0 = ChaCha8Rng::seed_from_u64(seed);
    }

    fn act(&mut self, env: &mut dyn Env, _obs: &Observation) -> anyhow::Result<Vec<f32>> {
        random_action(env.spec(), &mut self.0)
    }
}

/// One worker's policy for `spec` (`noise`: the scripted expert's resolved σ).
fn worker_policy(
    spec: &PolicySpec,
    noise: f64,
    agents: Option<&dyn AgentPolicies>,
) -> anyhow::Result<Box<dyn Policy>> {
    Ok(match spec {
        PolicySpec::Scripted { .. } => {
            Box::new(Scripted { noise, expert: ScriptedExpert::new(noise, 0) })
        }
        PolicySpec::Random => Box::new(Random(ChaCha8Rng::seed_from_u64(0))),
        PolicySpec::Checkpoint(path) => agents_for(agents)?.load(Path::new(path))?,
    })
}

fn agents_for(agents: Option<&dyn AgentPolicies>) -> anyhow::Result<&dyn AgentPolicies> {
    agents.context(
        "checkpoint policies run a trained agent: use `fowm-agent collect` (fowm-data has no \
         libtorch)",
    )
}

/// A uniformly random action within the bounds of `spec`'s (Box) action space.
pub fn random_action(spec: &fowm_envs::EnvSpec, rng: &mut impl Rng) -> anyhow::Result<Vec<f32>> {
    let Space::Box(space) = &spec.action_space else {
        anyhow::bail!("the action space is not a Box")
    };
    Ok((0..space.element_count())
        .map(|i| {
            let (lo, hi) = space.bounds(i);
            rng.random_range(lo..=hi) as f32
        })
        .collect())
}

/// What a new dataset records about how it was made.
pub struct Provenance<'a> {
    pub task: &'a str,
    pub options: &'a EnvOptions,
    pub policy: &'a str,
    /// The command line.
    pub command: &'a str,
    pub seed: u64,
}

/// A new dataset's manifest, from an env's `first` observation and its action bounds.
pub fn new_manifest(
    spec: &EnvSpec,
    first: &Observation,
    plan: &Provenance,
) -> anyhow::Result<Manifest> {
    let Space::Box(actions) = &spec.action_space else {
        anyhow::bail!("the action space is not a Box")
    };
    let bounds = |f: fn((f64, f64)) -> f64| {
        (0..actions.element_count()).map(|i| f(actions.bounds(i)) as f32).collect()
    };
    Ok(Manifest::new(
        plan.task,
        plan.options,
        Episode::field_specs(first),
        bounds(|b| b.0),
        bounds(|b| b.1),
        plan.policy,
        plan.command,
        plan.seed,
    ))
}

/// The env seed of episode `index`: consecutive from the run seed.
pub fn episode_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_add(index as u64)
}

/// The policy's seed for episode `index`, distinct from the env's.
fn policy_seed(seed: u64, index: usize) -> u64 {
    episode_seed(seed, index).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED
}

/// Runs one episode from `reset(seed)` to its end.
fn run_episode(env: &mut dyn Env, policy: &mut dyn Policy, seed: u64) -> anyhow::Result<Episode> {
    let mut obs = env.reset(Some(seed))?.obs;
    let mut episode = Episode::start(&obs)?;
    loop {
        let action = policy.act(env, &obs)?;
        let outcome = env.step(&action)?;
        episode.push(&action, &outcome)?;
        if outcome.terminated || outcome.truncated {
            return Ok(episode);
        }
        obs = outcome.obs;
    }
}

/// What [`collect`] reports as it goes.
pub struct Progress {
    pub episodes: usize,
    pub steps: usize,
    pub successes: usize,
    pub elapsed_seconds: f64,
}

/// Collects into `out` (a new dataset, or with `resume` the one there), reporting after every
/// appended episode; returns the final manifest.
///
/// `agents` runs `checkpoint:PATH` policies; without it they are refused.
pub fn collect(
    plan: &CollectPlan,
    out: &Path,
    resume: bool,
    agents: Option<&dyn AgentPolicies>,
    mut report: impl FnMut(&Progress),
) -> anyhow::Result<Manifest> {
    let policy: PolicySpec = plan.policy.parse()?;
    anyhow::ensure!(plan.envs >= 1, "--envs must be at least 1");
    plan.options.validate().map_err(|e| anyhow::anyhow!("{}", e.message))?;
    let noise = match policy {
        PolicySpec::Scripted { noise: Noise::Fixed(x) } => x,
        PolicySpec::Scripted { noise: Noise::Mixed } => {
            let mut probe = fowm_envs::make_xarm(&plan.task)?;
            probe.sim_mut().expert_hold_steps = plan.options.action_repeat;
            probe.mixed_quality_noise()
        }
        _ => 0.0,
    };
    if let PolicySpec::Checkpoint(path) = &policy {
        agents_for(agents)?.check(Path::new(path), plan)?;
    }
    let maker = EnvMaker::connect(&plan.source)?;
    let mut envs = maker.make_spread(&plan.task, &plan.options, plan.envs)?;
    let mut writer = if resume {
        let writer = DatasetWriter::resume(out)?;
        same_collection(writer.manifest(), plan)?;
        writer
    } else {
        let provenance = Provenance {
            task: &plan.task,
            options: &plan.options,
            policy: &plan.policy,
            command: &plan.command,
            seed: plan.seed,
        };
        let first = envs[0].reset(Some(plan.seed))?.obs;
        DatasetWriter::create(out, new_manifest(envs[0].spec(), &first, &provenance)?)?
    };
    let done = |m: &Manifest| match plan.target {
        Target::Episodes(n) => m.episodes >= n,
        Target::Steps(n) => m.steps >= n,
    };
    let started = Instant::now();
    let first_index = writer.manifest().episodes;
    let last_index = match plan.target {
        Target::Episodes(n) => n,
        Target::Steps(_) => usize::MAX,
    };
    let next = AtomicUsize::new(first_index);
    let stop = AtomicBool::new(done(writer.manifest()));
    let (send, receive) = mpsc::channel::<(usize, anyhow::Result<Episode>)>();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        for env in &mut envs {
            let (send, next, stop, policy, maker) = (send.clone(), &next, &stop, &policy, &maker);
            scope.spawn(move || {
                let mut worker_policy = match worker_policy(policy, noise, agents) {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = send.send((next.load(Ordering::Relaxed), Err(e)));
                        return;
                    }
                };
                while !stop.load(Ordering::Relaxed) {
                    let index = next.fetch_add(1, Ordering::Relaxed);
                    if index >= last_index {
                        break;
                    }
                    // An episode whose server went away is run again, from its seed, on an env
                    // made again on another server: only unfinished episodes are lost.
                    let mut attempts = 0;
                    let episode = loop {
                        worker_policy.start_episode(policy_seed(plan.seed, index));
                        let episode = run_episode(
                            env.as_mut(),
                            worker_policy.as_mut(),
                            episode_seed(plan.seed, index),
                        );
                        match episode {
                            Err(e) if attempts < 3 && EnvMaker::server_gone(&e) => {
                                attempts += 1;
                                tracing::warn!(
                                    episode = index,
                                    "the env's server is gone ({e:#}): making it again elsewhere"
                                );
                                match maker.make(&plan.task, &plan.options) {
                                    Ok(new) => *env = new,
                                    Err(e) => break Err(e),
                                }
                            }
                            other => break other,
                        }
                    }
                    .with_context(|| {
                        format!("episode {index} (seed {})", episode_seed(plan.seed, index))
                    });
                    if send.send((index, episode)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(send);
        let result = (|| {
            let mut pending = BTreeMap::new();
            let mut to_write = first_index;
            while !done(writer.manifest()) {
                let Ok((index, episode)) = receive.recv() else { break };
                pending.insert(index, episode?);
                while let Some(episode) = pending.remove(&to_write) {
                    writer.append(episode)?;
                    to_write += 1;
                    let m = writer.manifest();
                    report(&Progress {
                        episodes: m.episodes,
                        steps: m.steps,
                        successes: m.successes,
                        elapsed_seconds: started.elapsed().as_secs_f64(),
                    });
                    if done(m) {
                        break;
                    }
                }
            }
            Ok(())
        })();
        stop.store(true, Ordering::Relaxed);
        drop(receive);
        result
    })?;
    for env in &mut envs {
        let _ = env.close();
    }
    Ok(writer.manifest().clone())
}

/// A resumed collection must continue the same recipe: task, observations and policy.
fn same_collection(manifest: &Manifest, plan: &CollectPlan) -> anyhow::Result<()> {
    let requested = [
        ("task", plan.task.clone(), manifest.task.clone()),
        ("--obs", plan.options.obs.name().to_owned(), manifest.obs_mode.name().to_owned()),
        ("--image-size", plan.options.image_size.to_string(), manifest.image_size.to_string()),
        (
            "--action-repeat",
            plan.options.action_repeat.to_string(),
            manifest.action_repeat.to_string(),
        ),
        ("--policy", plan.policy.clone(), manifest.source_policy.clone()),
        ("--seed", plan.seed.to_string(), manifest.seed.to_string()),
    ];
    for (flag, asked, recorded) in requested {
        anyhow::ensure!(
            asked == recorded,
            "cannot resume: {flag} is {asked:?}, the dataset was collected with {recorded:?}"
        );
    }
    Ok(())
}
