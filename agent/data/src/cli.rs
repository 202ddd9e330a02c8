//! The `collect` and `dataset` commands: their flags and what they run, shared by the `fowm-data`
//! binary and `fowm-agent` (which adds `checkpoint:PATH` policies).

use crate::collect::{self, AgentPolicies, CollectPlan, Target};
use crate::source::EnvArgs;
use crate::stats::{self, Stats};
use crate::{check, Dataset};
use fowm_common::progress::{self, Progress};
use fowm_envs::{EnvOptions, ObsMode};
use std::path::PathBuf;
use std::process::ExitCode;

/// `collect`: run a policy in envs and record its episodes as a dataset.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("amount").required(true).args(["steps", "episodes"])))]
pub struct CollectArgs {
    /// Task id, e.g. xarm/reach
    #[arg(long)]
    pub task: String,
    /// scripted, scripted:noise=X (X ≥ 0 or `mixed`), random, or checkpoint:PATH (a trained
    /// agent; fowm-agent only)
    #[arg(long)]
    pub policy: String,
    /// Dataset folder to write
    #[arg(long)]
    pub out: PathBuf,
    /// Collect whole episodes until at least this many steps
    #[arg(long)]
    pub steps: Option<usize>,
    /// Collect this many episodes
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Observations to record
    #[arg(long, value_enum, default_value_t = ObsMode::State)]
    pub obs: ObsMode,
    /// Image side in pixels (rgb and all)
    #[arg(long, default_value_t = 84)]
    pub image_size: u32,
    /// Env steps per recorded step (the agent's default is 2)
    #[arg(long, default_value_t = 2)]
    pub action_repeat: u32,
    /// Envs run in parallel
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    #[command(flatten)]
    pub env: EnvArgs,
    /// Episode i resets with seed + i
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue the interrupted collection in --out (same task, policy, observations and seed)
    #[arg(long)]
    pub resume: bool,
}

/// `dataset`: inspect datasets.
#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Report every problem of a dataset (NaN, shapes, dtypes, action bounds, episode boundaries).
    Check {
        /// The dataset folder
        path: PathBuf,
    },
    /// The dataset's content hash (SHA-256 of its chunks), as experiment files pin it.
    Hash {
        /// The dataset folder
        path: PathBuf,
    },
    /// Counts, success rate and the episode-return distribution.
    Stats {
        /// The dataset folder
        path: PathBuf,
        /// Also draw the episode-return histogram (.png or .svg)
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Histogram bins
        #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u16).range(1..=200))]
        bins: u16,
    },
}

/// Runs `collect` as `args` say, with progress on stderr and a summary on stdout.
pub fn run_collect(args: CollectArgs, agents: Option<&dyn AgentPolicies>) -> anyhow::Result<()> {
    let target = match (args.episodes, args.steps) {
        (Some(n), _) => Target::Episodes(n),
        (None, Some(n)) => Target::Steps(n),
        (None, None) => anyhow::bail!("pass --episodes N or --steps N"),
    };
    let plan = CollectPlan {
        task: args.task,
        options: EnvOptions {
            obs: args.obs,
            image_size: args.image_size,
            action_repeat: args.action_repeat,
            frame_stack: 1,
            robot: args.env.robot_options(),
        },
        policy: args.policy,
        seed: args.seed,
        target,
        envs: args.envs,
        source: args.env.source(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let (total, unit) = match target {
        Target::Episodes(n) => (n, "episodes"),
        Target::Steps(n) => (n, "steps"),
    };
    let mut bar = Progress::new(progress::Display::Auto, "collect", total as u64, unit);
    let manifest = collect::collect(&plan, &args.out, args.resume, agents, |p| {
        bar.set(match target {
            Target::Episodes(_) => p.episodes,
            Target::Steps(_) => p.steps,
        } as u64);
        bar.note(format!(
            "success {:.0} %, {:.0} steps/s",
            100.0 * p.successes as f64 / p.episodes.max(1) as f64,
            p.steps as f64 / p.elapsed_seconds.max(1e-9)
        ));
    })?;
    bar.finish();
    println!(
        "wrote {}: {} episodes, {} steps, success rate {}",
        args.out.display(),
        manifest.episodes,
        manifest.steps,
        manifest.success_rate.map_or("unknown".into(), |r| format!("{:.1} %", 100.0 * r))
    );
    Ok(())
}

/// Runs a `dataset` command; `check` fails (exit code 1) when it finds problems.
pub fn run_dataset(command: DatasetCommand) -> anyhow::Result<ExitCode> {
    match command {
        DatasetCommand::Hash { path } => {
            println!("{}  {}", crate::Manifest::content_hash(&path)?, path.display());
        }
        DatasetCommand::Check { path } => {
            let problems = check::check(&path);
            for problem in &problems {
                println!("{problem}");
            }
            if !problems.is_empty() {
                eprintln!("{}: {} problem(s)", path.display(), problems.len());
                return Ok(ExitCode::FAILURE);
            }
            let dataset = Dataset::open(&path)?;
            println!(
                "{}: ok ({} episodes, {} steps)",
                path.display(),
                dataset.manifest.episodes,
                dataset.manifest.steps
            );
        }
        DatasetCommand::Stats { path, plot, bins } => {
            let dataset = Dataset::open(&path)?;
            let stats = Stats::of(&dataset);
            let m = &dataset.manifest;
            println!(
                "dataset: {} ({}, {} observations, policy {})",
                path.display(),
                m.task,
                m.obs_mode,
                m.source_policy
            );
            print!("{}", stats.report(bins as usize));
            if let Some(plot) = plot {
                let (edges, counts) = stats::histogram(&stats.returns, bins as usize);
                let title = format!("{}: episode returns ({} episodes)", m.task, m.episodes);
                fowm_chart::histogram(&plot, &title, "episode return", &edges, &counts)?;
                println!("wrote the return histogram to {}", plot.display());
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
