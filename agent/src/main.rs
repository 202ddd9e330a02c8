//! `fowm-agent`: the learning process: `train` and `eval` (FOWM, TD-MPC, IQL), data collection and
//! dataset tools (`collect`, `dataset`, as in fowm-data, plus trained agents as policies),
//! `bench`, `sweep` and `report` (experiments over many runs), and `info` (the libtorch runtime).

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use fowm_agent::{
    Checkpoints, Config, DeviceChoice, InitOptions, Method, TrainOptions, Video, VideoSchedule,
    VIDEO_SIZE,
};
use fowm_common::logging::LogArgs;
use fowm_common::progress::Display;
use fowm_data::cli::{CollectArgs, DatasetCommand};
use fowm_data::source::{EnvArgs, EnvMaker};
use fowm_envs::ObsMode;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(
    name = "fowm-agent",
    version,
    about = "Offline-to-online finetuning of TD-MPC world models"
)]
struct Cli {
    #[command(flatten)]
    log: LogArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the libtorch runtime this build uses (devices, threads) and check that it computes.
    Info,
    /// Collect a dataset by running a policy in envs (in-process, or on a server with --connect).
    Collect(CollectArgs),
    /// Inspect datasets.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Train: offline pretraining on a dataset, then online finetuning by planning.
    Train(TrainArgs),
    /// Evaluate a checkpoint: success rate and return over N episodes.
    Eval(EvalArgs),
    /// Time one update and one planned action against their targets (and the authors' code with
    /// --reference); --run-estimate: a paper-budget run's wall time.
    Bench(BenchArgs),
    /// The bfloat16 A/B: a trained agent planning in float32 against its bfloat16 planner copy.
    ComparePrecision(CompareArgs),
    /// Serve a trained agent over zenoh: act, observe (and learn with --learn), status, save.
    Serve(ServeArgs),
    /// Time act in-process against act over zenoh, and collection over 1 and 2 servers.
    BenchService(BenchServiceArgs),
    /// Run an experiment file: tasks × methods × seeds, each a `train` run in
    /// OUT/<task>/<method>[-<variant>]/seed-<n>; finished runs are skipped, interrupted ones
    /// resumed.
    Sweep(SweepArgs),
    /// Aggregate runs over seeds: learning curves (PNG, SVG) and report.md.
    Report(ReportArgs),
}

#[derive(Debug, Args)]
struct SweepArgs {
    /// The experiment file (e.g. agent/experiments/comparison.toml)
    experiment: PathBuf,
    /// Which of the file's budgets (e.g. paper, cpu, gpu)
    #[arg(long, default_value = "paper")]
    budget: String,
    /// Folder of the runs, the collected datasets and sweep.toml [default:
    /// runs/<experiment file name>-<budget>]
    #[arg(long)]
    out: Option<PathBuf>,
    /// Runs at a time, here (each gets cores / K libtorch threads unless OMP_NUM_THREADS is set)
    #[arg(long)]
    parallel: Option<usize>,
    /// Where the runs run: here, or as one `sbatch --array` job on a Slurm cluster (its
    /// commands on PATH; OUT, the datasets and this binary on a filesystem its nodes share)
    #[arg(long, value_enum, default_value_t = ExecutorChoice::Local)]
    executor: ExecutorChoice,
    /// Slurm: the partition [default: the cluster's]
    #[arg(long)]
    partition: Option<String>,
    /// Slurm: each run's time limit (e.g. 04:00:00) [default: the partition's]
    #[arg(long)]
    time: Option<String>,
    /// Slurm: cores per run, and its libtorch threads
    #[arg(long)]
    cpus_per_run: Option<usize>,
    /// Slurm: GPUs per run (its train then uses --device cuda)
    #[arg(long)]
    gpus_per_run: Option<usize>,
    /// Print the commands instead of running them
    #[arg(long, conflicts_with_all = ["status", "collect_only"])]
    dry_run: bool,
    /// With --dry-run: each kind of run's wall time on this machine, its update, action and env
    /// step timed here (`--device`: on a GPU machine, there), and the sweep's
    #[arg(long, requires = "dry_run")]
    estimate: bool,
    /// Where --estimate times the parts
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    /// Report each run (finished, running, pending, failed with its log's end, started, new)
    /// from the run folders, OUT/sweep.toml and Slurm, and run nothing
    #[arg(long, conflicts_with = "collect_only")]
    status: bool,
    /// Only collect and verify the datasets the runs need (a Slurm sweep's first job)
    #[arg(long)]
    collect_only: bool,
    /// Only this task's runs (repeatable) [default: every task of the file]
    #[arg(long = "task")]
    tasks: Vec<String>,
    /// Only this seed's runs (repeatable) [default: every seed of the budget]
    #[arg(long = "seed")]
    seeds: Vec<u64>,
}

