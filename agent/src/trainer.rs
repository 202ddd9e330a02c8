//! The trainer: an offline phase (updates on the dataset) then an online phase (episodes collected
//! by planning, one update per agent step, balanced batches), with periodic evaluation, a console
//! progress line, metrics and evaluation CSVs, checkpoints and a learning-curve PNG in the run
//! folder.

use crate::collect::{make_env, EnvSource};
use crate::config::Config;
use crate::dataset::{format::write_atomically, Dataset, Episode, FieldSpec};
use crate::learner::{Learner, Method, UpdateMetrics};
use crate::model::{ObsBatch, ObsSpec, Told};
use crate::planner::Planner;
use crate::replay::{sample_balanced, Layout, ReplayBuffer, StoredEpisode};
use anyhow::Context;
use fowm_envs::{Env, EnvOptions, InfoValue, ObsMode, Observation, Space};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Tensor};

/// What a run is, besides its hyperparameters (RUN/run.toml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    pub task: String,
    pub method: String,
    pub dataset: Option<PathBuf>,
    pub seed: u64,
    pub obs_mode: String,
    pub observations: BTreeMap<String, FieldSpec>,
    pub action_dim: i64,
}

/// `fowm-agent train`'s inputs.
pub struct TrainOptions {
    pub task: String,
    pub method: Method,
    pub dataset: Option<PathBuf>,
    pub out: PathBuf,
    pub config: Config,
    pub seed: u64,
    pub device: Device,
    pub source: EnvSource,
    /// Observations when there is no dataset to take them from (TD-MPC from scratch).
    pub obs: ObsMode,
    pub resume: bool,
    /// Print the progress line.
    pub progress: bool,
}

/// One evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluation {
    pub episode_reward: f64,
    pub success_rate: f64,
}

/// The run's evaluations, as in RUN/eval.csv.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    /// (update step, env step, phase, evaluation)
    pub evaluations: Vec<(usize, usize, String, Evaluation)>,
}

/// Progress counters saved in checkpoints.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Counters {
    offline_updates: usize,
    online_steps: usize,
    episodes: usize,
}

/// The device to train on: `cuda` needs a CUDA build of libtorch and a GPU.
pub fn device(name: &str) -> anyhow::Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => {
            anyhow::ensure!(
                tch::Cuda::is_available(),
                "--device cuda: no CUDA device is available to libtorch"
            );
            Ok(Device::Cuda(0))
        }
        other => anyhow::bail!("unknown device {other:?}; expected cpu or cuda"),
    }
}

