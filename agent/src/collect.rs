//! Collecting datasets: K envs (in-process or remote) run a policy in parallel, and finished
//! episodes are appended in episode order, so the data does not depend on K or on timing.

use crate::config::Config;
use crate::dataset::{format, DatasetWriter, Episode, Manifest};
use crate::learner::Learner;
use crate::trainer::Actor;
use anyhow::Context;
use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{Env, EnvOptions, Space};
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
    /// A trained agent's planner, from a checkpoint.
    Checkpoint(String),
    /// The paper's recipe: TD-MPC trained from scratch, keeping its first replay-buffer steps.
    TdmpcScratch,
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
        let usage = "expected scripted, scripted:noise=X (X a number ≥ 0, or `mixed`), random, checkpoint:PATH or tdmpc-scratch";
        match text.split_once(':') {
            None if text == "scripted" => Ok(PolicySpec::Scripted { noise: Noise::Fixed(0.0) }),
            None if text == "random" => Ok(PolicySpec::Random),
            None if text == "tdmpc-scratch" => Ok(PolicySpec::TdmpcScratch),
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

/// Where the envs run.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvSource {
    InProcess,
    /// A fowm server reached through a zenoh endpoint, in a namespace, optionally with a native
    /// zenoh config file (credentials, TLS).
    Remote {
        endpoint: String,
        namespace: String,
        zenoh_config: Option<std::path::PathBuf>,
    },
}

/// Everything `fowm-agent collect` needs.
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
    /// Config overrides (`--set key=value`) for the agent that tdmpc-scratch trains.
    pub sets: Vec<String>,
}

/// The client session for `source` (none for in-process envs).
pub fn connect(source: &EnvSource) -> anyhow::Result<Option<fowm_client::Client>> {
    match source {
        EnvSource::Remote { endpoint, namespace, zenoh_config } => {
            let options = fowm_client::SessionOptions {
                zenoh_config: zenoh_config.clone(),
                ..fowm_client::SessionOptions::connect_to(endpoint)
            };
            Ok(Some(
                fowm_client::Client::open(&options, namespace)
                    .with_context(|| format!("cannot reach a fowm server at {endpoint}"))?,
            ))
        }
        EnvSource::InProcess => Ok(None),
    }
}

/// Makes one env of `task` where `source` says.
pub fn make_env(
    task: &str,
    options: &EnvOptions,
    source: &EnvSource,
    client: Option<&fowm_client::Client>,
) -> anyhow::Result<Box<dyn Env>> {
    match (source, client) {
        (EnvSource::Remote { endpoint, .. }, Some(client)) => Ok(Box::new(
            client
                .make_with(None, task, options)
                .with_context(|| format!("cannot make {task} on the server at {endpoint}"))?,
        )),
        _ => fowm_envs::make_with(task, options).with_context(|| format!("cannot make {task}")),
    }
}

/// A worker's policy; reseeded for every episode from the run seed and the episode index.
enum Policy {
    Scripted {
        noise: f64,
        expert: ScriptedExpert,
    },
    Random(ChaCha8Rng),
    /// A trained agent acting as in training: planning (or its policy) with exploration noise.
    Agent {
        learner: Box<Learner>,
        actor: Actor,
        rng: ChaCha8Rng,
    },
}

impl Policy {
    fn new(spec: &PolicySpec, noise: f64) -> anyhow::Result<Self> {
        match spec {
            PolicySpec::Scripted { .. } => {
                Ok(Policy::Scripted { noise, expert: ScriptedExpert::new(noise, 0) })
            }
            PolicySpec::Random => Ok(Policy::Random(ChaCha8Rng::seed_from_u64(0))),
            PolicySpec::Checkpoint(path) => {
                let (_, config, learner) =
                    crate::trainer::load_agent(Path::new(path), tch::Device::Cpu)?;
                let actor = Actor::new(learner.method, &config);
                Ok(Policy::Agent {
                    learner: Box::new(learner),
                    actor,
                    rng: ChaCha8Rng::seed_from_u64(0),
                })
            }
            PolicySpec::TdmpcScratch => anyhow::bail!(
                "tdmpc-scratch trains an agent: it is collected by collect_tdmpc_scratch"
            ),
        }
    }

    fn start_episode(&mut self, seed: u64) {
        match self {
            Policy::Scripted { noise, expert } => *expert = ScriptedExpert::new(*noise, seed),
            Policy::Random(rng) => *rng = ChaCha8Rng::seed_from_u64(seed),
            Policy::Agent { actor, rng, .. } => {
                *rng = ChaCha8Rng::seed_from_u64(seed);
                tch::manual_seed(seed as i64);
                actor.reset();
            }
        }
    }

