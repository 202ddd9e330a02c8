//! Training: [`train`] is the composition root (run folder, dataset, env, learner, buffers, logger)
//! and [`Trainer`] the loop: an offline phase of updates on the dataset, then an online phase of
//! episodes collected by acting, one update per agent step on balanced batches, with periodic
//! evaluations and checkpoints.

use crate::actor::Actor;
use crate::checkpoint::{self, Counters};
use crate::evaluate::{evaluate, round_seeds, EvalPlan};
use crate::learner::{Learner, Method, UpdateMetrics};
use crate::logger::{At, Continue, Logger, Phase, Summary};
use crate::model::StateNorm;
use crate::replay::{Buffers, Layout, ReplayBuffer, StoredEpisode};
use crate::video::Video;
use anyhow::Context;
use fowm_common::progress::{Display, Progress};
use fowm_data::collect::{new_manifest, random_action, Provenance};
use fowm_data::source::{EnvMaker, EnvSource};
use fowm_data::{Dataset, DatasetWriter, Episode, FieldSpec, Manifest};
use fowm_envs::{Env, EnvOptions, EnvSpec, InfoValue, ObsMode, Observation, Space};
use fowm_lab::config::Config;
use fowm_lab::run::{read_run, write_run, InitFrom, RunInfo};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tch::Device;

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
    /// Where progress goes.
    pub progress: Display,
    /// Also write every finished online episode into a new dataset here (the paper's
    /// `tdmpc-scratch` data: TD-MPC trained from scratch, its episodes as it received them).
    pub keep_episodes: Option<PathBuf>,
    /// Options of the `real/` tasks' envs (controller, camera, reward provider).
    pub robot: fowm_envs::RobotOptions,
    /// Envs collecting online episodes side by side (1: the paper's loop).
    pub envs: usize,
    /// Videos of some evaluations' episodes (`--video-every`).
    pub video: Option<VideoSchedule>,
    /// Start from another run's weights (`--init-from`).
    pub init_from: Option<InitOptions>,
    /// Write TensorBoard event files into RUN/tb/ (`--no-tb`: not).
    pub tensorboard: bool,
}

impl TrainOptions {
    /// A new run of `method` on `task` with `config` into `out`, from the offline data `dataset`:
    /// seed 1, on the CPU, in-process envs, state observations, one env, hidden progress, and no
    /// kept episodes, videos, starting weights or TensorBoard (each field public to change).
    pub fn new(
        task: &str,
        method: Method,
        dataset: Option<PathBuf>,
        out: PathBuf,
        config: Config,
    ) -> Self {
        Self {
            task: task.to_owned(),
            method,
            dataset,
            out,
            config,
            seed: 1,
            device: Device::Cpu,
            source: EnvSource::InProcess,
            obs: ObsMode::State,
            resume: false,
            progress: Display::Hidden,
            keep_episodes: None,
            robot: Default::default(),
            envs: 1,
            video: None,
            init_from: None,
            tensorboard: false,
        }
    }
}

/// `--init-from`: a new run starts from another run's checkpoint, with its own config, dataset
/// and task.
#[derive(Clone, Debug)]
pub struct InitOptions {
    /// The checkpoint, or the run folder that holds it.
    pub path: PathBuf,
    /// Take the optimisers' state too (`--init-optimiser`).
    pub optimiser: bool,
    /// Keep what fits and leave the rest at its initialisation (`--init-partial`).
    pub partial: bool,
}

/// Which evaluations write videos of their episodes, and how large: the first evaluation at or
/// past each multiple of `every` steps (step 0 included), into RUN/videos/step-XXXXX/.
#[derive(Clone, Debug)]
pub struct VideoSchedule {
    pub every: usize,
    /// Frame side in pixels.
    pub size: u32,
}

