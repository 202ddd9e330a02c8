//! `fowm-agent bench`: one update (state only, and rgb + state) and one planned action at the
//! paper's sizes, timed next to the PyTorch reference (scripts/bench_reference.py: the same
//! computations written as the original code is, fp32) run in the same run, and next to the
//! figures issue 5 gives for the reference on this machine; with the planner's achieved GFLOP/s.

use crate::config::Config;
use crate::learner::{Learner, Method};
use crate::model::{ObsBatch, ObsSpec, Told};
use crate::planner::Planner;
use crate::replay::{sample_balanced, Layout, ReplayBuffer, StoredEpisode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use tch::{Device, Tensor};

/// The reference implementation's times on this machine as issue 5 gives them, in ms.
pub const REFERENCE_UPDATE_RGB_MS: f64 = 1987.0;
pub const REFERENCE_UPDATE_STATE_MS: f64 = 221.0;
pub const REFERENCE_PLAN_MS: f64 = 546.0;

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

fn learner(spec: &ObsSpec, config: &Config, device: Device) -> anyhow::Result<Learner> {
    let model = Told::new(spec, 4, config, device)?;
    let target = Told::new(spec, 4, config, device)?;
    Ok(Learner::new(Method::Fowm, config.clone(), model, target, 0))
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

/// The PyTorch reference, run one case at a time (scripts/bench_reference.py).
pub struct Reference {
    python: std::path::PathBuf,
    script: std::path::PathBuf,
    runs: usize,
}

impl Reference {
    /// The script above this binary, run with `python` (default: the repository's .venv).
    pub fn locate(python: Option<std::path::PathBuf>, runs: usize) -> anyhow::Result<Self> {
        use anyhow::Context;
        let root = std::env::current_exe()?
            .ancestors()
            .find(|dir| dir.join("scripts/bench_reference.py").exists())
            .map(std::path::Path::to_path_buf)
            .context("scripts/bench_reference.py not found above this binary: run from the repository, or pass --no-reference")?;
        let python = python.unwrap_or_else(|| root.join(".venv/bin/python"));
        Ok(Self { python, script: root.join("scripts/bench_reference.py"), runs })
    }

    /// Mean ms of `case` (`update_rgb`, `update_state`, `plan`), and which torch ran it with how
    /// many threads.
    fn measure(&self, case: &str) -> anyhow::Result<(f64, String)> {
        use anyhow::Context;
        let out = std::process::Command::new(&self.python)
            .arg(&self.script)
            .args(["--json", "--runs", &self.runs.to_string(), "--case", case])
            .output()
            .with_context(|| format!("cannot run {}", self.python.display()))?;
        anyhow::ensure!(
            out.status.success(),
            "the reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        let last = stdout.lines().last().unwrap_or_default();
        let figures: std::collections::BTreeMap<String, serde_json::Value> =
            serde_json::from_str(last)
                .with_context(|| format!("the reference printed {last:?}, not its JSON figures"))?;
        let ms = figures
            .get(&format!("{case}_ms"))
            .and_then(|v| v.as_f64())
            .context("no time in the reference's figures")?;
        let field = |key: &str| {
            figures
                .get(key)
                .map_or("?".to_owned(), |v| v.as_str().map_or(v.to_string(), str::to_owned))
        };
        let about = format!("torch {}, {} threads", field("torch"), field("threads"));
        Ok((ms, about))
    }
}

/// The cases, by the reference script's names.
pub const CASES: [&str; 3] = ["update_rgb", "update_state", "plan"];

/// What `fowm-agent bench` times.
pub struct BenchPlan<'a> {
    /// Timed runs per case and round (after one warm-up).
    pub runs: usize,
    /// Rounds of reference-then-ours per case.
    pub rounds: usize,
    /// Names from [`CASES`].
    pub cases: Vec<&'a str>,
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

/// One timed case over the rounds: ours, and the reference run just before ours in each round.
struct Timings {
    ours: Vec<f64>,
    reference: Vec<f64>,
}

impl Timings {
    /// The table row: medians of ours and of the reference, the median of the rounds' ratios (each
    /// listed when there are several), and the ratio to the issue's figure.
    fn row(&self, name: &str, issue: f64) -> String {
        let ms = median(self.ours.clone());
        let (reference_ms, speedup, rounds) = if self.reference.is_empty() {
            ("-".to_owned(), "-".to_owned(), String::new())
        } else {
            let ratios: Vec<f64> =
                self.reference.iter().zip(&self.ours).map(|(r, o)| r / o).collect();
            let listed = ratios.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(" ");
            let rounds =
                if ratios.len() > 1 { format!("   (rounds: {listed})") } else { String::new() };
            (
                format!("{:.0}", median(self.reference.clone())),
                format!("{:.2}x", median(ratios)),
                rounds,
            )
        };
        format!(
            "{name:36} {ms:10.1} {reference_ms:>12} {speedup:>8} {issue:10.0} {:7.2}x{rounds}",
            issue / ms
        )
    }
}

pub fn run(device: Device, plan: &BenchPlan, reference: Option<&Reference>) -> anyhow::Result<()> {
    crate::runtime::keep_freed_memory();
    let config = Config::default();
    let runs = plan.runs;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!("fowm-agent bench: batch {}, horizon {}, {} Q heads, MLP {}, latent {}, {} libtorch threads, {device:?}", config.batch_size, config.horizon, config.num_q, config.mlp_dim, config.latent_dim, tch::get_num_threads());
    // In each round the reference case runs just before ours, so that the machine's drift hits
    // both alike.
    let mut about = None;
    let mut reference_ms = |case: &str, into: &mut Vec<f64>| -> anyhow::Result<()> {
        if let Some(r) = reference {
            let (ms, what) = r.measure(case)?;
            about.get_or_insert(what);
            into.push(ms);
        }
        Ok(())
    };
    println!(
        "{:36} {:>10} {:>12} {:>8} {:>10} {:>8}",
        "", "ours ms", "reference ms", "speed-up", "issue's ms", "speed-up"
    );
    for &case in &plan.cases {
        let (name, spec, issue) = match case {
            "update_rgb" => (
                "update, rgb 84² + state (4)",
                ObsSpec { state_dim: Some(4), rgb_shape: Some([3, 84, 84]) },
                REFERENCE_UPDATE_RGB_MS,
            ),
            "update_state" => (
                "update, state only (35)",
                ObsSpec { state_dim: Some(35), rgb_shape: None },
                REFERENCE_UPDATE_STATE_MS,
            ),
            "plan" => (
                "plan one action",
                ObsSpec { state_dim: Some(4), rgb_shape: Some([3, 84, 84]) },
                REFERENCE_PLAN_MS,
            ),
            other => anyhow::bail!("unknown bench case {other:?}; expected one of {CASES:?}"),
        };
        let mut learner = learner(&spec, &config, device)?;
        if case != "plan" {
            let layout = Layout {
                state_dim: spec.state_dim.unwrap_or(0) as usize,
                rgb_shape: spec.rgb_shape.map(|s| s.map(|x| x as usize)),
                action_dim: 4,
            };
            let buffer = random_buffer(layout, config.horizon, 40, &mut rng);
            let mut timings = Timings { ours: Vec::new(), reference: Vec::new() };
            for _ in 0..plan.rounds {
                reference_ms(case, &mut timings.reference)?;
                timings.ours.push(time_ms(1, runs, || {
                    let batch = sample_balanced(
                        Some(&buffer),
                        None,
                        config.batch_size,
                        1.0,
                        0.4,
                        device,
                        &mut rng,
                    )
                    .expect("a batch");
                    learner.update(&batch);
                }));
            }
            println!("{}", timings.row(name, issue));
            continue;
        }
        let mut planner = Planner::new(&config, config.uncertainty_cost);
        let obs = ObsBatch {
            state: Some(Tensor::zeros([1, 4], (tch::Kind::Float, device))),
            rgb: Some(Tensor::zeros([1, 3, 84, 84], (tch::Kind::Uint8, device))),
        };
        let bf16 = learner.model.copy_in(tch::Kind::BFloat16)?;
        let mut reference = Vec::new();
        let (mut fp32_ms, mut bf16_ms) = (Vec::new(), Vec::new());
        for _ in 0..plan.rounds {
            reference_ms(case, &mut reference)?;
            for (model, into) in [(&learner.model, &mut fp32_ms), (&bf16, &mut bf16_ms)] {
                into.push(time_ms(1, runs, || {
                    planner.plan(model, &obs, true, &mut rng);
                }));
            }
        }
        let gflop = planner_flops(&config, 4) / 1e9;
        for (precision, ours) in [("fp32", fp32_ms), ("bf16", bf16_ms)] {
            let timings = Timings { ours, reference: reference.clone() };
            println!("{}", timings.row(&format!("{name}, {precision}"), issue));
            println!(
                "{:36} ({gflop:.1} GFLOP per action: {:.1} GFLOP/s; reference {})",
                "",
                gflop / (median(timings.ours.clone()) / 1e3),
                if reference.is_empty() {
                    "-".to_owned()
                } else {
                    format!("{:.1}", gflop / (median(reference.clone()) / 1e3))
                }
            );
        }
        println!(
            "(plan: {}+{} samples, {} iterations, horizon {}; reference figures are fp32)",
            config.num_samples,
            config.policy_samples(),
            config.iterations,
            config.horizon
        );
    }
    if let Some(about) = about {
        println!("(reference: scripts/bench_reference.py, {about}; in each of {} round(s) it ran just before ours)", plan.rounds);
    }
    Ok(())
}