#[derive(Debug, Args)]
struct ReportArgs {
    /// Run folders, or folders holding runs (e.g. a sweep's OUT)
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Folder for the figures and report.md
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Args)]
struct BenchServiceArgs {
    /// Timed actions per side
    #[arg(long, default_value_t = 20)]
    acts: usize,
    /// Episodes per collection run
    #[arg(long, default_value_t = 16)]
    episodes: usize,
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// The task the agent was trained on (checked against its run)
    #[arg(long)]
    task: String,
    /// The run folder (or a checkpoint in one) to serve; `save` writes a new checkpoint
    /// beside it (served-UPDATES.safetensors) and keeps it
    #[arg(long)]
    checkpoint: PathBuf,
    /// Offline data to balance online batches with [default: the run's dataset]
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Learn from observed transitions (in the background; act never waits for an update)
    #[arg(long)]
    learn: bool,
    /// The agent's name in the namespace
    #[arg(long, default_value = "agent")]
    name: String,
    /// Key namespace
    #[arg(long, default_value = fowm_proto::DEFAULT_NAMESPACE)]
    namespace: String,
    /// Endpoint to listen on (repeatable) [default: tcp/127.0.0.1:7448]
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Endpoint to connect to (a router, repeatable)
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A native zenoh config file (JSON5), e.g. with credentials
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Where libtorch computes (cuda: a CUDA build of libtorch and a GPU)
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    #[command(flatten)]
    threads: fowm_agent::ThreadArgs,
    /// The learner's key file, which `observe` and `save` need: whoever holds it feeds the
    /// agent's learning. A public key (`fowm-server keygen`'s FILE.pub: the learner signs), or
    /// 32 hex digits (a secret its requests carry) [default: the agent takes neither]
    #[arg(long, value_name = "FILE")]
    learner_key_file: Option<PathBuf>,
    /// This agent's identity key, which seals its replies to signed requests (clients pin its
    /// public key); created (mode 0600) if missing [default: a new key each run]
    #[arg(long, value_name = "FILE")]
    identity_file: Option<PathBuf>,
    /// Seconds a client may stay silent before the agent forgets it (and its episode)
    #[arg(long, default_value_t = 600.0, value_name = "SECONDS")]
    caller_idle_timeout: f64,
    /// Listen beyond loopback without access control in the zenoh config (refused otherwise)
    #[arg(long)]
    insecure: bool,
}

#[derive(Debug, Args)]
struct CompareArgs {
    /// RUN/checkpoint.safetensors of a planning method (its run's dataset gives the states)
    #[arg(long)]
    checkpoint: PathBuf,
    /// Dataset observations to plan from with both precisions
    #[arg(long, default_value_t = 500)]
    states: usize,
    /// Evaluation episodes per precision
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Updates from the checkpoint per precision (and once more with other batches)
    #[arg(long, default_value_t = 100)]
    updates: usize,
    #[command(flatten)]
    env: EnvArgs,
}