/// Trains as `options` say; returns the evaluations.
pub fn train(options: &TrainOptions) -> anyhow::Result<Summary> {
    anyhow::ensure!(options.envs >= 1, "--envs must be at least 1");
    if let Some(schedule) = &options.video {
        anyhow::ensure!(schedule.every >= 1, "--video-every must be at least 1");
    }
    crate::runtime::keep_freed_memory();
    let maker = EnvMaker::connect(&options.source)?.with_robot(options.robot.clone());
    let (mut info, config) = prepare_run(options, &maker)?;
    let dataset = match (&info.dataset, info.method.uses_offline_data()) {
        (Some(path), true) => Some(Dataset::open(path)?),
        (None, true) => anyhow::bail!("--method {} needs --dataset", info.method),
        (_, false) => None,
    };
    let env_options = info.env_options(&config);
    let mut envs = match options.envs {
        1 => vec![maker.make(&info.task, &env_options)?],
        n => maker.make_spread(&info.task, &env_options, n)?,
    };
    let mut env = envs.remove(0);
    let first = env.reset(Some(info.seed))?.obs;
    let observed = Episode::field_specs(&first);
    anyhow::ensure!(
        observed == info.observations,
        "{} observes {}, the run {} ({})",
        info.task,
        FieldSpec::describe(&observed),
        FieldSpec::describe(&info.observations),
        match &dataset {
            Some(d) => format!("from its dataset, collected on {}", d.manifest.task),
            None => "as recorded when it started".to_owned(),
        }
    );
    let mut learner = crate::Learner::for_run(&info, &config, options.device)?;
    let checkpoint = options.out.join(checkpoint::CHECKPOINT);
    let (counters, logs_kept) = match options.resume && checkpoint.exists() {
        true => {
            let counters = checkpoint::load(&checkpoint, &mut learner)?;
            (counters, Continue::After(position(&counters, config.action_repeat)))
        }
        false => (Counters::default(), Continue::Fresh),
    };
    let standardised = match counters == Counters::default() {
        true => initialise(options, &mut info, &mut learner)?,
        false => false,
    };
    // The run folder is written once the run could start: a refused one leaves none behind.
    write_run(&options.out, &info, &config)?;
    fowm_lab::run::record_invocation(
        &options.out,
        fowm_lab::run::Invocation::now(
            format!("{:?}", options.device),
            tch::get_num_threads().max(1) as usize,
        ),
    )?;
    let layout = Layout::of_fields(&info.observations, info.action_dim as usize);
    let buffers = Buffers::for_run(dataset.as_ref(), layout, &config)?;
    if let Some(schedule) = &options.video {
        let videos = options.out.join(VIDEOS);
        Video::new(videos, schedule.size, config.action_repeat).prepare("--video-every")?;
    }
    let kept = match &options.keep_episodes {
        Some(dir) => Some(keep_episodes(dir, env.spec(), &first, &info, &config, options)?),
        None => None,
    };
    // A new run takes its state standardisation from the offline data; a resumed one has its
    // checkpoint's, one started from another run's weights that run's.
    if counters == Counters::default() && config.normalise_state && !standardised {
        if let Some(states) = buffers.offline.as_ref().and_then(ReplayBuffer::states) {
            learner.set_state_norm(StateNorm::of_states(&states))?;
        }
    }
    let step = counters.offline_updates + counters.online_steps;
    let next_video = options.video.as_ref().map_or(0, |s| step.div_ceil(s.every) * s.every);
    let trainer = Trainer {
        video: options.video.clone(),
        next_video,
        rng: ChaCha8Rng::seed_from_u64(info.seed ^ 0xF0F0),
        actor: Actor::new(info.method, &config),
        logger: Logger::open(&options.out, options.tensorboard, &info.task, logs_kept)?,
        out: options.out.clone(),
        device: options.device,
        display: options.progress,
        env,
        extra: envs.into_iter().map(|e| (e, Actor::new(info.method, &config))).collect(),
        maker,
        env_options,
        learner,
        buffers,
        counters,
        kept,
        info,
        config,
    };
    trainer.run()
}

/// The loop's state: everything [`train`] built.
pub struct Trainer {
    info: RunInfo,
    config: Config,
    env: Box<dyn Env>,
    /// More envs (with their actors) collecting online episodes beside `env` (`--envs`).
    extra: Vec<(Box<dyn Env>, Actor)>,
    /// Makes the env again (on another server) when its server goes away.
    maker: EnvMaker,
    env_options: EnvOptions,
    learner: Learner,
    actor: Actor,
    buffers: Buffers,
    logger: Logger,
    counters: Counters,
    kept: Option<DatasetWriter>,
    rng: ChaCha8Rng,
    out: PathBuf,
    device: Device,
    display: Display,
    video: Option<VideoSchedule>,
    /// The step from which the next evaluation writes videos.
    next_video: usize,
}

/// The run folder's folder of evaluation videos.
const VIDEOS: &str = "videos";