/// Observations of one env step as a batch of one.
pub fn obs_batch(obs: &Observation, device: Device) -> anyhow::Result<ObsBatch> {
    let state = match obs.get("state") {
        Some(a) => Some(Tensor::from_slice(&a.to_f32_vec()).unsqueeze(0).to_device(device)),
        None => None,
    };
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

/// The env options a run's agent was trained with.
pub fn env_options(info: &RunInfo, config: &Config) -> EnvOptions {
    let obs = match info.obs_mode.as_str() {
        "rgb" => ObsMode::Rgb,
        "all" => ObsMode::All,
        _ => ObsMode::State,
    };
    EnvOptions {
        obs,
        image_size: config.img_size,
        action_repeat: config.action_repeat,
        frame_stack: 1,
    }
}

/// How an agent acts: planning (with the method's λ) or its policy (IQL). With `planner_bf16`
/// it plans with a bfloat16 copy of the model, refreshed whenever the model has been updated.
pub struct Actor {
    pub planner: Option<Planner>,
    pub min_std: f64,
    bf16: bool,
    /// The bfloat16 copy and the update count it was taken at.
    planning_copy: Option<(Told, usize)>,
}

impl Actor {
    pub fn new(method: Method, config: &Config) -> Self {
        Self {
            planner: method.plans().then(|| Planner::new(config, method.uncertainty_cost(config))),
            min_std: config.min_std,
            bf16: config.planner_bf16,
            planning_copy: None,
        }
    }

    pub fn reset(&mut self) {
        if let Some(p) = &mut self.planner {
            p.reset();
        }
    }

    pub fn act(
        &mut self,
        learner: &Learner,
        obs: &Observation,
        explore: bool,
        rng: &mut impl Rng,
    ) -> anyhow::Result<Vec<f32>> {
        let batch = obs_batch(obs, learner.model.vs.device())?;
        if self.bf16 && self.planner.is_some() {
            match &mut self.planning_copy {
                Some((copy, at)) if *at == learner.updates => {}
                Some((copy, at)) => {
                    learner.model.copy_weights_into(copy);
                    *at = learner.updates;
                }
                None => {
                    self.planning_copy =
                        Some((learner.model.copy_in(tch::Kind::BFloat16)?, learner.updates))
                }
            }
        }
        Ok(match (&mut self.planner, &self.planning_copy) {
            (Some(planner), Some((copy, _))) => planner.plan(copy, &batch, explore, rng),
            (Some(planner), None) => planner.plan(&learner.model, &batch, explore, rng),
            (None, _) => learner.policy_action(&batch, if explore { self.min_std } else { 0.0 }),
        })
    }
}

/// Runs `episodes` evaluation episodes (seeds 1 000 000 + i, no exploration).
pub fn evaluate(
    env: &mut dyn Env,
    learner: &Learner,
    actor: &mut Actor,
    episodes: usize,
    rng: &mut impl Rng,
) -> anyhow::Result<Evaluation> {
    let (mut total_reward, mut successes) = (0.0, 0);
    for i in 0..episodes {
        let mut obs = env.reset(Some(1_000_000 + i as u64))?.obs;
        actor.reset();
        loop {
            let action = actor.act(learner, &obs, false, rng)?;
            let step = env.step(&action)?;
            total_reward += step.reward;
            obs = step.obs;
            if step.terminated || step.truncated {
                successes +=
                    matches!(step.info.get("is_success"), Some(InfoValue::Bool(true))) as usize;
                break;
            }
        }
    }
    let n = episodes.max(1) as f64;
    Ok(Evaluation { episode_reward: total_reward / n, success_rate: successes as f64 / n })
}

/// The buffer layout of observation fields and an action size.
fn layout(fields: &BTreeMap<String, FieldSpec>, action_dim: usize) -> Layout {
    Layout {
        state_dim: fields.get("state").map_or(0, FieldSpec::row_len),
        rgb_shape: fields.get("rgb").map(|f| [f.shape[0], f.shape[1], f.shape[2]]),
        action_dim,
    }
}

/// Builds a learner (online model and target) for `info` and `config`.
pub fn build_learner(
    info: &RunInfo,
    method: Method,
    config: &Config,
    device: Device,
) -> anyhow::Result<Learner> {
    let spec = ObsSpec::from_fields(&info.observations)?;
    tch::manual_seed(info.seed as i64);
    let model = Told::new(&spec, info.action_dim, config, device)?;
    let target = Told::new(&spec, info.action_dim, config, device)?;
    Ok(Learner::new(method, config.clone(), model, target, info.seed))
}

/// Writes the checkpoint: model, target, both optimisers and the counters, atomically.
fn save_checkpoint(dir: &Path, learner: &Learner, counters: Counters) -> anyhow::Result<()> {
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (prefix, model) in [("model", &learner.model), ("target", &learner.target)] {
        named.extend(model.vs.variables().into_iter().map(|(n, t)| (format!("{prefix}.{n}"), t)));
    }
    named.extend(learner.model_optim.state("optim.model"));
    named.extend(learner.pi_optim.state("optim.pi"));
    let values =
        [counters.offline_updates, counters.online_steps, counters.episodes, learner.updates]
            .map(|v| v as i64);
    named.push(("counters".into(), Tensor::from_slice(&values)));
    let temporary = dir.join(".checkpoint.safetensors.tmp");
    let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::write_safetensors(&refs, &temporary).context("cannot write the checkpoint")?;
    std::fs::rename(&temporary, dir.join("checkpoint.safetensors"))
        .context("cannot replace the checkpoint")?;
    Ok(())
}

/// Loads a checkpoint into `learner`; returns its counters.
fn load_checkpoint(path: &Path, learner: &mut Learner) -> anyhow::Result<Counters> {
    let saved: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?
        .into_iter()
        .collect();
    for (prefix, model) in [("model", &mut learner.model), ("target", &mut learner.target)] {
        tch::no_grad(|| -> anyhow::Result<()> {
            for (name, mut t) in model.vs.variables() {
                let key = format!("{prefix}.{name}");
                let value = saved.get(&key).with_context(|| {
                    format!("{}: lacks {key} (another model shape?)", path.display())
                })?;
                anyhow::ensure!(
                    value.size() == t.size(),
                    "{}: {key} has shape {:?}, the model {:?}",
                    path.display(),
                    value.size(),
                    t.size()
                );
                t.copy_(value);
            }
            Ok(())
        })?;
    }
    learner.model_optim.load_state("optim.model", &saved)?;
    learner.pi_optim.load_state("optim.pi", &saved)?;
    let counters = saved.get("counters").context("the checkpoint lacks counters")?;
    let c: Vec<i64> = Vec::<i64>::try_from(counters).context("counters")?;
    anyhow::ensure!(c.len() == 4, "the checkpoint's counters are malformed");
    learner.updates = c[3] as usize;
    Ok(Counters {
        offline_updates: c[0] as usize,
        online_steps: c[1] as usize,
        episodes: c[2] as usize,
    })
}

/// Loads a trained agent from a checkpoint in a run folder (with its config.toml and run.toml).
pub fn load_agent(checkpoint: &Path, device: Device) -> anyhow::Result<(RunInfo, Config, Learner)> {
    let dir = checkpoint.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (info, config) = read_run(dir)?;
    let method: Method = info.method.parse()?;
    let mut learner = build_learner(&info, method, &config, device)?;
    load_checkpoint(checkpoint, &mut learner)?;
    Ok((info, config, learner))
}

fn read_run(dir: &Path) -> anyhow::Result<(RunInfo, Config)> {
    let read = |name: &str| {
        std::fs::read_to_string(dir.join(name))
            .with_context(|| format!("cannot read {}", dir.join(name).display()))
    };
    let info: RunInfo = toml::from_str(&read("run.toml")?)
        .with_context(|| format!("{}/run.toml", dir.display()))?;
    let config =
        Config::from_toml(&read("config.toml")?, &format!("{}/config.toml", dir.display()))?;
    Ok((info, config))
}

/// Appends lines to a CSV file, writing its header first when it is new.
struct Csv(std::fs::File);

impl Csv {
    fn open(path: &Path, header: &str) -> anyhow::Result<Self> {
        let new = !path.exists();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        if new {
            writeln!(file, "{header}")?;
        }
        Ok(Self(file))
    }

    fn row(&mut self, line: &str) -> anyhow::Result<()> {
        writeln!(self.0, "{line}")?;
        self.0.flush()?;
        Ok(())
    }
}

/// The console progress line.
struct ProgressLine {
    enabled: bool,
    started: Instant,
    last: Instant,
}

impl ProgressLine {
    fn show(&mut self, phase: &str, done: usize, total: usize, rate_unit: &str, note: &str) {
        if !self.enabled || (self.last.elapsed().as_secs_f64() < 0.5 && done < total) {
            return;
        }
        self.last = Instant::now();
        let seconds = self.started.elapsed().as_secs_f64();
        let rate = done as f64 / seconds.max(1e-9);
        let eta = if rate > 0.0 { (total.saturating_sub(done)) as f64 / rate } else { 0.0 };
        let width = 24;
        let filled = (width * done) / total.max(1);
        eprint!(
            "\r{phase:7} [{}{}] {done}/{total} {rate:.1} {rate_unit}/s ETA {:.0}s {note}   ",
            "#".repeat(filled),
            "-".repeat(width - filled),
            eta
        );
        let _ = std::io::stderr().flush();
    }

    fn finish(&mut self) {
        if self.enabled {
            eprintln!();
        }
        self.started = Instant::now();
    }
}

/// Trains as `options` say; returns the evaluations.
pub fn train(options: &TrainOptions) -> anyhow::Result<Summary> {
    train_with(options, &mut |_| Ok(()))
}

/// As [`train`], handing every online episode to `on_episode` as it ends (tdmpc-scratch
/// collection keeps them as a dataset).
pub fn train_with(
    options: &TrainOptions,
    on_episode: &mut dyn FnMut(&Episode) -> anyhow::Result<()>,
) -> anyhow::Result<Summary> {
    crate::runtime::keep_freed_memory();
    let out = &options.out;
    let method = options.method;
    let (info, config) = if options.resume {
        read_run(out).context("cannot resume")?
    } else {
        anyhow::ensure!(
            !out.join("run.toml").exists(),
            "{} already holds a run: pass --resume to continue it, or choose another --out",
            out.display()
        );
        (run_info(options)?, options.config.clone())
    };
    anyhow::ensure!(
        info.method == method.name() && info.task == options.task,
        "cannot resume: the run in {} is {} on {}",
        out.display(),
        info.method,
        info.task
    );
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    write_atomically(&out.join("config.toml"), config.to_toml().as_bytes())?;
    write_atomically(
        &out.join("run.toml"),
        toml::to_string(&info).expect("run info serialises").as_bytes(),
    )?;

    let dataset = match (&info.dataset, method.uses_offline_data()) {
        (Some(path), true) => Some(Dataset::open(path)?),
        (None, true) => anyhow::bail!("--method {} needs --dataset", method.name()),
        (_, false) => None,
    };
    let client = crate::collect::connect(&options.source)?;
    let mut env =
        make_env(&info.task, &env_options(&info, &config), &options.source, client.as_ref())?;
    let probe = env.reset(Some(info.seed))?.obs;
    anyhow::ensure!(
        Episode::field_specs(&probe) == info.observations,
        "the env's observations {:?} differ from the run's {:?}",
        Episode::field_specs(&probe),
        info.observations
    );

    let mut learner = build_learner(&info, method, &config, options.device)?;
    let mut counters = Counters::default();
    let checkpoint = out.join("checkpoint.safetensors");
    if options.resume && checkpoint.exists() {
        counters = load_checkpoint(&checkpoint, &mut learner)?;
    }
    let layout = layout(&info.observations, info.action_dim as usize);
    let mut offline = match &dataset {
        Some(d) => Some(ReplayBuffer::from_dataset(d, layout, config.horizon, config.per_alpha)?),
        None => None,
    };
    let mut online =
        ReplayBuffer::new(layout, config.horizon, config.per_alpha, Some(config.buffer_size));
    let mut rng = ChaCha8Rng::seed_from_u64(info.seed ^ 0xF0F0);
    let mut actor = Actor::new(method, &config);
    let mut metrics = Csv::open(
        &out.join("metrics.csv"),
        &format!("step,env_step,phase,episode_reward,episode_success,{}", UpdateMetrics::COLUMNS),
    )?;
    let mut evals =
        Csv::open(&out.join("eval.csv"), "step,env_step,phase,episode_reward,episode_success")?;
    let mut summary = Summary::default();
    let mut progress =
        ProgressLine { enabled: options.progress, started: Instant::now(), last: Instant::now() };
    let env_steps = |c: &Counters| c.online_steps * config.action_repeat as usize;
    let mut record_eval = |step: usize,
                           env_step: usize,
                           phase: &str,
                           e: Evaluation,
                           summary: &mut Summary|
     -> anyhow::Result<()> {
        evals.row(&format!(
            "{step},{env_step},{phase},{:.4},{:.4}",
            e.episode_reward, e.success_rate
        ))?;
        summary.evaluations.push((step, env_step, phase.to_owned(), e));
        Ok(())
    };

    // Offline phase.
    let offline_steps = if offline.is_some() { config.offline_steps } else { 0 };
    if counters.offline_updates == 0 && counters.online_steps == 0 && offline_steps > 0 {
        let e = evaluate(env.as_mut(), &learner, &mut actor, config.eval_episodes, &mut rng)?;
        record_eval(0, 0, "offline", e, &mut summary)?;
    }
    let mut note = String::new();
    while counters.offline_updates < offline_steps {
        let batch = sample_balanced(
            offline.as_ref(),
            None,
            config.batch_size,
            1.0,
            config.per_beta,
            options.device,
            &mut rng,
        )?;
        let (m, priorities) = learner.update(&batch);
        if let Some(buffer) = offline.as_mut() {
            buffer.update_priorities(&batch.parts[0].0, &priorities);
        }
        counters.offline_updates += 1;
        let step = counters.offline_updates;
        if step % 100 == 0 || step == offline_steps {
            metrics.row(&format!("{step},0,offline,,,{}", m.csv()))?;
        }
        if step % config.eval_freq == 0 || step == offline_steps {
            let e = evaluate(env.as_mut(), &learner, &mut actor, config.eval_episodes, &mut rng)?;
            record_eval(step, 0, "offline", e, &mut summary)?;
            note = format!("success {:.0} %", 100.0 * e.success_rate);
            save_checkpoint(out, &learner, counters)?;
        } else if config.save_freq > 0 && step % config.save_freq == 0 {
            save_checkpoint(out, &learner, counters)?;
        }
        progress.show("offline", step, offline_steps, "updates", &note);
    }
    progress.finish();

    // Online phase.
    let total = config.train_steps;
    let mut next_eval = (counters.online_steps / config.eval_freq + 1) * config.eval_freq;
    while counters.online_steps < total {
        let mut obs = env
            .reset(Some(info.seed.wrapping_mul(1_000_003).wrapping_add(counters.episodes as u64)))?
            .obs;
        actor.reset();
        let mut episode = Episode::start(&obs)?;
        let mut episode_metrics = UpdateMetrics::default();
        let mut updates = 0usize;
        let success = loop {
            let action = if counters.online_steps < config.seed_steps {
                crate::collect::random_action(env.spec(), &mut rng)?
            } else {
                actor.act(&learner, &obs, true, &mut rng)?
            };
            let step = env.step(&action)?;
            episode.push(&action, &step)?;
            counters.online_steps += 1;
            let has_data =
                offline.as_ref().is_some_and(|b| b.windows() > 0) || online.windows() > 0;
            if counters.online_steps >= config.seed_steps && has_data {
                let batch = sample_balanced(
                    offline.as_ref(),
                    Some(&online),
                    config.batch_size,
                    config.offline_ratio,
                    config.per_beta,
                    options.device,
                    &mut rng,
                )?;
                let (m, priorities) = learner.update(&batch);
                let mut start = 0;
                for (ids, from_online) in &batch.parts {
                    let part = &priorities[start..start + ids.len()];
                    start += ids.len();
                    match (from_online, offline.as_mut()) {
                        (true, _) => online.update_priorities(ids, part),
                        (false, Some(buffer)) => buffer.update_priorities(ids, part),
                        (false, None) => {}
                    }
                }
                accumulate(&mut episode_metrics, &m);
                updates += 1;
            }
            obs = step.obs;
            progress.show("online", counters.online_steps, total, "steps", &note);
            if step.terminated || step.truncated || counters.online_steps >= total {
                break matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
            }
        };
        counters.episodes += 1;
        on_episode(&episode)?;
        scale(&mut episode_metrics, updates);
        metrics.row(&format!(
            "{},{},online,{:.4},{},{}",
            counters.offline_updates + counters.online_steps,
            env_steps(&counters),
            episode.episode_return(),
            success as u8,
            episode_metrics.csv()
        ))?;
        online.push(StoredEpisode::from_episode(&episode))?;
        if counters.online_steps >= next_eval || counters.online_steps >= total {
            next_eval += config.eval_freq;
            let e = evaluate(env.as_mut(), &learner, &mut actor, config.eval_episodes, &mut rng)?;
            record_eval(
                counters.offline_updates + counters.online_steps,
                env_steps(&counters),
                "online",
                e,
                &mut summary,
            )?;
            note = format!("success {:.0} %", 100.0 * e.success_rate);
            save_checkpoint(out, &learner, counters)?;
        } else if config.save_freq > 0
            && counters.online_steps % config.save_freq < config.action_repeat as usize
        {
            save_checkpoint(out, &learner, counters)?;
        }
    }
    progress.finish();
    save_checkpoint(out, &learner, counters)?;
    let _ = env.close();
    plot_curve(out, &info, &summary)?;
    Ok(summary)
}

fn accumulate(sum: &mut UpdateMetrics, m: &UpdateMetrics) {
    sum.consistency_loss += m.consistency_loss;
    sum.reward_loss += m.reward_loss;
    sum.value_loss += m.value_loss;
    sum.v_loss += m.v_loss;
    sum.pi_loss += m.pi_loss;
    sum.grad_norm += m.grad_norm;
}

fn scale(sum: &mut UpdateMetrics, n: usize) {
    let n = n.max(1) as f64;
    for v in [
        &mut sum.consistency_loss,
        &mut sum.reward_loss,
        &mut sum.value_loss,
        &mut sum.v_loss,
        &mut sum.pi_loss,
        &mut sum.grad_norm,
    ] {
        *v /= n;
    }
}

/// RunInfo of a new run: observations from the dataset (or `options.obs` without one).
fn run_info(options: &TrainOptions) -> anyhow::Result<RunInfo> {
    let config = &options.config;
    let dataset_manifest = match (&options.dataset, options.method.uses_offline_data()) {
        (Some(path), true) => Some(crate::dataset::Manifest::read(path)?),
        (None, true) => anyhow::bail!("--method {} needs --dataset", options.method.name()),
        _ => None,
    };
    let (obs_mode, observations, action_dim) = match &dataset_manifest {
        Some(m) => {
            anyhow::ensure!(
                m.action_repeat == config.action_repeat,
                "the dataset was collected with action repeat {}, the config has action_repeat = {} (pass --set action_repeat={})",
                m.action_repeat,
                config.action_repeat,
                m.action_repeat
            );
            anyhow::ensure!(
                !m.observations.contains_key("rgb") || m.image_size == config.img_size,
                "the dataset's images are {} px, the config has img_size = {}",
                m.image_size,
                config.img_size
            );
            (m.obs_mode.clone(), m.observations.clone(), m.action_dim() as i64)
        }
        None => {
            let mut env = fowm_envs::make_with(
                &options.task,
                &EnvOptions { obs: options.obs, image_size: config.img_size, ..Default::default() },
            )?;
            let obs = env.reset(Some(0))?.obs;
            let Space::Box(space) = &env.spec().action_space else {
                anyhow::bail!("the action space is not a Box")
            };
            (
                crate::dataset::format::obs_mode_name(options.obs).to_owned(),
                Episode::field_specs(&obs),
                space.element_count() as i64,
            )
        }
    };
    Ok(RunInfo {
        task: options.task.clone(),
        method: options.method.name().into(),
        dataset: options.dataset.clone().filter(|_| options.method.uses_offline_data()),
        seed: options.seed,
        obs_mode,
        observations,
        action_dim,
    })
}

/// RUN/curve.png: evaluation success rate against steps, offline and online.
fn plot_curve(out: &Path, info: &RunInfo, summary: &Summary) -> anyhow::Result<()> {
    let points: Vec<(f64, f64)> = summary
        .evaluations
        .iter()
        .map(|(step, _, _, e)| (*step as f64, 100.0 * e.success_rate))
        .collect();
    let title = format!("{} {}", info.method, info.task);
    crate::plot::line_chart(
        &out.join("curve.png"),
        &title,
        "update step (offline, then online)",
        "success %",
        &[("eval success", points)],
    )
}
