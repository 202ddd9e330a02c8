//! `fowm-agent bench`: one update (rgb + state, and state only) and one planned action at the
//! paper's sizes, each against its target; with `--reference PATH`, timed next to the authors' own
//! code run from that source tree (scripts/bench_authors.py) in the same run; with
//! `--run-estimate`, the wall time of a paper-budget xArm run from the measured parts.

use crate::learner::{Learner, Method};
use crate::model::{ObsBatch, ObsSpec, Told};
use crate::planner::Planner;
use crate::replay::{sample_balanced, Layout, ReplayBuffer, StoredEpisode};
use anyhow::Context;
use fowm_envs::{EnvOptions, ObsMode};
use fowm_lab::config::Config;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

/// The targets (issue 18), in ms: one update with rgb + state, one with state only, one planned
/// action (with the bf16 planning copy; in fp32 throughout, the fallback should the bf16 A/B rule
/// bf16 out, 200 ms).
pub const TARGET_UPDATE_RGB_MS: f64 = 400.0;
pub const TARGET_UPDATE_STATE_MS: f64 = 40.0;
pub const TARGET_PLAN_MS: f64 = 100.0;
pub const TARGET_PLAN_FP32_MS: f64 = 200.0;

/// The cases, by the reference script's names.
pub const CASES: [&str; 3] = ["update_rgb", "update_state", "plan"];

/// The action dimension of every bench model (xarm/lift's: xyz and the gripper).
const ACTION_DIM: i64 = 4;
/// The state sizes: with images (end-effector xyz and gripper angle), and alone (xarm/push's).
const RGB_STATE_DIM: i64 = 4;
const STATE_DIM: i64 = 35;
/// The task whose preset, env and episode length the run estimate uses.
const ESTIMATE_TASK: &str = "xarm/push";

/// What `fowm-agent bench` times.
pub struct BenchPlan<'a> {
    /// Timed runs per case and round (after one warm-up).
    pub runs: usize,
    /// Rounds of reference-then-ours per case.
    pub rounds: usize,
    /// Names from [`CASES`].
    pub cases: Vec<&'a str>,
    /// Whether to print the run estimate after the table (needs every case).
    pub run_estimate: bool,
}

/// The authors' code, run one case at a time from their source tree by scripts/bench_authors.py.
pub struct Reference {
    python: PathBuf,
    script: PathBuf,
    tree: PathBuf,
    runs: usize,
}

impl Reference {
    /// The authors' source tree `tree` (`--reference`), run by the script above this binary with
    /// `python` (default: the repository's .venv).
    pub fn locate(tree: PathBuf, python: Option<PathBuf>, runs: usize) -> anyhow::Result<Self> {
        let tdmpc = tree.join("src/algorithm/tdmpc.py");
        anyhow::ensure!(
            tdmpc.is_file(),
            "--reference {}: {} not found; it must be the authors' fowm source tree (e.g. \
             ../shared/reference/fowm)",
            tree.display(),
            tdmpc.display()
        );
        let root = std::env::current_exe()?
            .ancestors()
            .find(|dir| dir.join("scripts/bench_authors.py").exists())
            .map(Path::to_path_buf)
            .context("scripts/bench_authors.py not found above this binary: run the bench from the repository, or leave out --reference")?;
        let python = python.unwrap_or_else(|| root.join(".venv/bin/python"));
        anyhow::ensure!(
            python.exists(),
            "{} not found: pass --reference-python PATH (a Python with torch and numpy)",
            python.display()
        );
        Ok(Self { python, script: root.join("scripts/bench_authors.py"), tree, runs })
    }

    /// `case` (one of [`CASES`]) timed with as many torch threads as ours use.
    fn measure(&self, case: &str) -> anyhow::Result<ReferenceFigures> {
        let out = std::process::Command::new(&self.python)
            .arg(&self.script)
            .arg("--reference")
            .arg(&self.tree)
            .args(["--json", "--case", case])
            .args(["--runs", &self.runs.to_string()])
            .args(["--threads", &tch::get_num_threads().to_string()])
            .output()
            .with_context(|| format!("cannot run {}", self.python.display()))?;
        anyhow::ensure!(
            out.status.success(),
            "{} failed on case {case}: {}",
            self.script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        parse_figures(&String::from_utf8_lossy(&out.stdout), case)
    }
}

/// What the reference script measured of one case.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceFigures {
    pub ms: f64,
    /// The GFLOP of one call, as torch's FlopCounterMode counts them (matmuls and convolutions).
    pub gflop: Option<f64>,
    /// Which torch ran it with how many threads.
    pub about: String,
}