impl Trainer {
    /// Both phases, then the final checkpoint and the learning curve.
    pub fn run(mut self) -> anyhow::Result<Summary> {
        self.offline()?;
        self.online()?;
        checkpoint::save(&self.out, &self.learner, self.counters)?;
        let _ = self.env.close();
        self.logger.finish(&format!("{} on {}", self.info.method, self.info.task))
    }

    /// Updates on the offline data alone, evaluating before the first, every
    /// `offline_eval_every()` (the config's) and after the last.
    fn offline(&mut self) -> anyhow::Result<()> {
        let total = if self.buffers.offline.is_some() { self.config.offline_steps } else { 0 };
        if total == 0 {
            return Ok(());
        }
        // Before the first update, unless a resumed run's checkpoint came after it.
        if self.logger.summary.evaluations.is_empty() {
            self.evaluate(self.at(Phase::Offline))?;
        }
        let mut progress = Progress::new(self.display, "offline", total as u64, "updates");
        while self.counters.offline_updates < total {
            let metrics = self.update(false)?;
            self.counters.offline_updates += 1;
            let step = self.counters.offline_updates;
            if step.is_multiple_of(100) || step == total {
                self.logger.update(self.at(Phase::Offline), None, &metrics)?;
            }
            if step.is_multiple_of(self.config.offline_eval_every()) || step == total {
                let success = self.evaluate(self.at(Phase::Offline))?;
                progress.note(format!("success {:.0} %", 100.0 * success));
            } else if self.config.save_freq > 0 && step.is_multiple_of(self.config.save_freq) {
                checkpoint::save(&self.out, &self.learner, self.counters)?;
            }
            progress.set(step as u64);
        }
        progress.finish();
        Ok(())
    }

    /// As the original's `train_off2on`: an episode collected by acting (random actions for the
    /// first `seed_steps`), then as many updates as it had steps, on balanced batches; an
    /// evaluation every `eval_freq` steps and at the end.
    fn online(&mut self) -> anyhow::Result<()> {
        let total = self.config.train_steps;
        let mut progress = Progress::new(self.display, "online", total as u64, "steps");
        let mut next_eval =
            (self.counters.online_steps / self.config.eval_freq + 1) * self.config.eval_freq;
        while self.counters.online_steps < total {
            let finished = match self.extra.is_empty() {
                true => vec![self.episode(&mut progress)?],
                false => self.side_by_side(&mut progress)?,
            };
            for (episode, success) in finished {
                self.counters.episodes += 1;
                if let (Some(writer), true) = (self.kept.as_mut(), episode.is_finished()) {
                    writer.append(episode.clone())?;
                }
                self.buffers.push_online(StoredEpisode::from_episode(&episode))?;
                let mut sum = UpdateMetrics::default();
                for _ in 0..episode.len() {
                    sum.add(&self.update(true)?);
                }
                let reward = episode.episode_return();
                let metrics = sum.mean_of(episode.len());
                self.logger.update(self.at(Phase::Online), Some((reward, success)), &metrics)?;
            }
            // Once per round of episodes (one episode per env).
            let steps = self.counters.online_steps;
            if steps >= next_eval || steps >= total {
                next_eval += self.config.eval_freq;
                let success = self.evaluate(self.at(Phase::Online))?;
                progress.note(format!("success {:.0} %", 100.0 * success));
            } else if self.config.save_freq > 0
                && steps % self.config.save_freq < self.config.action_repeat as usize
            {
                checkpoint::save(&self.out, &self.learner, self.counters)?;
            }
        }
        progress.finish();
        Ok(())
    }