#[derive(Debug, Args)]
struct BenchArgs {
    /// Where libtorch computes (cuda: a CUDA build of libtorch and a GPU)
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    /// Timed runs of each case
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// The authors' fowm source tree (holds src/algorithm/tdmpc.py), e.g.
    /// ../shared/reference/fowm: each case of their code (run by scripts/bench_authors.py on the
    /// CPU) is timed just before ours [default: ours alone]
    #[arg(long, value_name = "PATH")]
    reference: Option<PathBuf>,
    /// Python with torch for --reference [default: the repository's .venv/bin/python]
    #[arg(long, value_name = "PATH", requires = "reference")]
    reference_python: Option<PathBuf>,
    /// What to time: update_rgb, update_state, plan (repeatable) [default: all]
    #[arg(long, value_name = "CASE", value_parser = clap::builder::PossibleValuesParser::new(fowm_agent::BENCH_CASES))]
    case: Vec<String>,
    /// Rounds of reference-then-ours per case; the ratio printed is the median of the rounds'
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Then print the wall time of a paper-budget xArm run (rgb + state, and state), from the
    /// measured updates and plans and an in-process env step
    #[arg(long, conflicts_with = "case")]
    run_estimate: bool,
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// Task id, e.g. xarm/reach (with --resume: the run's)
    #[arg(long, required_unless_present = "resume")]
    task: Option<String>,
    /// The learning method [default: fowm; with --resume: the run's]
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// Offline dataset folder (fowm-agent collect); not used by tdmpc
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Run folder for config.toml, metrics.csv, eval.csv, eval_episodes.csv,
    /// checkpoint.safetensors, curve.png and TensorBoard events (tb/)
    #[arg(long)]
    out: PathBuf,
    /// A TOML file of config keys over the task preset
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one config key (repeatable), e.g. --set offline_steps=2000
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The run's seed: its initialisation, sampling, exploration and evaluation start states
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where libtorch computes (cuda: a CUDA build of libtorch and a GPU)
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    #[command(flatten)]
    threads: fowm_agent::ThreadArgs,
    #[command(flatten)]
    env: EnvArgs,
    /// Observations without a dataset (tdmpc from scratch)
    #[arg(long, value_enum, default_value_t = ObsMode::State)]
    obs: ObsMode,
    /// Continue the run in --out from its checkpoint, with its own task, method, dataset and
    /// config.toml (edit train_steps there to extend it)
    #[arg(long)]
    resume: bool,
    /// Also write every finished online episode into a new dataset in this folder (with
    /// --method tdmpc: the paper's tdmpc-scratch data)
    #[arg(long, value_name = "DIR")]
    keep_episodes: Option<PathBuf>,
    /// Envs collecting online episodes side by side (spread over the servers with --connect)
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Write a GIF of each episode of the first evaluation at or past every N steps (step 0
    /// included) into RUN/videos/step-XXXXX/
    #[arg(long, value_name = "N")]
    video_every: Option<usize>,
    /// Video frame side in pixels (with --video-every)
    #[arg(long, value_name = "PX", default_value_t = VIDEO_SIZE, requires = "video_every")]
    video_size: u32,
    /// Start from another run's weights (model, target, state standardisation): its folder or
    /// its checkpoint; this run keeps its own config, dataset and task (run.toml records it)
    #[arg(long, value_name = "RUN_OR_CHECKPOINT", conflicts_with = "resume")]
    init_from: Option<PathBuf>,
    /// Take the optimisers' state too (with --init-from)
    #[arg(long, requires = "init_from")]
    init_optimiser: bool,
    /// Keep the tensors that fit and leave the others (another state or action size) at their
    /// initialisation, naming them (with --init-from)
    #[arg(long, requires = "init_from", conflicts_with = "init_optimiser")]
    init_partial: bool,
    /// Write no TensorBoard event files (RUN/tb/: the scalars of metrics.csv and eval.csv, and
    /// the speed; `tensorboard --logdir RUNS` shows them)
    #[arg(long)]
    no_tb: bool,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// A run folder, or RUN/checkpoint.safetensors (its run folder holds config.toml and
    /// run.toml)
    #[arg(long, value_name = "RUN_OR_CHECKPOINT")]
    checkpoint: PathBuf,
    /// Task to evaluate on (default: the run's)
    #[arg(long)]
    task: Option<String>,
    /// Evaluation episodes
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Episode i starts from seed SEED + i (the same default for every checkpoint, so they
    /// compare on the same episodes; training's rounds use other seeds)
    #[arg(long, default_value_t = fowm_agent::FIXED_SEEDS)]
    seed: u64,
    /// Where libtorch computes (cuda: a CUDA build of libtorch and a GPU)
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    #[command(flatten)]
    threads: fowm_agent::ThreadArgs,
    #[command(flatten)]
    env: EnvArgs,
    /// Write a GIF of each episode into this folder (made if missing):
    /// DIR/episode-000-seed-1000000.gif, ...
    #[arg(long, value_name = "DIR")]
    video: Option<PathBuf>,
    /// Video frame side in pixels (with --video)
    #[arg(long, value_name = "PX", default_value_t = VIDEO_SIZE, requires = "video")]
    video_size: u32,
    /// Write each episode's seed, return, success (0/1), length and the planner's diagnostics
    /// to this CSV file
    #[arg(long, value_name = "FILE")]
    csv: Option<PathBuf>,
    /// Also record each episode's mean distance between the agent's actions and the task's
    /// scripted expert's in the same states (envs with an expert)
    #[arg(long)]
    expert_gap: bool,
    /// Who acts: the method's own way (`plan` for FOWM and TD-MPC, π for IQL), or π's mean
    /// action alone (`pi`: no planning)
    #[arg(long, value_enum, default_value_t = EvalPolicy::Method)]
    policy: EvalPolicy,
    /// Plan otherwise than the run's config (repeatable): a planner setting, e.g. prior_std=0.05
    /// or uncertainty_cost=10 (docs/agent.md, "Configuration")
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

/// `eval --policy`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum EvalPolicy {
    /// As the method acts (the planner, or π for IQL).
    Method,
    /// π's mean action, no planning.
    Pi,
}

fn main() -> ExitCode {
    fowm_agent::keep_freed_memory();
    let cli = Cli::parse();
    cli.log.init();
    if let Err(e) = fowm_kernels::path::chosen_path() {
        eprintln!("fowm-agent: error: {e}");
        return ExitCode::FAILURE;
    }
    run(cli.command).unwrap_or_else(|e| {
        eprintln!("fowm-agent: error: {e:#}");
        ExitCode::FAILURE
    })
}

fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Info => {
            let info = fowm_agent::probe_runtime();
            println!("fowm-agent {}", env!("CARGO_PKG_VERSION"));
            println!("device: {:?} (CUDA devices: {})", info.default_device, info.cuda_devices);
            println!("CPU threads: {}", info.cpu_threads);
            anyhow::ensure!(info.matmul_ok, "libtorch smoke matmul gave a wrong result");
            println!("libtorch: ok");
        }
        Command::Collect(args) => fowm_data::cli::run_collect(args, Some(&Checkpoints))?,
        Command::Dataset(command) => return fowm_data::cli::run_dataset(command),
        Command::Train(args) => run_train(args)?,
        Command::Eval(args) => run_eval(args)?,
        Command::Bench(args) => run_bench(args)?,
        Command::ComparePrecision(args) => run_compare(args)?,
        Command::Serve(args) => run_serve(args)?,
        Command::BenchService(args) => {
            let plan = fowm_agent::bench_service::ServiceBench {
                acts: args.acts,
                episodes: args.episodes,
            };
            println!("{}", fowm_agent::bench_service::run(&plan)?);
        }
        Command::Sweep(args) => return run_sweep(args),
        Command::Report(args) => {
            let options = fowm_lab::report::ReportOptions { runs: args.runs, out: args.out };
            for path in fowm_lab::report::report(&options)? {
                println!("wrote {}", path.display());
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs, submits or reports a sweep; fails (exit code 1) when a run failed.
fn run_sweep(args: SweepArgs) -> anyhow::Result<ExitCode> {
    use fowm_lab::sweep::{Executor, Progress, SweepAction, SweepOptions};
    let stem = args.experiment.file_stem().map(|s| s.to_string_lossy().into_owned());
    let out = args.out.unwrap_or_else(|| {
        PathBuf::from("runs").join(format!(
            "{}-{}",
            stem.as_deref().unwrap_or("sweep"),
            args.budget
        ))
    });
    let slurm_flags = [
        ("--partition", args.partition.is_some()),
        ("--time", args.time.is_some()),
        ("--cpus-per-run", args.cpus_per_run.is_some()),
        ("--gpus-per-run", args.gpus_per_run.is_some()),
    ];
    let executor = match args.executor {
        ExecutorChoice::Local => {
            if let Some((flag, _)) = slurm_flags.iter().find(|(_, given)| *given) {
                anyhow::bail!("{flag} is for --executor slurm");
            }
            Executor::Local { parallel: args.parallel.unwrap_or(1) }
        }
        ExecutorChoice::Slurm => {
            anyhow::ensure!(
                args.parallel.is_none(),
                "--parallel is for the local executor (Slurm runs what the cluster has room for)"
            );
            let defaults = fowm_lab::slurm::SlurmOptions::default();
            Executor::Slurm(fowm_lab::slurm::SlurmOptions {
                partition: args.partition,
                time: args.time,
                cpus_per_run: args.cpus_per_run.unwrap_or(defaults.cpus_per_run),
                gpus_per_run: args.gpus_per_run.unwrap_or(defaults.gpus_per_run),
            })
        }
    };
    let action = match (args.dry_run, args.collect_only) {
        (true, _) => SweepAction::DryRun,
        (_, true) => SweepAction::CollectOnly,
        _ => SweepAction::Run,
    };
    let options = SweepOptions {
        experiment: args.experiment,
        budget: args.budget,
        out,
        executor,
        action,
        exe: std::env::current_exe()?,
        only_tasks: args.tasks,
        only_seeds: args.seeds,
    };
    if args.status {
        let runs = fowm_lab::sweep::status(&options)?;
        let mut counts = std::collections::BTreeMap::new();
        for run in &runs {
            *counts.entry(run.progress.name()).or_insert(0usize) += 1;
            let task = run.slurm.as_ref().map_or(String::new(), |id| format!(" [slurm {id}]"));
            let why = match &run.progress {
                Progress::Failed(why) => format!(": {why}"),
                _ => String::new(),
            };
            println!("{:9} {}{task}{why}", run.progress.name(), run.dir.display());
        }
        let counts: Vec<String> = counts.iter().map(|(name, n)| format!("{n} {name}")).collect();
        println!("{} runs: {}", runs.len(), counts.join(", "));
        return Ok(ExitCode::SUCCESS);
    }
    let summary = fowm_lab::sweep::sweep(&options)?;
    if args.estimate {
        estimate_sweep(&options, args.device.device()?)?;
    }
    Ok(if summary.failed > 0 { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

/// `sweep --dry-run --estimate`: each (task, method or variant)'s run timed from its parts on
/// `device` (one measurement per kind of run, its seeds alike) and the unfinished runs' total.
fn estimate_sweep(
    options: &fowm_lab::sweep::SweepOptions,
    device: tch::Device,
) -> anyhow::Result<()> {
    use fowm_lab::sweep::{run_state, selected_plan, Executor, RunState};
    let plan = selected_plan(options)?;
    println!();
    println!(
        "estimate on {device:?} with {} libtorch threads (the parts timed here; not counted: \
         collecting datasets, resets, logging, checkpoints):",
        tch::get_num_threads()
    );
    println!(
        "{:44} {:>4} {:>10} {:>8} {:>11} {:>9} {:>8} {:>7} {:>8}",
        "",
        "runs",
        "update ms",
        "act ms",
        "env step ms",
        "offline h",
        "online h",
        "eval h",
        "run h"
    );
    let mut kinds: Vec<(String, String)> = Vec::new();
    for run in &plan.runs {
        let kind = (run.task.clone(), run.label.clone());
        if !kinds.contains(&kind) {
            kinds.push(kind);
        }
    }
    let (mut total_h, mut left) = (0.0, 0);
    for (task, label) in kinds {
        let runs: Vec<_> =
            plan.runs.iter().filter(|r| r.task == task && r.label == label).collect();
        let todo = runs.iter().filter(|r| run_state(&r.dir) != RunState::Finished).count();
        let first = runs[0];
        let mut config = Config::resolve(&first.task, first.method, None, &first.sets)?;
        if first.dataset.is_none() {
            config.offline_steps = 0; // no offline phase without offline data (tdmpc)
        }
        let (parts, episode_steps) = fowm_agent::measure_run_parts(
            &first.task,
            first.obs,
            first.method,
            &config,
            device,
            2,
        )?;
        let estimate =
            fowm_agent::RunEstimate::new(parts, fowm_agent::RunBudget::of(&config, episode_steps));
        total_h += todo as f64 * estimate.total_s() / 3600.0;
        left += todo;
        let h = |s: f64| s / 3600.0;
        println!(
            "{:44} {todo:>4} {:>10.1} {:>8.1} {:>11.2} {:>9.2} {:>8.2} {:>7.2} {:>8.2}",
            format!("{task} {label}"),
            parts.update_ms,
            parts.plan_ms,
            parts.env_step_ms,
            h(estimate.offline_s),
            h(estimate.online_s),
            h(estimate.evaluation_s),
            h(estimate.total_s())
        );
    }
    match &options.executor {
        Executor::Local { parallel } => println!(
            "the {left} runs left: {total_h:.1} h of runs, about {:.1} h with --parallel {parallel} \
             (if each run keeps this speed on its share of the cores)",
            total_h / *parallel as f64
        ),
        Executor::Slurm(_) => println!(
            "the runs left: {total_h:.1} h of runs on nodes like this one, spread over as many \
             at once as the cluster gives the array"
        ),
    }
    Ok(())
}

/// `sweep --executor`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum ExecutorChoice {
    Local,
    Slurm,
}

/// Serves until SIGINT or SIGTERM, then saves a checkpoint.
fn run_serve(args: ServeArgs) -> anyhow::Result<()> {
    args.threads.apply();
    use signal_hook::consts::{SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
    let listen = if args.listen.is_empty() && args.connect.is_empty() && args.zenoh_config.is_none()
    {
        vec!["tcp/127.0.0.1:7448".to_owned()]
    } else {
        args.listen.clone()
    };
    // Joining a router only: a client session, which listens nowhere (a peer would listen on
    // every address by zenoh's defaults).
    let mode = if listen.is_empty() && !args.connect.is_empty() {
        fowm_client::Mode::Client
    } else {
        fowm_client::Mode::Peer
    };
    let options = fowm_agent::service::ServeOptions {
        name: args.name.clone(),
        namespace: args.namespace.clone(),
        session: fowm_client::SessionOptions {
            mode,
            listen: listen.clone(),
            connect: args.connect.clone(),
            zenoh_config: args.zenoh_config.clone(),
            ..Default::default()
        },
        checkpoint: args.checkpoint.clone(),
        dataset: args.dataset.clone(),
        learn: args.learn,
        device: args.device.device()?,
        learner_key: args
            .learner_key_file
            .as_deref()
            .map(|path| fowm_client::signing::read_trusted_identity(path, "the learner key"))
            .transpose()
            .map_err(|e| anyhow::anyhow!(e))?,
        identity: args
            .identity_file
            .as_deref()
            .map(|path| fowm_client::SigningKey::read_or_create(path, "the agent's identity key"))
            .transpose()
            .map_err(|e| anyhow::anyhow!(e))?,
        caller_idle_timeout: std::time::Duration::try_from_secs_f64(args.caller_idle_timeout)
            .ok()
            .filter(|t| !t.is_zero())
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--caller-idle-timeout {} must be a positive number of seconds",
                    args.caller_idle_timeout
                )
            })?,
    };
    options.session.check_exposure(args.insecure)?;
    let service = fowm_agent::service::AgentService::start(&options)?;
    anyhow::ensure!(
        service.task() == args.task,
        "{} holds an agent for {}, not {}",
        args.checkpoint.display(),
        service.task(),
        args.task
    );
    println!(
        "fowm-agent serve {} ready (namespace {}, listen {}{})",
        service.name(),
        args.namespace,
        listen.join(" "),
        if args.learn { ", learning" } else { "" }
    );
    use std::io::Write;
    let _ = std::io::stdout().flush();
    signals.forever().next();
    let saved = service.shutdown()?;
    if args.learn {
        println!("saved {}", saved.display());
    } else {
        println!("learned nothing: {} is unchanged", saved.display());
    }
    Ok(())
}

/// What `train` runs: the task, method, dataset and config given, or with `--resume` the run's
/// own (flags that contradict them are refused).
fn run_description(args: &TrainArgs) -> anyhow::Result<(String, Method, Option<PathBuf>, Config)> {
    if !args.resume {
        let task = args.task.clone().context("--task is needed to start a run")?;
        let method = args.method.unwrap_or(Method::Fowm);
        let config = Config::resolve(&task, method, args.config.as_deref(), &args.sets)?;
        return Ok((task, method, args.dataset.clone(), config));
    }
    anyhow::ensure!(
        args.sets.is_empty() && args.config.is_none(),
        "--set and --config do not apply with --resume: the run keeps its {} (edit it there, \
         e.g. train_steps to extend the run)",
        args.out.join("config.toml").display()
    );
    let (info, config) = fowm_lab::run::read_run(&args.out)
        .with_context(|| format!("cannot resume: {} holds no run", args.out.display()))?;
    let differs = |given: Option<String>, own: String, what: &str| match given {
        Some(given) if given != own => Err(anyhow::anyhow!(
            "cannot resume: the run in {} has {what} {own}, not {given}",
            args.out.display()
        )),
        _ => Ok(()),
    };
    differs(args.task.clone(), info.task.clone(), "task")?;
    differs(args.method.map(|m| m.to_string()), info.method.to_string(), "method")?;
    let place = |d: &PathBuf| d.canonicalize().unwrap_or(d.clone()).display().to_string();
    differs(
        args.dataset.as_ref().map(place),
        info.dataset.as_ref().map_or("none".into(), place),
        "dataset",
    )?;
    Ok((info.task, info.method, info.dataset, config))
}

fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    args.threads.apply();
    let (task, method, dataset, config) = run_description(&args)?;
    let options = TrainOptions {
        task,
        method,
        dataset,
        out: args.out.clone(),
        config,
        seed: args.seed,
        device: args.device.device()?,
        source: args.env.source(),
        obs: args.obs,
        resume: args.resume,
        progress: Display::Auto,
        keep_episodes: args.keep_episodes.clone(),
        robot: args.env.robot_options(),
        envs: args.envs,
        video: args.video_every.map(|every| VideoSchedule { every, size: args.video_size }),
        init_from: args.init_from.map(|path| InitOptions {
            path,
            optimiser: args.init_optimiser,
            partial: args.init_partial,
        }),
        tensorboard: !args.no_tb,
    };
    let summary = fowm_agent::train(&options)?;
    let first = summary.evaluations.first();
    let last = summary.evaluations.last();
    if let (Some((_, first)), Some((_, last))) = (first, last) {
        let (before, after) = match (summary.score(first), summary.score(last)) {
            (Some(before), Some(after)) => {
                (format!("normalised score (D4RL) {before:.1}"), format!("{after:.1}"))
            }
            _ => (
                format!("success {:.0} %", 100.0 * first.success_rate),
                format!("{:.0} %", 100.0 * last.success_rate),
            ),
        };
        println!(
            "{}: {before} before training, {after} after ({} evaluations; {})",
            args.out.display(),
            summary.evaluations.len(),
            args.out.join("eval.csv").display()
        );
    }
    if args.video_every.is_some() {
        println!("evaluation videos in {}", args.out.join("videos").display());
    }
    if let Some(dir) = &args.keep_episodes {
        let manifest = fowm_data::Manifest::read(dir)?;
        println!(
            "kept {} episodes ({} steps) in {}",
            manifest.episodes,
            manifest.steps,
            dir.display()
        );
    }
    Ok(())
}

fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    args.threads.apply();
    let device = args.device.device()?;
    let (info, config, learner) = fowm_agent::load_agent(&args.checkpoint, device)?;
    let config = config.with_acting_sets(&args.sets)?;
    let video = args.video.map(|dir| Video::new(dir, args.video_size, config.action_repeat));
    if let Some(video) = &video {
        video.prepare("--video")?;
    }
    if let Some(path) = &args.csv {
        let parent = path.parent().filter(|p| !p.as_os_str().is_empty());
        anyhow::ensure!(
            !path.is_dir() && parent.is_none_or(Path::is_dir),
            "--csv {}: not a file in an existing folder",
            path.display()
        );
    }
    let task = args.task.unwrap_or(info.task.clone());
    let maker = EnvMaker::connect(&args.env.source())?.with_robot(args.env.robot_options());
    let mut env = maker.make(&task, &info.env_options(&config))?;
    let mut actor = fowm_agent::Actor::new(learner.method, &config);
    if args.policy == EvalPolicy::Pi {
        actor = actor.policy_only();
    }
    let plan = fowm_agent::EvalPlan {
        episodes: args.episodes,
        display: Display::Auto,
        video: video.as_ref(),
        expert_gap: args.expert_gap,
        first_seed: args.seed,
    };
    let e = fowm_agent::evaluate(env.as_mut(), &learner, &mut actor, &plan)?;
    for r in &e.episodes {
        println!(
            "episode {} (seed {}): return {:.3}, success {}, {} steps{}",
            r.episode,
            r.seed,
            r.episode_reward,
            r.episode_success as u8,
            r.episode_length,
            r.predicted_return.map_or(String::new(), |p| format!(", model's return {p:.3}"))
        );
    }
    println!(
        "{task}: success rate {:.1} %, mean episode reward {:.3} over {} episodes",
        100.0 * e.success_rate,
        e.episode_reward,
        args.episodes
    );
    if let Some(gap) = e.mean_of(|r| r.expert_gap) {
        println!("mean distance to the scripted expert's action: {gap:.4} per step");
    }
    if let Some(share) = e.mean_of(|r| r.pi_elite_share) {
        let mean = |f: fn(&fowm_agent::EpisodeRecord) -> Option<f64>| e.mean_of(f).unwrap_or(0.0);
        println!(
            "planner: {:.1} % of the final elites from π; mean penalty λ·u {:.4} against mean \
             |value| {:.4}; the model's return {:.3} against the env's {:.3} (mean |R − r| {:.4} \
             per step)",
            100.0 * share,
            mean(|r| r.penalty),
            mean(|r| r.abs_value),
            mean(|r| r.predicted_return),
            e.episode_reward,
            mean(|r| r.reward_error),
        );
    }
    if let Some(path) = &args.csv {
        fowm_agent::write_episodes(path, &e.episodes)?;
        println!("episodes: {}", path.display());
    }
    if let Some(video) = &video {
        println!("videos: {}", video.dir.display());
    }
    Ok(())
}

fn run_bench(args: BenchArgs) -> anyhow::Result<()> {
    let runs = args.runs.max(1);
    let reference = match args.reference {
        Some(tree) => Some(fowm_agent::Reference::locate(tree, args.reference_python, runs)?),
        None => None,
    };
    let cases: Vec<&str> = match args.case.is_empty() {
        true => fowm_agent::BENCH_CASES.to_vec(),
        false => args.case.iter().map(String::as_str).collect(),
    };
    let plan = fowm_agent::BenchPlan {
        runs,
        rounds: args.rounds.max(1),
        cases,
        run_estimate: args.run_estimate,
    };
    fowm_agent::bench(args.device.device()?, &plan, reference.as_ref())
}

fn run_compare(args: CompareArgs) -> anyhow::Result<()> {
    let maker = EnvMaker::connect(&args.env.source())?.with_robot(args.env.robot_options());
    let r = fowm_agent::compare_precision(
        &args.checkpoint,
        args.states,
        args.episodes,
        args.updates,
        &maker,
    )?;
    println!("{}: float32 model against the bfloat16 planner copy", args.checkpoint.display());
    println!(
        "  final elites shared, mean over {} states: {:.1} %",
        r.states,
        100.0 * r.elite_overlap
    );
    println!(
        "  chosen action distance: mean {:.4}, max {:.4} (actions in [-1, 1])",
        r.action_distance.0, r.action_distance.1
    );
    println!(
        "  float32 against float32 with other seeds (planning's own noise): elites shared {:.1} %, \
         action distance mean {:.4}",
        100.0 * r.seed_elite_overlap,
        r.seed_action_distance
    );
    for (name, e) in [("float32", r.float32), ("bfloat16", r.bfloat16)] {
        println!(
            "  {name:8} success {:5.1} %, mean episode reward {:.3} over {} episodes",
            100.0 * e.success_rate,
            e.episode_reward,
            r.episodes
        );
    }
    let u = &r.updates;
    match u.bfloat16_vs_float32 {
        Some(d) => println!(
            "  after {} updates: bfloat16 autocast ends {:.2} % of the float32 updates' own \
             distance from float32's weights; another batch order ends {:.2} %",
            u.count,
            100.0 * d,
            100.0 * u.other_batches_vs_float32
        ),
        None => println!("  updates: this CPU has no AMX-BF16, so updates run in float32"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_argument_has_help_text() {
        use clap::CommandFactory;
        fowm_common::cli::assert_every_argument_has_help(&Cli::command());
    }
}