    fn act(&mut self, env: &mut dyn Env, obs: &fowm_envs::Observation) -> anyhow::Result<Vec<f32>> {
        match self {
            Policy::Scripted { expert, .. } => Ok(expert.perturb(env.expert_action()?)),
            Policy::Random(rng) => random_action(env.spec(), rng),
            Policy::Agent { learner, actor, rng } => actor.act(learner, obs, true, rng),
        }
    }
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

/// A new dataset's manifest for `plan`, from `env`'s first observation (reset with the run seed)
/// and its action bounds.
fn new_manifest(env: &mut dyn Env, plan: &CollectPlan) -> anyhow::Result<Manifest> {
    let first = env.reset(Some(plan.seed))?.obs;
    let Space::Box(actions) = &env.spec().action_space else {
        anyhow::bail!("the action space is not a Box")
    };
    let bounds = |f: fn((f64, f64)) -> f64| {
        (0..actions.element_count()).map(|i| f(actions.bounds(i)) as f32).collect()
    };
    Ok(Manifest::new(
        &plan.task,
        &plan.options,
        Episode::field_specs(&first),
        bounds(|b| b.0),
        bounds(|b| b.1),
        &plan.policy,
        &plan.command,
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
fn run_episode(env: &mut dyn Env, policy: &mut Policy, seed: u64) -> anyhow::Result<Episode> {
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
pub fn collect(
    plan: &CollectPlan,
    out: &Path,
    resume: bool,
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
    if policy == PolicySpec::TdmpcScratch {
        return collect_tdmpc_scratch(plan, out, resume, report);
    }
    if let PolicySpec::Checkpoint(path) = &policy {
        same_observations(Path::new(path), plan)?;
    }
    let client = connect(&plan.source)?;
    let mut envs = (0..plan.envs)
        .map(|_| make_env(&plan.task, &plan.options, &plan.source, client.as_ref()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut writer = if resume {
        let writer = DatasetWriter::resume(out)?;
        same_collection(writer.manifest(), plan)?;
        writer
    } else {
        DatasetWriter::create(out, new_manifest(envs[0].as_mut(), plan)?)?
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
            let (send, next, stop, policy) = (send.clone(), &next, &stop, &policy);
            scope.spawn(move || {
                let mut worker_policy = match Policy::new(policy, noise) {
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
                    worker_policy.start_episode(policy_seed(plan.seed, index));
                    let episode = run_episode(
                        env.as_mut(),
                        &mut worker_policy,
                        episode_seed(plan.seed, index),
                    )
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

/// A checkpoint's agent must observe what the collection records.
fn same_observations(checkpoint: &Path, plan: &CollectPlan) -> anyhow::Result<()> {
    let (info, config, _) = crate::trainer::load_agent(checkpoint, tch::Device::Cpu)?;
    let mode = format::obs_mode_name(plan.options.obs);
    anyhow::ensure!(
        info.obs_mode == mode && config.action_repeat == plan.options.action_repeat,
        "the agent in {} observes {} at action repeat {}; this collection asks for {mode} at {} (pass --obs and --action-repeat to match)",
        checkpoint.display(),
        info.obs_mode,
        config.action_repeat,
        plan.options.action_repeat
    );
    Ok(())
}

/// The paper's recipe: trains TD-MPC from scratch on the task (the run in `out/tdmpc`) and keeps
/// its first episodes, as its replay buffer received them, until the target is met.
fn collect_tdmpc_scratch(
    plan: &CollectPlan,
    out: &Path,
    resume: bool,
    mut report: impl FnMut(&Progress),
) -> anyhow::Result<Manifest> {
    anyhow::ensure!(!resume, "--resume is not supported for tdmpc-scratch (it retrains the agent); collect into a new --out");
    anyhow::ensure!(plan.envs == 1, "tdmpc-scratch trains one agent on one env: pass --envs 1");
    let mut config = Config::resolve(&plan.task, None, &plan.sets)?;
    config.action_repeat = plan.options.action_repeat;
    config.img_size = plan.options.image_size;
    // An in-process env of the task gives the episode length and the manifest's fields.
    let mut probe = make_env(&plan.task, &plan.options, &EnvSource::InProcess, None)?;
    let episode_steps = probe.spec().max_episode_steps as usize;
    config.train_steps = match plan.target {
        Target::Episodes(n) => n * episode_steps,
        Target::Steps(n) => n.div_ceil(episode_steps) * episode_steps,
    };
    let mut writer = DatasetWriter::create(out, new_manifest(probe.as_mut(), plan)?)?;
    drop(probe);
    let options = crate::trainer::TrainOptions {
        task: plan.task.clone(),
        method: crate::learner::Method::Tdmpc,
        dataset: None,
        out: out.join("tdmpc"),
        config,
        seed: plan.seed,
        device: tch::Device::Cpu,
        source: plan.source.clone(),
        obs: plan.options.obs,
        resume: false,
        progress: false,
    };
    let started = Instant::now();
    crate::trainer::train_with(&options, &mut |episode| {
        if episode.is_finished() {
            writer.append(episode.clone())?;
            let m = writer.manifest();
            report(&Progress {
                episodes: m.episodes,
                steps: m.steps,
                successes: m.successes,
                elapsed_seconds: started.elapsed().as_secs_f64(),
            });
        }
        Ok(())
    })?;
    Ok(writer.manifest().clone())
}

/// A resumed collection must continue the same recipe: task, observations and policy.
fn same_collection(manifest: &Manifest, plan: &CollectPlan) -> anyhow::Result<()> {
    let requested = [
        ("task", plan.task.clone(), manifest.task.clone()),
        ("--obs", format::obs_mode_name(plan.options.obs).to_owned(), manifest.obs_mode.clone()),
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
