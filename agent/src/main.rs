//! `fowm-agent`: the learning process: `train` and `eval` (FOWM, TD-MPC, IQL), data collection and
//! dataset tools (`collect`, `dataset`), `bench`, and `info` (the libtorch runtime).

use clap::{Args, Parser, Subcommand, ValueEnum};
use fowm_agent::collect::{self, CollectPlan, EnvSource, Target};
use fowm_agent::dataset::{check::check, stats::Stats, Dataset};
use fowm_envs::{EnvOptions, ObsMode};
use std::io::Write;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "fowm-agent",
    version,
    about = "Offline-to-online finetuning of TD-MPC world models"
)]
struct Cli {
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
    /// Time one update and one planned action, next to the PyTorch reference run in the same run.
    Bench {
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Timed runs of each case
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Python with torch for the reference (scripts/bench_reference.py) [default: the
        /// repository's .venv/bin/python]
        #[arg(long, value_name = "PATH")]
        reference_python: Option<std::path::PathBuf>,
        /// Skip the reference run (the figures are still printed)
        #[arg(long)]
        no_reference: bool,
        /// What to time: update_rgb, update_state, plan (repeatable) [default: all]
        #[arg(long, value_name = "CASE", value_parser = clap::builder::PossibleValuesParser::new(fowm_agent::bench::CASES))]
        case: Vec<String>,
        /// Rounds of reference-then-ours per case; the ratio printed is the median of the rounds'
        #[arg(long, default_value_t = 1)]
        rounds: usize,
    },
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// Task id, e.g. xarm/reach
    #[arg(long)]
    task: String,
    /// fowm, tdmpc (from scratch), tdmpc-offline or iql
    #[arg(long, default_value = "fowm")]
    method: String,
    /// Offline dataset folder (fowm-agent collect); not used by tdmpc
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Run folder for config.toml, metrics.csv, eval.csv, checkpoint.safetensors, curve.png
    #[arg(long)]
    out: PathBuf,
    /// A TOML file of config keys over the task preset
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one config key (repeatable), e.g. --set offline_steps=2000
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// cpu or cuda
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    env: EnvArgs,
    /// Observations without a dataset (tdmpc from scratch)
    #[arg(long, value_enum, default_value = "state")]
    obs: ObsArg,
    /// Continue the run in --out from its checkpoint
    #[arg(long)]
    resume: bool,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// RUN/checkpoint.safetensors (its run folder holds config.toml and run.toml)
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task to evaluate on (default: the run's)
    #[arg(long)]
    task: Option<String>,
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// cpu or cuda
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    env: EnvArgs,
}

/// Where envs run: in-process, or on a fowm server.
#[derive(Debug, Args)]
struct EnvArgs {
    /// Run the envs on a fowm server reached at this zenoh endpoint (e.g. tcp/127.0.0.1:7447)
    #[arg(long)]
    connect: Option<String>,
    /// Key namespace of the server (with --connect)
    #[arg(long, default_value = fowm_proto::DEFAULT_NAMESPACE)]
    namespace: String,
    /// A native zenoh config file (JSON5) for the connection, e.g. with credentials (with --connect)
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<std::path::PathBuf>,
}

impl EnvArgs {
    fn source(&self) -> EnvSource {
        match &self.connect {
            Some(endpoint) => EnvSource::Remote {
                endpoint: endpoint.clone(),
                namespace: self.namespace.clone(),
                zenoh_config: self.zenoh_config.clone(),
            },
            None => EnvSource::InProcess,
        }
    }
}

#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("amount").required(true).args(["steps", "episodes"])))]
struct CollectArgs {
    /// Task id, e.g. xarm/reach
    #[arg(long)]
    task: String,
    /// scripted, scripted:noise=X (X ≥ 0 or `mixed`), random, checkpoint:PATH (a trained agent) or
    /// tdmpc-scratch (train TD-MPC from scratch, keep its first episodes)
    #[arg(long)]
    policy: String,
    /// Dataset folder to write
    #[arg(long)]
    out: PathBuf,
    /// Collect whole episodes until at least this many steps
    #[arg(long)]
    steps: Option<usize>,
    /// Collect this many episodes
    #[arg(long)]
    episodes: Option<usize>,
    /// Observations to record
    #[arg(long, value_enum, default_value = "state")]
    obs: ObsArg,
    /// Image side in pixels (rgb and all)
    #[arg(long, default_value_t = 84)]
    image_size: u32,
    /// Env steps per recorded step (the agent's default is 2)
    #[arg(long, default_value_t = 2)]
    action_repeat: u32,
    /// Envs run in parallel
    #[arg(long, default_value_t = 1)]
    envs: usize,
    #[command(flatten)]
    env: EnvArgs,
    /// Episode i resets with seed + i
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the interrupted collection in --out (same task, policy, observations and seed)
    #[arg(long)]
    resume: bool,
    /// Config override for the agent tdmpc-scratch trains (repeatable), e.g. --set seed_steps=500
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ObsArg {
    State,
    Rgb,
    All,
}

#[derive(Debug, Subcommand)]
enum DatasetCommand {
    /// Report every problem of a dataset (NaN, shapes, dtypes, action bounds, episode boundaries).
    Check { path: PathBuf },
    /// Counts, success rate and the episode-return distribution.
    Stats {
        path: PathBuf,
        /// Also write the episode-return histogram as a PNG
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Histogram bins
        #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u16).range(1..=200))]
        bins: u16,
    },
}

fn main() -> std::process::ExitCode {
    fowm_agent::runtime::keep_freed_memory();
    match run(Cli::parse().command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("fowm-agent: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> anyhow::Result<std::process::ExitCode> {
    match command {
        Command::Info => {
            let info = fowm_agent::runtime::probe();
            println!("fowm-agent {}", env!("CARGO_PKG_VERSION"));
            println!("device: {:?} (CUDA devices: {})", info.default_device, info.cuda_devices);
            println!("CPU threads: {}", info.cpu_threads);
            anyhow::ensure!(info.matmul_ok, "libtorch smoke matmul gave a wrong result");
            println!("libtorch: ok");
        }
        Command::Collect(args) => run_collect(args)?,
        Command::Train(args) => run_train(args)?,
        Command::Eval(args) => run_eval(args)?,
        Command::Bench { device, runs, reference_python, no_reference, case, rounds } => {
            let reference = if no_reference {
                None
            } else {
                Some(fowm_agent::bench::Reference::locate(reference_python, runs.max(1))?)
            };
            let cases: Vec<&str> = if case.is_empty() {
                fowm_agent::bench::CASES.to_vec()
            } else {
                case.iter().map(String::as_str).collect()
            };
            let plan =
                fowm_agent::bench::BenchPlan { runs: runs.max(1), rounds: rounds.max(1), cases };
            fowm_agent::bench::run(
                fowm_agent::trainer::device(&device)?,
                &plan,
                reference.as_ref(),
            )?
        }
        Command::Dataset(DatasetCommand::Check { path }) => {
            let problems = check(&path);
            for problem in &problems {
                println!("{problem}");
            }
            if !problems.is_empty() {
                eprintln!("{}: {} problem(s)", path.display(), problems.len());
                return Ok(std::process::ExitCode::FAILURE);
            }
            let dataset = Dataset::open(&path)?;
            println!(
                "{}: ok ({} episodes, {} steps)",
                path.display(),
                dataset.manifest.episodes,
                dataset.manifest.steps
            );
        }
        Command::Dataset(DatasetCommand::Stats { path, plot, bins }) => {
            let dataset = Dataset::open(&path)?;
            let stats = Stats::of(&dataset);
            println!(
                "dataset: {} ({}, {} observations, policy {})",
                path.display(),
                dataset.manifest.task,
                dataset.manifest.obs_mode,
                dataset.manifest.source_policy
            );
            print!("{}", stats.report(bins as usize));
            if let Some(plot) = plot {
                let (edges, counts) =
                    fowm_agent::dataset::stats::histogram(&stats.returns, bins as usize);
                let width = edges.get(1).map_or(1.0, |e| e - edges[0]);
                let title = format!("{} episode returns", dataset.manifest.task);
                fowm_agent::plot::bar_chart(
                    &plot,
                    &title,
                    "episode return",
                    &edges,
                    width,
                    &counts,
                )?;
                println!("wrote the return histogram to {}", plot.display());
            }
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn obs_mode(arg: ObsArg) -> ObsMode {
    match arg {
        ObsArg::State => ObsMode::State,
        ObsArg::Rgb => ObsMode::Rgb,
        ObsArg::All => ObsMode::All,
    }
}

fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    use fowm_agent::trainer;
    let method: fowm_agent::learner::Method = args.method.parse()?;
    let config =
        fowm_agent::config::Config::resolve(&args.task, args.config.as_deref(), &args.sets)?;
    let options = trainer::TrainOptions {
        task: args.task,
        method,
        dataset: args.dataset,
        out: args.out.clone(),
        config,
        seed: args.seed,
        device: trainer::device(&args.device)?,
        source: args.env.source(),
        obs: obs_mode(args.obs),
        resume: args.resume,
        progress: true,
    };
    let summary = trainer::train(&options)?;
    let first = summary.evaluations.first();
    let last = summary.evaluations.last();
    if let (Some(first), Some(last)) = (first, last) {
        println!(
            "{}: success {:.0} % before training, {:.0} % after ({} evaluations; {})",
            args.out.display(),
            100.0 * first.3.success_rate,
            100.0 * last.3.success_rate,
            summary.evaluations.len(),
            args.out.join("eval.csv").display()
        );
    }
    Ok(())
}

fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    use fowm_agent::trainer;
    let device = trainer::device(&args.device)?;
    let (info, config, learner) = trainer::load_agent(&args.checkpoint, device)?;
    let task = args.task.unwrap_or(info.task.clone());
    let source = args.env.source();
    let client = collect::connect(&source)?;
    let mut env =
        collect::make_env(&task, &trainer::env_options(&info, &config), &source, client.as_ref())?;
    let mut actor = trainer::Actor::new(learner.method, &config);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(info.seed);
    let e = trainer::evaluate(env.as_mut(), &learner, &mut actor, args.episodes, &mut rng)?;
    println!(
        "{task}: success rate {:.1} %, mean episode reward {:.3} over {} episodes",
        100.0 * e.success_rate,
        e.episode_reward,
        args.episodes
    );
    Ok(())
}

fn run_collect(args: CollectArgs) -> anyhow::Result<()> {
    let obs = obs_mode(args.obs);
    let target = match (args.episodes, args.steps) {
        (Some(n), _) => Target::Episodes(n),
        (None, Some(n)) => Target::Steps(n),
        (None, None) => anyhow::bail!("pass --episodes N or --steps N"),
    };
    let plan = CollectPlan {
        task: args.task,
        options: EnvOptions {
            obs,
            image_size: args.image_size,
            action_repeat: args.action_repeat,
            frame_stack: 1,
        },
        policy: args.policy,
        seed: args.seed,
        target,
        envs: args.envs,
        source: args.env.source(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        sets: args.sets,
    };
    let mut last_print = std::time::Instant::now();
    let manifest = collect::collect(&plan, &args.out, args.resume, |p| {
        if last_print.elapsed().as_secs_f64() >= 1.0 {
            last_print = std::time::Instant::now();
            eprint!(
                "\rcollect: {} episodes, {} steps, success {:.0} %, {:.0} steps/s   ",
                p.episodes,
                p.steps,
                100.0 * p.successes as f64 / p.episodes.max(1) as f64,
                p.steps as f64 / p.elapsed_seconds.max(1e-9)
            );
            let _ = std::io::stderr().flush();
        }
    })?;
    eprintln!();
    println!(
        "wrote {}: {} episodes, {} steps, success rate {}",
        args.out.display(),
        manifest.episodes,
        manifest.steps,
        manifest.success_rate.map_or("unknown".into(), |r| format!("{:.1} %", 100.0 * r))
    );
    Ok(())
}