    /// One episode in each env, stepped side by side (each env acting with its own planner
    /// state), cut at the step budget; an env whose server went away is made again and its
    /// episode started over (its steps are not counted twice). Episodes cut before their first
    /// step are left out.
    fn side_by_side(&mut self, progress: &mut Progress) -> anyhow::Result<Vec<(Episode, bool)>> {
        let Trainer {
            env,
            actor,
            extra,
            learner,
            rng,
            counters,
            config,
            info,
            maker,
            env_options,
            ..
        } = self;
        let mut slots: Vec<(&mut Box<dyn Env>, &mut Actor)> =
            std::iter::once((env, actor)).chain(extra.iter_mut().map(|(e, a)| (e, a))).collect();
        let base = counters.episodes;
        seed_torch(info.seed, Stream::Episode, base);
        let seed_of = |i: usize| info.seed.wrapping_mul(1_000_003).wrapping_add((base + i) as u64);
        let mut obs = Vec::with_capacity(slots.len());
        let mut episodes = Vec::with_capacity(slots.len());
        for (i, (env, actor)) in slots.iter_mut().enumerate() {
            let first = env.reset(Some(seed_of(i)))?.obs;
            actor.reset();
            episodes.push(Episode::start(&first)?);
            obs.push(first);
        }
        let mut done = vec![false; slots.len()];
        let mut success = vec![false; slots.len()];
        while done.iter().any(|d| !d) {
            for (i, (env, actor)) in slots.iter_mut().enumerate() {
                if done[i] {
                    continue;
                }
                let action = if counters.online_steps < config.seed_steps {
                    random_action(env.spec(), rng)?
                } else {
                    actor.act(learner, &obs[i], true, rng)?
                };
                let step = match env.step(&action) {
                    Ok(step) => step,
                    Err(e) if EnvMaker::server_gone(&anyhow::Error::from(e.clone())) => {
                        tracing::warn!("the env's server is gone ({e}): making it again elsewhere");
                        **env = maker.make(&info.task, env_options)?;
                        counters.online_steps -= episodes[i].len();
                        let first = env.reset(Some(seed_of(i)))?.obs;
                        actor.reset();
                        episodes[i] = Episode::start(&first)?;
                        obs[i] = first;
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                episodes[i].push(&action, &step)?;
                counters.online_steps += 1;
                progress.set(counters.online_steps as u64);
                if step.terminated || step.truncated {
                    done[i] = true;
                    success[i] = matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
                }
                obs[i] = step.obs;
                if counters.online_steps >= config.train_steps {
                    done.iter_mut().for_each(|d| *d = true);
                    break;
                }
            }
        }
        Ok(episodes.into_iter().zip(success).filter(|(e, _)| !e.is_empty()).collect())
    }

    /// One online episode; an episode whose server went away is dropped and run again on the env
    /// made again elsewhere (its steps are not counted twice).
    fn episode(&mut self, progress: &mut Progress) -> anyhow::Result<(Episode, bool)> {
        let mut attempts = 0;
        loop {
            let steps_before = self.counters.online_steps;
            match self.try_episode(progress) {
                Err(e) if attempts < 3 && EnvMaker::server_gone(&e) => {
                    attempts += 1;
                    self.counters.online_steps = steps_before;
                    self.remake_env(&e)?;
                }
                other => return other,
            }
        }
    }

    /// Replaces the env after its server went away.
    fn remake_env(&mut self, why: &anyhow::Error) -> anyhow::Result<()> {
        tracing::warn!("the env's server is gone ({why:#}): making it again elsewhere");
        self.env = self.maker.make(&self.info.task, &self.env_options)?;
        Ok(())
    }

    /// One online episode (cut at the step budget); returns it and whether its last step
    /// succeeded.
    fn try_episode(&mut self, progress: &mut Progress) -> anyhow::Result<(Episode, bool)> {
        let seed =
            self.info.seed.wrapping_mul(1_000_003).wrapping_add(self.counters.episodes as u64);
        let mut obs = self.env.reset(Some(seed))?.obs;
        seed_torch(self.info.seed, Stream::Episode, self.counters.episodes);
        self.actor.reset();
        let mut episode = Episode::start(&obs)?;
        loop {
            let action = if self.counters.online_steps < self.config.seed_steps {
                random_action(self.env.spec(), &mut self.rng)?
            } else {
                self.actor.act(&self.learner, &obs, true, &mut self.rng)?
            };
            let step = self.env.step(&action)?;
            episode.push(&action, &step)?;
            self.counters.online_steps += 1;
            progress.set(self.counters.online_steps as u64);
            let end = step.terminated || step.truncated;
            if end || self.counters.online_steps >= self.config.train_steps {
                let success = matches!(step.info.get("is_success"), Some(InfoValue::Bool(true)));
                return Ok((episode, success));
            }
            obs = step.obs;
        }
    }

    /// One update on a batch (balanced with the online buffer when `online`).
    fn update(&mut self, online: bool) -> anyhow::Result<UpdateMetrics> {
        seed_torch(self.info.seed, Stream::Update, self.learner.updates);
        update_on_buffers(
            &mut self.learner,
            &mut self.buffers,
            &self.config,
            online,
            self.device,
            &mut self.rng,
        )
    }

    /// Evaluates (with videos when the schedule says), logs it and saves a checkpoint; returns
    /// the success rate.
    fn evaluate(&mut self, at: At) -> anyhow::Result<f64> {
        let episodes = self.config.eval_episodes;
        let video = self.video_at(at)?;
        let mut attempts = 0;
        let e = loop {
            let first_seed = round_seeds(self.info.seed, at.phase as u64, at.step as u64);
            let plan = EvalPlan {
                video: video.as_ref(),
                first_seed,
                ..EvalPlan::episodes(episodes, self.display)
            };
            let e = evaluate(self.env.as_mut(), &self.learner, &mut self.actor, &plan);
            match e {
                Err(e) if attempts < 3 && EnvMaker::server_gone(&e) => {
                    attempts += 1;
                    self.remake_env(&e)?;
                }
                other => break other?,
            }
        };
        let success = e.success_rate;
        self.logger.evaluation(at, e)?;
        checkpoint::save(&self.out, &self.learner, self.counters)?;
        Ok(success)
    }

    /// The videos of the evaluation at `at` (RUN/videos/step-XXXXX/, prepared), if the schedule
    /// has one due.
    fn video_at(&mut self, at: At) -> anyhow::Result<Option<Video>> {
        let Some(schedule) = &self.video else { return Ok(None) };
        if at.step < self.next_video {
            return Ok(None);
        }
        self.next_video = (at.step / schedule.every + 1) * schedule.every;
        let dir = self.out.join(VIDEOS).join(format!("step-{:05}", at.step));
        let video = Video::new(dir, schedule.size, self.config.action_repeat);
        video.prepare("--video-every")?;
        Ok(Some(video))
    }

    fn at(&self, phase: Phase) -> At {
        At { phase, ..position(&self.counters, self.config.action_repeat) }
    }
}

/// Where in the run `counters` stand: the step (offline updates + online steps), the env step,
/// and the phase the last of them counted in.
fn position(counters: &Counters, action_repeat: u32) -> At {
    At {
        step: counters.offline_updates + counters.online_steps,
        env_step: counters.online_steps * action_repeat as usize,
        phase: if counters.online_steps > 0 { Phase::Online } else { Phase::Offline },
    }
}

/// One update on a batch sampled from `buffers` (balanced with the online buffer when `online`,
/// the offline data alone otherwise), and the sampled windows' new priorities.
pub(crate) fn update_on_buffers(
    learner: &mut Learner,
    buffers: &mut Buffers,
    config: &Config,
    online: bool,
    device: Device,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<UpdateMetrics> {
    let ratio = if online { config.offline_ratio } else { 1.0 };
    let batch = buffers.sample(config.batch_size, ratio, online, config.per_beta, device, rng)?;
    let (metrics, priorities) = learner.update(&batch);
    if !priorities.is_empty() {
        buffers.update_priorities(&batch, &priorities);
    }
    Ok(metrics)
}

/// The kinds of work that draw from libtorch's generator in training.
#[derive(Clone, Copy)]
enum Stream {
    Update = 1,
    Episode = 2,
}

/// Seeds libtorch's generator for update or episode `index` from the run seed, so that each
/// one's draws (augmentation, planning noise) are the same whatever ran before it: evaluations,
/// which seed it themselves, change nothing in training.
fn seed_torch(run_seed: u64, stream: Stream, index: usize) {
    let mixed = run_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (stream as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9)
        ^ index as u64;
    tch::manual_seed((mixed >> 1) as i64);
}

/// The run's description and config: a new run's (for its folder), or with `resume` the
/// run's own, which must be of the same method and task.
fn prepare_run(options: &TrainOptions, maker: &EnvMaker) -> anyhow::Result<(RunInfo, Config)> {
    let out = &options.out;
    let (info, config) = if options.resume {
        read_run(out).context("cannot resume")?
    } else {
        anyhow::ensure!(
            !out.join("run.toml").exists(),
            "{} already holds a run: pass --resume to continue it, or choose another --out",
            out.display()
        );
        (new_run_info(options, maker)?, options.config.clone())
    };
    anyhow::ensure!(
        info.method == options.method && info.task == options.task,
        "cannot resume: the run in {} is {} on {}",
        out.display(),
        info.method,
        info.task
    );
    Ok((info, config))
}

/// Starts a run that has no checkpoint of its own yet from the checkpoint `--init-from` names
/// (recording it in `info`), or from the one its run.toml recorded when it is resumed (if that
/// file is unchanged). Returns whether the state standardisation came with the weights.
fn initialise(
    options: &TrainOptions,
    info: &mut RunInfo,
    learner: &mut Learner,
) -> anyhow::Result<bool> {
    if let Some(record) = &info.init_from {
        let sha256 = fowm_data::format::file_sha256(&record.checkpoint)?;
        anyhow::ensure!(
            sha256 == record.sha256,
            "cannot resume: {} changed since this run started from it (sha256 {sha256}, then {})",
            record.checkpoint.display(),
            record.sha256
        );
        let partial = !record.fresh.is_empty();
        let got = checkpoint::init_from(&record.checkpoint, learner, record.optimiser, partial)?;
        return Ok(got.standardisation);
    }
    let Some(init) = &options.init_from else { return Ok(false) };
    anyhow::ensure!(
        !options.resume,
        "--init-from with --resume: a run's starting weights are chosen when it starts"
    );
    let path = checkpoint::resolve(&init.path).context("--init-from")?;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (source, _) = read_run(dir).with_context(|| {
        format!("--init-from {}: not a checkpoint in a run folder", init.path.display())
    })?;
    let got = checkpoint::init_from(&path, learner, init.optimiser, init.partial)
        .context("--init-from")?;
    tracing::info!(
        "started from {} ({} on {}, seed {}){}",
        path.display(),
        source.method,
        source.task,
        source.seed,
        match got.fresh.is_empty() {
            true => String::new(),
            false => format!("; left at their initialisation: {}", got.fresh.join(", ")),
        }
    );
    info.init_from = Some(InitFrom {
        sha256: fowm_data::format::file_sha256(&path)?,
        checkpoint: path,
        task: source.task,
        method: source.method,
        seed: source.seed,
        optimiser: init.optimiser,
        fresh: got.fresh,
    });
    Ok(got.standardisation)
}

/// A new run's description: observations from the dataset (or `options.obs` without one).
fn new_run_info(options: &TrainOptions, maker: &EnvMaker) -> anyhow::Result<RunInfo> {
    let config = &options.config;
    let manifest = match (&options.dataset, options.method.uses_offline_data()) {
        (Some(path), true) => Some(Manifest::read(path)?),
        (None, true) => anyhow::bail!("--method {} needs --dataset", options.method),
        _ => None,
    };
    let (obs_mode, observations, action_dim) = match &manifest {
        Some(m) => {
            same_env_options(m, config)?;
            (m.obs_mode, m.observations.clone(), m.action_dim() as i64)
        }
        None => {
            let options_here =
                EnvOptions { obs: options.obs, image_size: config.img_size, ..Default::default() };
            // Where the run's envs run (a robot's env on its server, not here), closed before
            // the run makes its own (a robot has one env at a time).
            let mut env = maker.make(&options.task, &options_here)?;
            let obs = env.reset(Some(0))?.obs;
            let Space::Box(space) = &env.spec().action_space else {
                anyhow::bail!("the action space is not a Box")
            };
            let action_dim = space.element_count() as i64;
            env.close()?;
            (options.obs, Episode::field_specs(&obs), action_dim)
        }
    };
    Ok(RunInfo {
        task: options.task.clone(),
        method: options.method,
        dataset: options.dataset.clone().filter(|_| options.method.uses_offline_data()),
        seed: options.seed,
        obs_mode,
        observations,
        action_dim,
        init_from: None,
    })
}

/// The dataset must have been recorded as the config acts: action repeat and image size.
fn same_env_options(m: &Manifest, config: &Config) -> anyhow::Result<()> {
    anyhow::ensure!(
        m.action_repeat == config.action_repeat,
        "the dataset was collected with action repeat {}, the config has action_repeat = {} \
         (pass --set action_repeat={})",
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
    Ok(())
}

/// A new dataset in `dir` for the run's online episodes (`--keep-episodes`).
fn keep_episodes(
    dir: &std::path::Path,
    spec: &EnvSpec,
    first: &Observation,
    info: &RunInfo,
    config: &Config,
    options: &TrainOptions,
) -> anyhow::Result<DatasetWriter> {
    anyhow::ensure!(
        !options.resume,
        "--keep-episodes starts a new dataset: it cannot be combined with --resume"
    );
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let policy = format!("train:{}", info.method);
    let provenance = Provenance {
        task: &info.task,
        options: &info.env_options(config),
        policy: &policy,
        command: &command,
        seed: info.seed,
    };
    DatasetWriter::create(dir, new_manifest(spec, first, &provenance)?)
        .with_context(|| format!("--keep-episodes {}", dir.display()))
}