/// The figures of `case` in the reference script's output (its last line is one JSON object:
/// `{case}_ms`, `{case}_gflop`, `torch`, `threads`).
pub fn parse_figures(stdout: &str, case: &str) -> anyhow::Result<ReferenceFigures> {
    let last = stdout.lines().last().unwrap_or_default();
    let figures: BTreeMap<String, serde_json::Value> = serde_json::from_str(last)
        .with_context(|| format!("the reference printed {last:?}, not its JSON figures"))?;
    let ms = figures
        .get(&format!("{case}_ms"))
        .and_then(serde_json::Value::as_f64)
        .with_context(|| format!("no {case}_ms in the reference's figures {last}"))?;
    let field = |key: &str| {
        figures.get(key).map_or("?".to_owned(), |v| v.as_str().map_or(v.to_string(), str::to_owned))
    };
    let gflop = figures.get(&format!("{case}_gflop")).and_then(serde_json::Value::as_f64);
    let about = format!("torch {}, {} threads", field("torch"), field("threads"));
    Ok(ReferenceFigures { ms, gflop, about })
}

fn median(values: &[f64]) -> f64 {
    let mut values = values.to_vec();
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

/// The table's column names, aligned with [`row`].
pub fn header() -> String {
    format!(
        "{:36} {:>10} {:>12} {:>8} {:>10} {:>4}",
        "", "ours ms", "authors' ms", "speed-up", "target ms", "met"
    )
}

/// One table row: the median of ours, the median of the reference (`-` without one), the median
/// of the rounds' ratios (each listed when there are several), the target and whether our median
/// meets it.
pub fn row(name: &str, ours: &[f64], reference: &[f64], target_ms: f64) -> String {
    let ms = median(ours);
    let (reference_ms, speedup, rounds) = if reference.is_empty() {
        ("-".to_owned(), "-".to_owned(), String::new())
    } else {
        let ratios: Vec<f64> = reference.iter().zip(ours).map(|(r, o)| r / o).collect();
        let listed = ratios.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(" ");
        let rounds =
            if ratios.len() > 1 { format!("   (rounds: {listed})") } else { String::new() };
        (format!("{:.0}", median(reference)), format!("{:.2}x", median(&ratios)), rounds)
    };
    let met = if ms <= target_ms { "yes" } else { "no" };
    format!("{name:36} {ms:10.1} {reference_ms:>12} {speedup:>8} {target_ms:10.0} {met:>4}{rounds}")
}

/// A buffer of random episodes (25 steps, as xArm at action repeat 2).
fn random_buffer(
    layout: Layout,
    horizon: usize,
    episodes: usize,
    rng: &mut impl Rng,
) -> ReplayBuffer {
    let mut buffer = ReplayBuffer::new(layout, horizon, 0.6, None);
    let t = 25;
    let rgb_len = layout.rgb_shape.map_or(0, |s| s.iter().product());
    for _ in 0..episodes {
        let episode = StoredEpisode::new(
            (0..(t + 1) * layout.state_dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
            (0..(t + 1) * rgb_len).map(|_| rng.random()).collect(),
            (0..t * layout.action_dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
            (0..t).map(|_| rng.random_range(-1.0..0.0)).collect(),
            vec![0.0; t],
        );
        buffer.push(episode).expect("a well-formed episode");
    }
    buffer
}

/// Mean ms of `f` over `runs` runs after `warmup`.
fn time_ms(warmup: usize, runs: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    let started = Instant::now();
    for _ in 0..runs {
        f();
    }
    started.elapsed().as_secs_f64() * 1e3 / runs as f64
}

/// Multiply-adds of one MLP forward of `widths` for `rows` rows, as FLOPs (2 per multiply-add).
fn mlp_flops(widths: &[i64], rows: f64) -> f64 {
    widths.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64 * rows).sum()
}

/// The planner's FLOPs per action: per iteration and horizon step, dynamics, reward and the Q
/// ensemble over the population, plus π and the Q ensemble at the terminal latent.
pub fn planner_flops(config: &Config, action_dim: i64) -> f64 {
    let (l, h, a) = (config.latent_dim, config.mlp_dim, action_dim);
    let population = (config.num_samples + config.policy_samples()) as f64;
    let za = [l + a, h, h];
    let head = |out: i64| -> Vec<i64> { [&za[..], &[out]].concat() };
    let per_step = mlp_flops(&head(l), population)
        + mlp_flops(&head(1), population) * (1.0 + config.num_q as f64);
    let terminal = mlp_flops(&[l, h, h, a], population)
        + mlp_flops(&head(1), population) * config.num_q as f64;
    let policy_prior = (mlp_flops(&[l, h, h, a], 1.0) + mlp_flops(&head(l), 1.0))
        * config.policy_samples() as f64
        * config.horizon as f64;
    config.iterations as f64 * (per_step * config.horizon as f64 + terminal) + policy_prior
}

/// The observations of the rgb + state cases and of the state-only one.
fn spec(rgb: bool) -> ObsSpec {
    match rgb {
        true => ObsSpec { state_dim: Some(RGB_STATE_DIM), rgb_shape: Some([3, 84, 84]) },
        false => ObsSpec { state_dim: Some(STATE_DIM), rgb_shape: None },
    }
}

/// One round's timing of a case of ours: mean ms over the bench's runs.
type Timer = Box<dyn FnMut() -> f64>;

/// Times one update on batches sampled from a buffer of 40 random episodes.
fn update_timer(
    spec: &ObsSpec,
    action_dim: i64,
    config: &Config,
    device: Device,
    runs: usize,
) -> anyhow::Result<Timer> {
    let model = Told::new(spec, action_dim, config, device)?;
    let target = Told::new(spec, action_dim, config, device)?;
    let mut learner = Learner::new(Method::Fowm, config.clone(), model, target, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let layout = Layout {
        state_dim: spec.state_dim.unwrap_or(0) as usize,
        rgb_shape: spec.rgb_shape.map(|s| s.map(|x| x as usize)),
        action_dim: action_dim as usize,
    };
    let buffer = random_buffer(layout, config.horizon, 40, &mut rng);
    let batch_size = config.batch_size;
    Ok(Box::new(move || {
        time_ms(1, runs, || {
            let batch =
                sample_balanced(Some(&buffer), None, batch_size, 1.0, 0.4, device, &mut rng)
                    .expect("a batch");
            learner.update(&batch);
        })
    }))
}

/// Times one planned action (with exploration noise, as when collecting) from zero observations,
/// with the model in `kind` (float32, or the bfloat16 planning copy).
fn plan_timer(
    spec: &ObsSpec,
    action_dim: i64,
    kind: Kind,
    config: &Config,
    device: Device,
    runs: usize,
) -> anyhow::Result<Timer> {
    let mut model = Told::new(spec, action_dim, config, device)?;
    // fp32 is fp32 throughout (no bfloat16 matmuls), as the authors' planner.
    model.set_autocast(false);
    if kind != Kind::Float {
        model = model.copy_in(kind)?;
    }
    let mut planner = Planner::new(config, config.uncertainty_cost);
    let obs = ObsBatch {
        state: spec.state_dim.map(|n| Tensor::zeros([1, n], (Kind::Float, device))),
        rgb: spec.rgb_shape.map(|[c, h, w]| Tensor::zeros([1, c, h, w], (Kind::Uint8, device))),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    Ok(Box::new(move || {
        time_ms(1, runs, || {
            planner.plan(&model, &obs, true, &mut rng);
        })
    }))
}

/// A row of ours: its label, its key in the medians the run estimate reads, its target, whether
/// the authors' case computes the same, its timer.
struct Timed {
    label: &'static str,
    key: &'static str,
    target_ms: f64,
    same_as_authors: bool,
    timer: Timer,
}

/// Ours for `case`: one timer, or for the plan two (float32 model and bfloat16 copy), and with
/// `run_estimate` a third: the state-only plan in the precision training plans with.
fn timers(
    case: &str,
    config: &Config,
    device: Device,
    runs: usize,
    run_estimate: bool,
) -> anyhow::Result<Vec<Timed>> {
    let mut timed = match case {
        "update_rgb" => vec![Timed {
            label: "update, rgb 84² + state (4)",
            key: "update_rgb",
            target_ms: TARGET_UPDATE_RGB_MS,
            same_as_authors: true,
            timer: update_timer(&spec(true), ACTION_DIM, config, device, runs)?,
        }],
        "update_state" => vec![Timed {
            label: "update, state only (35)",
            key: "update_state",
            target_ms: TARGET_UPDATE_STATE_MS,
            same_as_authors: true,
            timer: update_timer(&spec(false), ACTION_DIM, config, device, runs)?,
        }],
        "plan" => {
            let mut timed = vec![Timed {
                label: "plan one action, fp32",
                key: "plan_fp32",
                target_ms: TARGET_PLAN_FP32_MS,
                same_as_authors: true,
                timer: plan_timer(&spec(true), ACTION_DIM, Kind::Float, config, device, runs)?,
            }];
            // Only where training plans in bfloat16 (`run` turned it off elsewhere).
            if config.planner_bf16 {
                timed.push(Timed {
                    label: "plan one action, bf16",
                    key: "plan_bf16",
                    target_ms: TARGET_PLAN_MS,
                    same_as_authors: true,
                    timer: plan_timer(
                        &spec(true),
                        ACTION_DIM,
                        Kind::BFloat16,
                        config,
                        device,
                        runs,
                    )?,
                });
            }
            timed
        }
        other => anyhow::bail!("unknown bench case {other:?}; expected one of {CASES:?}"),
    };
    if case == "plan" && run_estimate {
        let (label, kind, target_ms) = match config.planner_bf16 {
            true => ("plan one action, state (35), bf16", Kind::BFloat16, TARGET_PLAN_MS),
            false => ("plan one action, state (35), fp32", Kind::Float, TARGET_PLAN_FP32_MS),
        };
        timed.push(Timed {
            label,
            key: "plan_state",
            target_ms,
            same_as_authors: false,
            timer: plan_timer(&spec(false), ACTION_DIM, kind, config, device, runs)?,
        });
    }
    Ok(timed)
}

pub fn run(device: Device, plan: &BenchPlan, reference: Option<&Reference>) -> anyhow::Result<()> {
    crate::runtime::keep_freed_memory();
    anyhow::ensure!(
        !plan.run_estimate || CASES.iter().all(|c| plan.cases.contains(c)),
        "--run-estimate needs every case: leave out --case"
    );
    let mut config = Config::default();
    // Where bfloat16 would be slower (a CPU without AMX), training plans in float32: so does this.
    config.planner_bf16 &= crate::runtime::bf16_pays_off(device, config.bf16_any_cpu);
    if !config.planner_bf16 {
        println!(
            "no AMX-BF16 on this CPU: bfloat16 planning is off (training plans in float32 here)"
        );
    }
    println!("fowm-agent bench: batch {}, horizon {}, {} Q heads, MLP {}, latent {}, {} libtorch threads, {device:?}", config.batch_size, config.horizon, config.num_q, config.mlp_dim, config.latent_dim, tch::get_num_threads());
    let rates = GemmRates::measure(device, config.planner_bf16);
    println!("{}", header());
    let mut about = None;
    let mut medians = BTreeMap::new();
    let mut floors = Vec::new();
    for &case in &plan.cases {
        let mut timed = timers(case, &config, device, plan.runs, plan.run_estimate)?;
        let mut reference_ms = Vec::new();
        let mut reference_gflop = None;
        let mut ours = vec![Vec::new(); timed.len()];
        // In each round the reference case runs just before ours, so that the machine's drift
        // hits both alike.
        for _ in 0..plan.rounds {
            if let Some(r) = reference {
                let figures = r.measure(case)?;
                about.get_or_insert(figures.about);
                reference_ms.push(figures.ms);
                reference_gflop = reference_gflop.or(figures.gflop);
            }
            for (t, into) in timed.iter_mut().zip(&mut ours) {
                into.push((t.timer)());
            }
        }
        for (t, ours) in timed.iter().zip(&ours) {
            let authors: &[f64] = if t.same_as_authors { &reference_ms } else { &[] };
            println!("{}", row(t.label, ours, authors, t.target_ms));
            medians.insert(t.key, median(ours));
            // The authors' count where they compute the same; the planner's own count.
            let gflop = match (t.same_as_authors, reference_gflop, case) {
                (true, Some(counted), _) => Some(counted),
                (_, _, "plan") => Some(planner_flops(&config, ACTION_DIM) / 1e9),
                _ => None,
            };
            floors.push((t.label, gflop, median(ours)));
            if case == "plan" {
                let gflop = planner_flops(&config, ACTION_DIM) / 1e9;
                let rate = |ms: &[f64]| format!("{:.1}", gflop / (median(ms) / 1e3));
                let authors_rate = if authors.is_empty() { "-".to_owned() } else { rate(authors) };
                println!(
                    "{:36} ({gflop:.1} GFLOP per action: {} GFLOP/s; authors' {authors_rate})",
                    "",
                    rate(ours)
                );
            }
        }
        if case == "plan" {
            println!(
                "(plan: {}+{} samples, {} iterations, horizon {}; the authors' code plans in fp32)",
                config.num_samples,
                config.policy_samples(),
                config.iterations,
                config.horizon
            );
        }
    }
    if let (Some(r), Some(about)) = (reference, about) {
        println!(
            "(authors' code: {} via scripts/bench_authors.py, {about}; in each of {} round(s) it ran just before ours)",
            r.tree.display(),
            plan.rounds
        );
    }
    println!();
    println!("{}", rates.describe());
    println!("{}", floor_header());
    for (label, gflop, ours_ms) in floors {
        println!("{}", floor_row(label, gflop, ours_ms, &rates));
    }
    println!(
        "(GFLOP: the authors' code's, counted by torch's FlopCounterMode (with --reference), or the \
         planner's own count; a floor is those FLOPs at the GEMM rate; share: floor / ours)"
    );
    if plan.run_estimate {
        run_estimate(&medians, &config, plan)?;
    }
    Ok(())
}

/// GFLOP/s of a 2048³ matmul, measured in this run: float32, and bfloat16 where it pays off
/// (`bf16`: AMX-BF16 or a GPU; elsewhere it is not used and not timed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GemmRates {
    pub fp32: f64,
    pub bf16: Option<f64>,
}

impl GemmRates {
    const SIDE: i64 = 2048;

    fn measure(device: Device, bf16: bool) -> Self {
        Self {
            fp32: Self::rate(Kind::Float, device),
            bf16: bf16.then(|| Self::rate(Kind::BFloat16, device)),
        }
    }

    /// The best of 3 timed matmuls after one untimed, in GFLOP/s.
    fn rate(kind: Kind, device: Device) -> f64 {
        let n = Self::SIDE;
        let a = Tensor::randn([n, n], (kind, device));
        let b = Tensor::randn([n, n], (kind, device));
        let sync = || {
            if let Device::Cuda(index) = device {
                tch::Cuda::synchronize(index as i64);
            }
        };
        let _ = a.matmul(&b);
        sync();
        let best = (0..3)
            .map(|_| {
                let started = Instant::now();
                let c = a.matmul(&b);
                sync();
                drop(c);
                started.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        2.0 * (n * n * n) as f64 / best / 1e9
    }

    fn describe(&self) -> String {
        let bf16 = self
            .bf16
            .map_or("not used here (no AMX-BF16)".to_owned(), |r| format!("{r:.0} GFLOP/s"));
        format!(
            "floor: a {n}³ matmul runs at {:.0} GFLOP/s in fp32, bf16 {bf16} (this run)",
            self.fp32,
            n = Self::SIDE
        )
    }
}

/// The floor table's column names, aligned with [`floor_row`].
pub fn floor_header() -> String {
    format!(
        "{:36} {:>8} {:>14} {:>14} {:>10} {:>7}",
        "", "GFLOP", "fp32 floor ms", "bf16 floor ms", "ours ms", "share"
    )
}

/// One case's floor: its GFLOP (`-` when unknown), the ms those take at each GEMM rate, ours,
/// and the share of the lowest floor that ours reaches.
pub fn floor_row(name: &str, gflop: Option<f64>, ours_ms: f64, rates: &GemmRates) -> String {
    let floor = |rate: Option<f64>| Some(gflop? / rate? * 1e3);
    let (fp32, bf16) = (floor(Some(rates.fp32)), floor(rates.bf16));
    let cell =
        |v: Option<f64>, digits: usize| v.map_or("-".to_owned(), |v| format!("{v:.digits$}"));
    let lowest = bf16.or(fp32);
    let share = lowest.map(|f| format!("{:.0} %", 100.0 * f / ours_ms));
    format!(
        "{name:36} {:>8} {:>14} {:>14} {ours_ms:10.1} {:>7}",
        cell(gflop, 1),
        cell(fp32, 1),
        cell(bf16, 1),
        share.unwrap_or_else(|| "-".to_owned())
    )
}

/// An in-process env of `task` with `obs` observations and the config's image size and action
/// repeat.
fn bench_env(task: &str, obs: ObsMode, config: &Config) -> anyhow::Result<Box<dyn fowm_envs::Env>> {
    let options = EnvOptions {
        obs,
        image_size: config.img_size,
        action_repeat: config.action_repeat,
        frame_stack: 1,
        robot: Default::default(),
    };
    fowm_envs::make_with(task, &options).with_context(|| format!("cannot make {task}"))
}

/// Mean ms of one in-process agent step of `task` (the config's action repeat: that many
/// simulator steps) with `obs` observations, over `episodes` seeded episodes of random actions
/// (resets untimed); and the agent steps of an episode.
fn env_step_ms(
    task: &str,
    obs: ObsMode,
    config: &Config,
    episodes: usize,
) -> anyhow::Result<(f64, usize)> {
    step_ms(bench_env(task, obs, config)?.as_mut(), episodes)
}

/// Mean ms of one step of `env` over `episodes` seeded episodes of random actions (resets
/// untimed); and the agent steps of an episode.
fn step_ms(env: &mut dyn fowm_envs::Env, episodes: usize) -> anyhow::Result<(f64, usize)> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (mut spent, mut steps) = (Duration::ZERO, 0);
    for episode in 0..episodes {
        env.reset(Some(episode as u64))?;
        loop {
            let action = fowm_data::collect::random_action(env.spec(), &mut rng)?;
            let started = Instant::now();
            let step = env.step(&action)?;
            spent += started.elapsed();
            steps += 1;
            if step.terminated || step.truncated {
                break;
            }
        }
    }
    Ok((spent.as_secs_f64() * 1e3 / steps as f64, steps / episodes))
}

/// What a run does, in counts of the timed parts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunBudget {
    pub offline_updates: usize,
    /// Online agent steps, each a planned action, an env step and an update.
    pub online_steps: usize,
    pub evaluations: usize,
    /// Agent steps of one evaluation (episodes × episode steps), each a planned action and an
    /// env step.
    pub evaluation_steps: usize,
}

impl RunBudget {
    /// The budget of a run with `config` whose episodes have `episode_steps` agent steps: as
    /// `train` evaluates, once before the offline updates, every `offline_eval_every()` of them
    /// and at their end, then every `eval_freq` online steps and at the end.
    pub fn of(config: &Config, episode_steps: usize) -> Self {
        let offline = match config.offline_steps {
            0 => 0,
            n => 1 + n.div_ceil(config.offline_eval_every()),
        };
        Self {
            offline_updates: config.offline_steps,
            online_steps: config.train_steps,
            evaluations: offline + config.train_steps.div_ceil(config.eval_freq),
            evaluation_steps: config.eval_episodes * episode_steps,
        }
    }
}

/// The measured parts of one modality, in ms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunParts {
    pub update_ms: f64,
    pub plan_ms: f64,
    pub env_step_ms: f64,
}

/// A run's wall time by phase, in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunEstimate {
    pub offline_s: f64,
    pub online_s: f64,
    pub evaluation_s: f64,
}

impl RunEstimate {
    pub fn new(parts: RunParts, budget: RunBudget) -> Self {
        let act = parts.plan_ms + parts.env_step_ms;
        Self {
            offline_s: budget.offline_updates as f64 * parts.update_ms / 1e3,
            online_s: budget.online_steps as f64 * (act + parts.update_ms) / 1e3,
            evaluation_s: (budget.evaluations * budget.evaluation_steps) as f64 * act / 1e3,
        }
    }

    pub fn total_s(&self) -> f64 {
        self.offline_s + self.online_s + self.evaluation_s
    }

    /// One row of the estimate's table: the parts in ms, the phases and the total in hours.
    pub fn row(&self, name: &str, parts: RunParts) -> String {
        let h = |s: f64| s / 3600.0;
        format!(
            "{name:12} {:>10.1} {:>8.1} {:>11.2} {:>10.2} {:>9.2} {:>7.2} {:>8.2}",
            parts.update_ms,
            parts.plan_ms,
            parts.env_step_ms,
            h(self.offline_s),
            h(self.online_s),
            h(self.evaluation_s),
            h(self.total_s())
        )
    }
}

/// The parts of a run of `method` on `task` with `config` (and `obs`), measured here on `device`
/// (`runs` times each after one untimed): one update on batches of the task's shapes, one action
/// (a plan in the precision training plans with; IQL's π alone, timed as a plan without
/// iterations), one env step in-process; and the agent steps of a whole episode (the time limit:
/// evaluations are counted at full length, an upper bound where episodes end early).
pub fn measure_run_parts(
    task: &str,
    obs: ObsMode,
    method: Method,
    config: &Config,
    device: Device,
    runs: usize,
) -> anyhow::Result<(RunParts, usize)> {
    let mut env = bench_env(task, obs, config)?;
    let first = env.reset(Some(0))?.obs;
    let spec = ObsSpec::from_fields(&fowm_data::Episode::field_specs(&first))?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let action_dim = fowm_data::collect::random_action(env.spec(), &mut rng)?.len() as i64;
    let episode_steps = env.spec().max_episode_steps as usize;
    let update_ms = update_timer(&spec, action_dim, config, device, runs)?();
    let mut acting = config.clone();
    if method == Method::Iql {
        acting.iterations = 0;
    }
    let bf16 = acting.planner_bf16 && crate::runtime::bf16_pays_off(device, acting.bf16_any_cpu);
    let kind = if bf16 { Kind::BFloat16 } else { Kind::Float };
    let plan_ms = plan_timer(&spec, action_dim, kind, &acting, device, runs)?();
    let (env_step_ms, _) = step_ms(env.as_mut(), runs.max(2))?;
    Ok((RunParts { update_ms, plan_ms, env_step_ms }, episode_steps))
}

/// Prints the wall time of a paper-budget xArm run (the preset of [`ESTIMATE_TASK`]) for rgb +
/// state and for state alone: the updates and plans (in the precision training plans with, as
/// `bench` configured them) from the table's medians, the env steps measured here.
fn run_estimate(
    medians: &BTreeMap<&str, f64>,
    bench: &Config,
    plan: &BenchPlan,
) -> anyhow::Result<()> {
    let config = Config::resolve(ESTIMATE_TASK, Method::Fowm, None, &[])?;
    let plan_key = if bench.planner_bf16 { "plan_bf16" } else { "plan_fp32" };
    let (rgb_step_ms, episode_steps) =
        env_step_ms(ESTIMATE_TASK, ObsMode::All, &config, plan.rounds.max(2))?;
    let (state_step_ms, _) =
        env_step_ms(ESTIMATE_TASK, ObsMode::State, &config, plan.rounds.max(2))?;
    let budget = RunBudget::of(&config, episode_steps);
    let modalities = [
        (
            "rgb + state",
            RunParts {
                update_ms: medians["update_rgb"],
                plan_ms: medians[plan_key],
                env_step_ms: rgb_step_ms,
            },
        ),
        (
            "state",
            RunParts {
                update_ms: medians["update_state"],
                plan_ms: medians["plan_state"],
                env_step_ms: state_step_ms,
            },
        ),
    ];
    println!();
    println!(
        "run estimate, {ESTIMATE_TASK} at the paper's budget: {} offline updates; {} online steps \
         (a planned action, an env step of {} simulator steps, an update); {} evaluations x {} \
         steps ({} episodes; a planned action and an env step each); {} planning",
        budget.offline_updates,
        budget.online_steps,
        config.action_repeat,
        budget.evaluations,
        budget.evaluation_steps,
        config.eval_episodes,
        if bench.planner_bf16 { "bf16" } else { "fp32" }
    );
    println!(
        "{:12} {:>10} {:>8} {:>11} {:>10} {:>9} {:>7} {:>8}",
        "", "update ms", "plan ms", "env step ms", "offline h", "online h", "eval h", "total h"
    );
    for (name, parts) in modalities {
        println!("{}", RunEstimate::new(parts, budget).row(name, parts));
    }
    println!("(not counted: resets, buffer pushes, refreshing the bf16 planning copy, logging, checkpoints)");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_reference_figures_from_its_last_line() {
        let out = "Replay buffer device: cpu\n{\"plan_ms\": 512.5, \"plan_gflop\": 86.2, \"torch\": \"2.15.0\", \"threads\": 2}\n";
        let figures = parse_figures(out, "plan").unwrap();
        assert_eq!((figures.ms, figures.gflop), (512.5, Some(86.2)));
        assert_eq!(figures.about, "torch 2.15.0, 2 threads");
        let missing = parse_figures(out, "update_rgb").unwrap_err();
        assert!(format!("{missing:#}").contains("update_rgb_ms"), "{missing:#}");
        let garbled = parse_figures("Traceback ...", "plan").unwrap_err();
        assert!(format!("{garbled:#}").contains("Traceback"), "{garbled:#}");
    }

    #[test]
    fn a_floor_is_the_flops_at_the_gemm_rate() {
        let rates = GemmRates { fp32: 200.0, bf16: Some(1000.0) };
        let fields: Vec<String> = floor_row("update", Some(28.0), 280.0, &rates)["update".len()..]
            .split_whitespace()
            .map(str::to_owned)
            .collect();
        assert_eq!(fields, ["28.0", "140.0", "28.0", "280.0", "10", "%"]);
        let no_bf16 = GemmRates { fp32: 200.0, bf16: None };
        let row = floor_row("plan", Some(86.0), 860.0, &no_bf16);
        assert!(row.ends_with(" 430.0              -      860.0    50 %"), "{row:?}");
        assert!(floor_row("u", None, 5.0, &rates).ends_with("-"), "no FLOPs, no floor");
    }

    #[test]
    fn rows_give_medians_ratios_and_the_target() {
        let fields =
            |s: &str| s["name".len()..].split_whitespace().map(str::to_owned).collect::<Vec<_>>();
        // Ours alone: no reference, the target met.
        assert_eq!(
            fields(&row("name", &[30.0, 50.0, 35.0], &[], 40.0)),
            ["35.0", "-", "-", "40", "yes"]
        );
        // With the reference: the median of the rounds' ratios (2, 4, 3), each listed.
        let r = fields(&row("name", &[100.0, 50.0, 200.0], &[200.0, 200.0, 600.0], 90.0));
        assert_eq!(r, ["100.0", "200", "3.00x", "90", "no", "(rounds:", "2.00", "4.00", "3.00)"]);
        // One round: no list; a median exactly at the target meets it.
        assert_eq!(
            fields(&row("name", &[100.0], &[150.0], 100.0)),
            ["100.0", "150", "1.50x", "100", "yes"]
        );
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
    }

    #[test]
    fn the_paper_budget_and_its_estimate() {
        let config = Config::resolve("xarm/push", Method::Fowm, None, &[]).unwrap();
        let budget = RunBudget::of(&config, 25);
        // 1 before the offline updates + 50 during them, 50 online; 20 episodes of 25 steps.
        let expected = RunBudget {
            offline_updates: 25_000,
            online_steps: 25_000,
            evaluations: 101,
            evaluation_steps: 500,
        };
        assert_eq!(budget, expected);
        let parts = RunParts { update_ms: 400.0, plan_ms: 100.0, env_step_ms: 2.0 };
        let e = RunEstimate::new(parts, budget);
        assert_eq!(e.offline_s, 10_000.0);
        assert_eq!(e.online_s, 25_000.0 * 0.502);
        assert!((e.evaluation_s - 101.0 * 500.0 * 0.102).abs() < 1e-6);
        assert!((e.total_s() - (10_000.0 + 12_550.0 + 5_151.0)).abs() < 1e-6);
        let fields: Vec<String> = e.row("rgb + state", parts)["rgb + state".len()..]
            .split_whitespace()
            .map(str::to_owned)
            .collect();
        assert_eq!(fields, ["400.0", "100.0", "2.00", "2.78", "3.49", "1.43", "7.69"]);
        // No offline phase: no evaluations before or during it.
        let online_only = Config { offline_steps: 0, eval_freq: 1000, ..config };
        assert_eq!(RunBudget::of(&online_only, 25).evaluations, 25);
    }
}
