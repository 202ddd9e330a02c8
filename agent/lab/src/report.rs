//! `fowm-agent report`: runs' evaluations (RUN/eval.csv) grouped by task and by method or variant,
//! aggregated over seeds (mean and IQM with 95 % bootstrap intervals, [`crate::stats`]) into
//! learning-curve figures (PNG and SVG, one per task and metric) and OUT/report.md, a table of the
//! performance at the end of offline pretraining, at the end of the run and over its online phase,
//! paired by seed against FOWM, and of the planner's diagnostics (RUN/eval_episodes.csv).

use crate::run::read_run;
use crate::stats::{self, Estimate, IQM_MIN_SEEDS};
use anyhow::Context;
use fowm_chart::{self as chart, Band, LineChart, Series};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// One evaluation of a run, placed on the report's x axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// Env steps online; offline evaluations before 0: (update − last offline update) × action
    /// repeat, one update drawn as wide as one agent step.
    pub x: i64,
    pub offline: bool,
    /// Success rate in %.
    pub success: f64,
    pub episode_reward: f64,
    /// D4RL's normalised score, for the tasks D4RL scores.
    pub score: Option<f64>,
    /// The planner's diagnostics of this evaluation, if RUN/eval_episodes.csv has them.
    pub diagnostics: Option<Diagnostics>,
}

/// The planner's diagnostics of one evaluation, means over its episodes' means.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Diagnostics {
    /// The final elites' uncertainty penalty λ (Σ γ^t u_t + γ^H u_H).
    pub penalty: f64,
    /// The final elites' |penalised return|.
    pub abs_value: f64,
    /// The share of the final elites that were π's samples.
    pub pi_elite_share: f64,
    /// |R(z, a) − r| between the model's and the env's reward along the episodes.
    pub reward_error: f64,
}

/// A run's evaluations and what it is.
#[derive(Clone, Debug)]
pub struct RunCurve {
    pub dir: PathBuf,
    pub task: String,
    /// The method, or `<method>-<variant>` from the sweep's folder layout.
    pub label: String,
    pub seed: u64,
    /// The name (folder) of the offline dataset it learned from, if any.
    pub dataset: Option<String>,
    pub points: Vec<Point>,
}

/// An RUN/eval.csv row.
#[derive(Debug, Deserialize)]
struct EvalRow {
    step: i64,
    env_step: i64,
    phase: String,
    episode_reward: f64,
    episode_success: f64,
    /// Written for the tasks D4RL scores.
    #[serde(default)]
    normalized_score: Option<f64>,
}

/// The run folders in `paths`: each path that holds a run (RUN/run.toml and RUN/eval.csv), and the
/// runs in the folders below each other path, sorted.
pub fn find_runs(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    fn walk(dir: &Path, found: &mut Vec<PathBuf>) -> anyhow::Result<()> {
        if dir.join("run.toml").is_file() && dir.join("eval.csv").is_file() {
            found.push(dir.to_owned());
            return Ok(());
        }
        let entries =
            std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?;
        let mut dirs: Vec<PathBuf> =
            entries.filter_map(Result::ok).map(|e| e.path()).filter(|p| p.is_dir()).collect();
        dirs.sort();
        dirs.iter().try_for_each(|d| walk(d, found))
    }
    let mut found = Vec::new();
    for path in paths {
        anyhow::ensure!(path.is_dir(), "{} is not a folder", path.display());
        walk(path, &mut found)?;
    }
    found.sort();
    found.dedup();
    Ok(found)
}

/// An RUN/eval_episodes.csv row (the columns the report reads).
#[derive(Debug, Deserialize)]
struct EpisodeRow {
    step: i64,
    phase: String,
    pi_elite_share: Option<f64>,
    penalty: Option<f64>,
    abs_value: Option<f64>,
    reward_error: Option<f64>,
}

/// Each evaluation's planner diagnostics in RUN/eval_episodes.csv by (phase, step): the means
/// over its episodes, where every episode has them (none where π acts alone, or no such file).
fn read_diagnostics(dir: &Path) -> anyhow::Result<BTreeMap<(String, i64), Diagnostics>> {
    let path = dir.join("eval_episodes.csv");
    if !path.is_file() {
        return Ok(BTreeMap::new());
    }
    let mut reader =
        csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut rounds: BTreeMap<(String, i64), Vec<Option<[f64; 4]>>> = BTreeMap::new();
    for row in reader.deserialize() {
        let row: EpisodeRow =
            row.with_context(|| format!("{}: a malformed row", path.display()))?;
        let values = match (row.penalty, row.abs_value, row.pi_elite_share, row.reward_error) {
            (Some(p), Some(v), Some(s), Some(e)) => Some([p, v, s, e]),
            _ => None,
        };
        rounds.entry((row.phase, row.step)).or_default().push(values);
    }
    let mean = |episodes: &[[f64; 4]], i: usize| {
        episodes.iter().map(|e| e[i]).sum::<f64>() / episodes.len() as f64
    };
    Ok(rounds
        .into_iter()
        .filter_map(|(round, episodes)| {
            let episodes: Vec<[f64; 4]> = episodes.into_iter().collect::<Option<_>>()?;
            let diagnostics = Diagnostics {
                penalty: mean(&episodes, 0),
                abs_value: mean(&episodes, 1),
                pi_elite_share: mean(&episodes, 2),
                reward_error: mean(&episodes, 3),
            };
            Some((round, diagnostics))
        })
        .collect())
}

/// Reads a run: its task and method (RUN/run.toml), action repeat (RUN/config.toml),
/// evaluations (RUN/eval.csv; a step logged twice, as after a resume, counts its last row) and
/// their planner diagnostics (RUN/eval_episodes.csv, where present).
pub fn read_curve(dir: &Path) -> anyhow::Result<RunCurve> {
    let (info, config) = read_run(dir)?;
    let path = dir.join("eval.csv");
    let mut reader =
        csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let rows: Vec<EvalRow> = reader
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: a malformed row", path.display()))?;
    let diagnostics = read_diagnostics(dir)?;
    let offline_end = rows.iter().filter(|r| r.phase == "offline").map(|r| r.step).max();
    let repeat = config.action_repeat as i64;
    let mut points: BTreeMap<i64, Point> = BTreeMap::new();
    for row in rows {
        let offline = match row.phase.as_str() {
            "offline" => true,
            "online" => false,
            other => anyhow::bail!("{}: unknown phase {other:?}", path.display()),
        };
        let x = match offline_end.filter(|_| offline) {
            Some(end) => (row.step - end) * repeat,
            None => row.env_step,
        };
        let (success, episode_reward) = (100.0 * row.episode_success, row.episode_reward);
        let diagnostics = diagnostics.get(&(row.phase, row.step)).copied();
        let score = row.normalized_score;
        points.insert(x, Point { x, offline, success, episode_reward, score, diagnostics });
    }
    let method = info.method.name();
    let folder = dir.parent().and_then(Path::file_name).map(|n| n.to_string_lossy().into_owned());
    let label = folder.filter(|f| f.starts_with(method)).unwrap_or_else(|| method.to_owned());
    Ok(RunCurve {
        dir: dir.to_owned(),
        task: info.task,
        label,
        seed: info.seed,
        dataset: info
            .dataset
            .as_deref()
            .and_then(Path::file_name)
            .map(|n| n.to_string_lossy().into()),
        points: points.into_values().collect(),
    })
}

/// What the report aggregates over seeds: the two metrics it charts, and the planner's
/// diagnostics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Metric {
    Success,
    Return,
    /// D4RL's normalised score.
    Score,
    Penalty,
    AbsValue,
    PiEliteShare,
    RewardError,
}

impl Metric {
    /// The two metrics charted for `runs`: D4RL's normalised score beside the return where every
    /// run has it (D4RL's tasks), else success beside return.
    fn charted(runs: &[&RunCurve]) -> [Metric; 2] {
        let scored = runs.iter().all(|r| r.points.iter().all(|p| p.score.is_some()));
        [if scored { Metric::Score } else { Metric::Success }, Metric::Return]
    }

    /// The metric at `p`, if the run recorded it.
    fn of(self, p: &Point) -> Option<f64> {
        let d = p.diagnostics;
        match self {
            Metric::Success => Some(p.success),
            Metric::Return => Some(p.episode_reward),
            Metric::Score => p.score,
            Metric::Penalty => d.map(|d| d.penalty),
            Metric::AbsValue => d.map(|d| d.abs_value),
            Metric::PiEliteShare => d.map(|d| d.pi_elite_share),
            Metric::RewardError => d.map(|d| d.reward_error),
        }
    }

    fn title(self) -> &'static str {
        match self {
            Metric::Success => "success rate (%)",
            Metric::Return => "episode return",
            Metric::Score => "normalised score (D4RL)",
            Metric::Penalty => "λ·u",
            Metric::AbsValue => "|value|",
            Metric::PiEliteShare => "π's share of elites",
            Metric::RewardError => "|R − r|",
        }
    }
}

/// A group's curve of one metric: at each x every seed has, the seeds' values.
pub struct Aggregate {
    pub seeds: usize,
    /// Each run's seed, in the order of the values.
    pub run_seeds: Vec<u64>,
    /// (x, whether offline, the seeds' values), ascending in x.
    pub points: Vec<(i64, bool, Vec<f64>)>,
    /// The largest x any seed reached (beyond the last shared one when runs differ in length).
    pub longest: i64,
}

impl Aggregate {
    /// Aligns `runs` (one group's seeds) at the x values where all of them recorded `metric`.
    pub fn of(runs: &[&RunCurve], metric: Metric) -> Self {
        let curve = |r: &RunCurve| -> Vec<(i64, f64)> {
            r.points.iter().filter_map(|p| Some((p.x, metric.of(p)?))).collect()
        };
        let curves: Vec<Vec<(i64, f64)>> = runs.iter().map(|r| curve(r)).collect();
        let offline = |x: i64| runs[0].points.iter().any(|p| p.x == x && p.offline);
        let points = stats::align(&curves).into_iter().map(|(x, v)| (x, offline(x), v)).collect();
        let longest = runs.iter().filter_map(|r| r.points.last()).map(|p| p.x).max().unwrap_or(0);
        let run_seeds = runs.iter().map(|r| r.seed).collect();
        Aggregate { seeds: runs.len(), run_seeds, points, longest }
    }

    /// The values at the end of offline pretraining (its last shared evaluation), if any.
    pub fn offline_end(&self) -> Option<&[f64]> {
        self.points.iter().rev().find(|p| p.1).map(|p| p.2.as_slice())
    }

    /// Each seed's mean over the shared evaluations of the online phase, if it has any.
    pub fn online_means(&self) -> Option<Vec<f64>> {
        let online: Vec<&(i64, bool, Vec<f64>)> = self.points.iter().filter(|p| !p.1).collect();
        let n = online.len() as f64;
        (!online.is_empty())
            .then(|| (0..self.seeds).map(|s| online.iter().map(|p| p.2[s]).sum::<f64>() / n))
            .map(Iterator::collect)
    }

    /// The values at the last shared evaluation, and its x.
    pub fn last(&self) -> Option<(i64, &[f64])> {
        self.points.last().map(|p| (p.0, p.2.as_slice()))
    }

    /// The final score of each seed: the mean of the last [`FINAL_EVALUATIONS`] shared
    /// evaluations of the last phase (online, or offline for runs without one), with the x range
    /// they span.
    pub fn final_scores(&self) -> Option<((i64, i64), Vec<f64>)> {
        let last_phase = self.points.last()?.1;
        let phase: Vec<&(i64, bool, Vec<f64>)> =
            self.points.iter().filter(|p| p.1 == last_phase).collect();
        let lastn = &phase[phase.len().saturating_sub(FINAL_EVALUATIONS)..];
        let n = lastn.len() as f64;
        let scores = (0..self.seeds).map(|s| lastn.iter().map(|p| p.2[s]).sum::<f64>() / n);
        Some(((lastn[0].0, lastn[lastn.len() - 1].0), scores.collect()))
    }
}

/// How many of a run's last evaluations its final score averages ([`Aggregate::final_scores`]):
/// one evaluation of 20 episodes swings by a binomial SD of up to 11 points.
pub const FINAL_EVALUATIONS: usize = 3;

/// The fewest seeds a 95 % interval is given for; with fewer, tables give the range (a bootstrap
/// over 3 values is their [min, max] and covers about 75 %, not 95 %).
pub const CI_MIN_SEEDS: usize = 5;

/// The group the paired comparisons are made against: `fowm` if the task has it, else the first.
fn reference_label<'a>(labels: &[&'a str]) -> Option<&'a str> {
    labels.iter().copied().find(|l| *l == "fowm").or_else(|| labels.first().copied())
}

/// `fowm-agent report`'s inputs.
pub struct ReportOptions {
    /// Run folders, or folders holding runs (e.g. a sweep's OUT).
    pub runs: Vec<PathBuf>,
    pub out: PathBuf,
}

/// Writes the figures and OUT/report.md; returns the files written.
pub fn report(options: &ReportOptions) -> anyhow::Result<Vec<PathBuf>> {
    let dirs = find_runs(&options.runs)?;
    anyhow::ensure!(!dirs.is_empty(), "no runs (folders with run.toml and eval.csv) found");
    let curves: Vec<RunCurve> = dirs.iter().map(|d| read_curve(d)).collect::<Result<_, _>>()?;
    let groups = sections(&curves);
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let mut written = Vec::new();
    let mut md = String::new();
    writeln!(md, "# Report\n")?;
    writeln!(
        md,
        "{} runs. Means over seeds with 95 % percentile-bootstrap confidence intervals over seeds \
         ({} resamples, RNG seed {}) where a group has at least {CI_MIN_SEEDS} seeds, else the \
         seeds' range; IQM = interquartile mean (the mean of the middle half of the seeds, as \
         rliable computes it), given where a group has at least {IQM_MIN_SEEDS} seeds. \
         \"Offline\" is the evaluation at the end of offline pretraining; \"final\" each seed's \
         mean over the last {FINAL_EVALUATIONS} evaluations every seed of the group has (the env \
         steps they span). In the figures the shaded region left of env step 0 is offline \
         pretraining, drawn at one update per agent step (× action repeat).\n",
        curves.len(),
        stats::RESAMPLES,
        stats::BOOTSTRAP_SEED
    )?;
    for (task, labels) in &groups {
        writeln!(md, "## {task}\n")?;
        let slug = task.replace('/', "-").replace(" (", "-").replace(')', "");
        let section: Vec<&RunCurve> = labels.values().flatten().copied().collect();
        let charted = Metric::charted(&section);
        let by_metric = |min_seeds: usize| -> Vec<(Metric, Vec<(&str, Aggregate)>)> {
            let chosen = labels.iter().filter(|(_, runs)| runs.len() >= min_seeds);
            let groups: Vec<_> = chosen.collect();
            charted
                .map(|m| {
                    (m, groups.iter().map(|(l, runs)| (**l, Aggregate::of(runs, m))).collect())
                })
                .into()
        };
        let all = by_metric(0);
        written.extend(figure(&options.out, &slug, task, &all, ("mean", stats::mean))?);
        let enough = by_metric(IQM_MIN_SEEDS);
        let iqm_name = format!("{slug}-iqm");
        let with_iqm = enough[0].1.len();
        if with_iqm > 0 {
            written.extend(figure(&options.out, &iqm_name, task, &enough, ("IQM", stats::iqm))?);
        }
        writeln!(md, "![{task}: mean]({slug}.svg)")?;
        match with_iqm {
            0 => {
                writeln!(md, "\nNo IQM figure: every group has fewer than {IQM_MIN_SEEDS} seeds.")?
            }
            n if n < labels.len() => writeln!(
                md,
                "![{task}: IQM]({iqm_name}.svg)\n\nThe IQM figure leaves out the groups with fewer \
                 than {IQM_MIN_SEEDS} seeds."
            )?,
            _ => writeln!(md, "![{task}: IQM]({iqm_name}.svg)")?,
        }
        writeln!(md)?;
        for (metric, aggregates) in &all {
            writeln!(md, "### {}\n", metric.title())?;
            table(&mut md, aggregates)?;
            let labels: Vec<&str> = aggregates.iter().map(|(l, _)| *l).collect();
            if let Some(reference) = reference_label(&labels) {
                paired_table(&mut md, aggregates, reference)?;
            }
        }
        diagnostics_table(&mut md, labels)?;
    }
    let path = options.out.join("report.md");
    fowm_common::write_atomically(&path, md.as_bytes())?;
    written.push(path);
    Ok(written)
}

/// The report's sections: a task's runs by group (method or variant), or, for a task whose runs
/// learned from several datasets, one section per dataset, "TASK (DATASET)"; runs without a
/// dataset (TD-MPC from scratch) belong to each of their task's sections.
fn sections(curves: &[RunCurve]) -> BTreeMap<String, BTreeMap<&str, Vec<&RunCurve>>> {
    let mut datasets: BTreeMap<&str, std::collections::BTreeSet<&str>> = BTreeMap::new();
    for c in curves {
        let entry = datasets.entry(&c.task).or_default();
        entry.extend(c.dataset.as_deref());
    }
    let mut sections: BTreeMap<String, BTreeMap<&str, Vec<&RunCurve>>> = BTreeMap::new();
    for c in curves {
        let of_task = &datasets[c.task.as_str()];
        let keys: Vec<String> = match (&c.dataset, of_task.len() > 1) {
            (_, false) => vec![c.task.clone()],
            (Some(d), true) => vec![format!("{} ({d})", c.task)],
            (None, true) => of_task.iter().map(|d| format!("{} ({d})", c.task)).collect(),
        };
        for key in keys {
            sections.entry(key).or_default().entry(&c.label).or_default().push(c);
        }
    }
    sections
}

/// The table of one task and metric: a row per group.
fn table(md: &mut String, aggregates: &[(&str, Aggregate)]) -> anyhow::Result<()> {
    writeln!(
        md,
        "| method | seeds | env steps | offline: mean | offline: IQM | final: mean | final: IQM |"
    )?;
    writeln!(md, "| --- | ---: | ---: | --- | --- | --- | --- |")?;
    let cells = |values: Option<&[f64]>, seeds: usize| -> (String, String) {
        let Some(values) = values else { return ("—".into(), "—".into()) };
        let iqm = match seeds >= IQM_MIN_SEEDS {
            true => cell(values, stats::iqm),
            false => format!("— ({seeds} < {IQM_MIN_SEEDS} seeds)"),
        };
        (cell(values, stats::mean), iqm)
    };
    for (label, a) in aggregates {
        let (offline_mean, offline_iqm) = cells(a.offline_end(), a.seeds);
        let finals = a.final_scores();
        let (final_mean, final_iqm) = cells(finals.as_ref().map(|f| f.1.as_slice()), a.seeds);
        let steps = match (a.last(), &finals) {
            (Some((x, _)), Some(((from, _), _))) => {
                let span = if *from < x { format!("{from}–{x}") } else { x.to_string() };
                match x < a.longest {
                    true => format!("{span} (some seeds reach {})", a.longest),
                    false => span,
                }
            }
            _ => "—".into(),
        };
        writeln!(
            md,
            "| {label} | {} | {steps} | {offline_mean} | {offline_iqm} | {final_mean} | {final_iqm} |",
            a.seeds
        )?;
    }
    writeln!(md)?;
    Ok(())
}

/// `statistic` of `values` with one decimal, and its 95 % interval `[lo, hi]` from
/// [`CI_MIN_SEEDS`] values on, else the values' range.
fn cell(values: &[f64], statistic: fn(&[f64]) -> f64) -> String {
    if values.len() < CI_MIN_SEEDS {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (value, lo, hi) = (decimal(statistic(values)), decimal(lo), decimal(hi));
        return format!("{value} (range {lo}–{hi})");
    }
    let e = stats::estimate(values, statistic);
    format!("{} [{}, {}]", decimal(e.value), decimal(e.lo), decimal(e.hi))
}

/// `x` with one decimal, rounded before its sign is written (no `-0.0`).
fn decimal(x: f64) -> String {
    let text = format!("{x:.1}");
    if text == "-0.0" {
        "0.0".to_owned()
    } else {
        text
    }
}

/// Paired comparisons of one task and metric against `reference`: per other group, the seeds
/// both ran, the mean difference (reference − other) at the offline end, of the final scores and
/// of the means over the online phase, each with its interval and sign-flip p
/// ([`stats::paired_difference`]), and the probability that a reference run's final score beats
/// one of the other group's (rliable's, over all their runs).
fn paired_table(
    md: &mut String,
    aggregates: &[(&str, Aggregate)],
    reference: &str,
) -> anyhow::Result<()> {
    let Some((_, base)) = aggregates.iter().find(|(l, _)| *l == reference) else { return Ok(()) };
    let others: Vec<&(&str, Aggregate)> =
        aggregates.iter().filter(|(l, _)| *l != reference).collect();
    if others.is_empty() {
        return Ok(());
    }
    writeln!(
        md,
        "Paired by seed against {reference}: {reference} − method, mean [95 % CI] (or range under \
         {CI_MIN_SEEDS} seeds) and the two-sided sign-flip permutation p; \"online\": each seed's \
         mean over all the online phase's shared evaluations; P({reference} > method): the \
         probability that a run of {reference} ends above one of the method (rliable's \
         probability of improvement, over all runs of each).\n"
    )?;
    writeln!(
        md,
        "| method | paired seeds | offline: {reference} − method | final: {reference} − method | \
         online: {reference} − method | P({reference} > method), final |"
    )?;
    writeln!(md, "| --- | ---: | --- | --- | --- | --- |")?;
    let by_seed = |a: &Aggregate, values: Option<Vec<f64>>| -> BTreeMap<u64, f64> {
        values.map(|v| a.run_seeds.iter().copied().zip(v).collect()).unwrap_or_default()
    };
    let finals = |a: &Aggregate| a.final_scores().map(|f| f.1);
    let offline = |a: &Aggregate| a.offline_end().map(<[f64]>::to_vec);
    for (label, other) in others {
        let paired = |get: &dyn Fn(&Aggregate) -> Option<Vec<f64>>| -> (usize, String) {
            let (x, y) = (by_seed(base, get(base)), by_seed(other, get(other)));
            let seeds: Vec<u64> = x.keys().filter(|s| y.contains_key(s)).copied().collect();
            if seeds.is_empty() {
                return (0, "—".into());
            }
            let xs: Vec<f64> = seeds.iter().map(|s| x[s]).collect();
            let ys: Vec<f64> = seeds.iter().map(|s| y[s]).collect();
            let paired = stats::paired_difference(&xs, &ys);
            let difference = signed(&cell(&paired.differences, stats::mean));
            (seeds.len(), format!("{difference}, p = {:.3}", paired.p))
        };
        let (n_offline, offline) = paired(&offline);
        let (n_final, last) = paired(&finals);
        let (_, online) = paired(&Aggregate::online_means);
        let improvement = match (finals(base), finals(other)) {
            (Some(x), Some(y)) => {
                let e = stats::probability_of_improvement_estimate(
                    &[&x],
                    &[&y],
                    stats::RESAMPLES,
                    stats::BOOTSTRAP_SEED,
                );
                match x.len().min(y.len()) >= CI_MIN_SEEDS {
                    true => format!("{:.2} [{:.2}, {:.2}]", e.value, e.lo, e.hi),
                    false => format!("{:.2}", e.value),
                }
            }
            _ => "—".into(),
        };
        let seeds = n_offline.max(n_final);
        writeln!(md, "| {label} | {seeds} | {offline} | {last} | {online} | {improvement} |")?;
    }
    writeln!(md)?;
    Ok(())
}

/// The planner's diagnostics of one task: per group whose runs all recorded them, at the offline
/// end and over the final evaluations (as the final score), the seeds' mean uncertainty penalty
/// λ·u of the final elites, their |value|, the penalty's share of it, π's share of the elites and
/// the model's reward error.
fn diagnostics_table(
    md: &mut String,
    labels: &BTreeMap<&str, Vec<&RunCurve>>,
) -> anyhow::Result<()> {
    let metrics = [Metric::Penalty, Metric::AbsValue, Metric::PiEliteShare, Metric::RewardError];
    let mut rows = Vec::new();
    for (label, runs) in labels {
        let aggregates = metrics.map(|m| Aggregate::of(runs, m));
        if aggregates[0].points.is_empty() {
            continue;
        }
        let at = |when: &dyn Fn(&Aggregate) -> Option<Vec<f64>>| -> Option<[f64; 4]> {
            let means: Option<Vec<f64>> =
                aggregates.iter().map(|a| when(a).map(|v| stats::mean(&v))).collect();
            means.map(|m| [m[0], m[1], m[2], m[3]])
        };
        let offline = at(&|a| a.offline_end().map(<[f64]>::to_vec));
        let last = at(&|a| a.final_scores().map(|f| f.1));
        for (when, values) in [("offline", offline), ("final", last)] {
            if let Some([penalty, value, share, error]) = values {
                let ratio = match value > 0.0 {
                    true => format!("{:.1} %", 100.0 * penalty / value),
                    false => "—".into(),
                };
                rows.push(format!(
                    "| {label} | {} | {when} | {penalty:.3} | {value:.3} | {ratio} | {share:.3} | \
                     {error:.3} |",
                    runs.len()
                ));
            }
        }
    }
    if rows.is_empty() {
        return Ok(());
    }
    writeln!(md, "### planner diagnostics\n")?;
    writeln!(
        md,
        "Means over seeds of each evaluation's episode means: the final elites' uncertainty \
         penalty λ·u (Σ γ^t u_t + γ^H u_H, u the Q-ensemble's std) and |penalised return|, the \
         penalty as a share of it (of the means), the share of the final elites that were π's \
         samples, and |R(z, a) − r| between the model's and the env's reward; \"offline\" at \
         the end of offline pretraining, \"final\" over the evaluations of the final score.\n"
    )?;
    writeln!(md, "| method | seeds | when | λ·u | \\|value\\| | λ·u / \\|value\\| | π's share of elites | \\|R − r\\| |")?;
    writeln!(md, "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |")?;
    for row in rows {
        writeln!(md, "{row}")?;
    }
    writeln!(md)?;
    Ok(())
}

/// A cell with an explicit sign on its leading value.
fn signed(cell: &str) -> String {
    match cell.starts_with('-') || cell.starts_with("0.0 ") {
        true => cell.to_owned(),
        false => format!("+{cell}"),
    }
}

/// OUT/NAME.png and OUT/NAME.svg: success beside return, each group's `statistic` (named `which`)
/// over seeds against env steps with its 95 % bootstrap interval shaded around it and each seed's
/// curve drawn thin under it, one legend below; offline pretraining shaded left of 0 and, where
/// it would take more than a quarter of the axis, drawn shorter (not to scale, its ticks blank).
fn figure(
    out: &Path,
    name: &str,
    task: &str,
    by_metric: &[(Metric, Vec<(&str, Aggregate)>)],
    (which, statistic): (&str, fn(&[f64]) -> f64),
) -> anyhow::Result<Vec<PathBuf>> {
    let every = || by_metric.iter().flat_map(|(_, a)| a).flat_map(|(_, a)| &a.points);
    let (first, last) = every().fold((0, 0), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
    let offline = every().any(|p| p.1);
    // Offline shorter than a third of the online span draws at scale; longer, it is squeezed to it.
    let squeeze = match (first, last) {
        (f, l) if f < 0 && l > 0 && -f * 3 > l => l as f64 / 3.0 / -f as f64,
        _ => 1.0,
    };
    let place = |x: i64| if x < 0 { x as f64 * squeeze } else { x as f64 };
    let mut panels = Vec::new();
    for (metric, aggregates) in by_metric {
        let mut series = Vec::new();
        let mut bands: Vec<Band> = Vec::new();
        for (label, a) in aggregates {
            let estimates: Vec<(f64, Estimate)> = a
                .points
                .iter()
                .map(|(x, _, values)| {
                    let e = stats::bootstrap(
                        values,
                        statistic,
                        stats::RESAMPLES,
                        stats::BOOTSTRAP_SEED,
                    );
                    (place(*x), e)
                })
                .collect();
            let runs = (0..a.seeds)
                .map(|s| a.points.iter().map(|(x, _, values)| (place(*x), values[s])).collect())
                .collect();
            series.push(Series {
                label: format!("{label} ({} seeds)", a.seeds),
                points: estimates.iter().map(|(x, e)| (*x, e.value)).collect(),
                runs,
            });
            bands.push(estimates.iter().map(|(x, e)| (*x, e.lo, e.hi)).collect());
        }
        panels.push((
            *metric,
            format!("{task}: {} ({which}, 95 % CI)", metric.title()),
            series,
            bands,
        ));
    }
    let charts: Vec<(LineChart, &[Band])> = panels
        .iter()
        .map(|(metric, title, series, bands)| {
            let chart = LineChart {
                title,
                x_label: "env steps (offline pretraining shaded, before 0)",
                y_label: metric.title(),
                series,
                y_range: (*metric == Metric::Success).then_some((0.0, 100.0)),
                phase_boundary: offline.then_some((0.0, "online")),
                shaded_label: (squeeze < 1.0).then_some("offline (not to scale)"),
            };
            (chart, bands.as_slice())
        })
        .collect();
    let refs: Vec<(&LineChart, &[Band])> = charts.iter().map(|(c, b)| (c, *b)).collect();
    let paths = ["png", "svg"].map(|ext| out.join(format!("{name}.{ext}")));
    for path in &paths {
        chart::line_charts_side_by_side(path, &refs)?;
    }
    Ok(paths.into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_round_before_their_sign() {
        assert_eq!(cell(&[-0.01, -0.02], stats::mean), "0.0 (range 0.0–0.0)");
        assert_eq!(signed(&cell(&[-0.01, 0.02], stats::mean)), "0.0 (range 0.0–0.0)");
        assert_eq!(signed(&cell(&[-2.0, -1.0], stats::mean)), "-1.5 (range -2.0–-1.0)");
        assert_eq!(signed(&cell(&[1.0, 2.0], stats::mean)), "+1.5 (range 1.0–2.0)");
    }

    /// A run folder of `method` in DIR/<label>/seed-<seed> with these eval.csv rows.
    fn fake_run(dir: &Path, label: &str, method: &str, seed: u64, rows: &str) -> PathBuf {
        let run = dir.join(label).join(format!("seed-{seed}"));
        std::fs::create_dir_all(&run).unwrap();
        let info = format!(
            "task = \"xarm/reach\"\nmethod = \"{method}\"\nseed = {seed}\nobs_mode = \"state\"\n\
             action_dim = 3\n[observations.state]\ndtype = \"float32\"\nshape = [14]\n"
        );
        std::fs::write(run.join("run.toml"), info).unwrap();
        std::fs::write(run.join("config.toml"), "action_repeat = 2\n").unwrap();
        let header = "step,env_step,phase,episode_reward,episode_success\n";
        std::fs::write(run.join("eval.csv"), format!("{header}{rows}")).unwrap();
        run
    }

    #[test]
    fn offline_evaluations_are_drawn_before_zero_and_labels_come_from_folders() {
        let dir = tempfile::tempdir().unwrap();
        let rows =
            "0,0,offline,-10,0\n20,0,offline,-5,0.5\n20,0,offline,-4,0.5\n45,50,online,-2,1\n";
        let run = fake_run(dir.path(), "fowm-lambda-0", "fowm", 1, rows);
        let curve = read_curve(&run).unwrap();
        assert_eq!((curve.task.as_str(), curve.label.as_str()), ("xarm/reach", "fowm-lambda-0"));
        let points: Vec<(i64, bool, f64, f64)> =
            curve.points.iter().map(|p| (p.x, p.offline, p.success, p.episode_reward)).collect();
        // (0 − 20) × action repeat 2; the step logged twice counts its last row.
        assert_eq!(
            points,
            [(-40, true, 0.0, -10.0), (0, true, 50.0, -4.0), (50, false, 100.0, -2.0)]
        );
        let other = fake_run(dir.path(), "seeds", "tdmpc", 2, "25,50,online,1,0\n");
        assert_eq!(read_curve(&other).unwrap().label, "tdmpc", "a folder not named by the method");
        assert_eq!(find_runs(&[dir.path().to_owned()]).unwrap(), [run, other]);
    }

    #[test]
    fn groups_align_seeds_and_find_the_offline_end_and_the_final_point() {
        let dir = tempfile::tempdir().unwrap();
        let a = fake_run(
            dir.path(),
            "fowm",
            "fowm",
            1,
            "10,0,offline,0,0.2\n35,50,online,0,0.4\n60,100,online,0,1\n",
        );
        let b = fake_run(dir.path(), "fowm", "fowm", 2, "10,0,offline,0,0.4\n35,50,online,0,0.8\n");
        let (a, b) = (read_curve(&a).unwrap(), read_curve(&b).unwrap());
        let g = Aggregate::of(&[&a, &b], Metric::Success);
        assert_eq!(g.offline_end(), Some(&[20.0, 40.0][..]));
        assert_eq!(g.last(), Some((50, &[40.0, 80.0][..])));
        assert_eq!((g.seeds, g.longest), (2, 100));
        let mut md = String::new();
        table(&mut md, &[("fowm", g)]).unwrap();
        let row = md.lines().nth(2).unwrap();
        assert_eq!(
            row,
            "| fowm | 2 | 50 (some seeds reach 100) | 30.0 (range 20.0–40.0) | — (2 < 4 seeds) | \
             60.0 (range 40.0–80.0) | — (2 < 4 seeds) |"
        );
    }

    #[test]
    fn final_scores_average_the_last_evaluations_of_the_last_phase() {
        let dir = tempfile::tempdir().unwrap();
        let rows = "10,0,offline,0,0.9\n35,50,online,0,0.1\n60,100,online,0,0.2\n\
                    85,150,online,0,0.3\n110,200,online,0,0.7\n";
        let run = read_curve(&fake_run(dir.path(), "fowm", "fowm", 1, rows)).unwrap();
        let g = Aggregate::of(&[&run], Metric::Success);
        let ((from, to), scores) = g.final_scores().unwrap();
        assert_eq!((from, to), (100, 200));
        assert!((scores[0] - 40.0).abs() < 1e-9, "(20 + 30 + 70) / 3: {scores:?}");
        let offline_only =
            read_curve(&fake_run(dir.path(), "iql", "iql", 1, "10,0,offline,0,0.5\n"));
        let g = Aggregate::of(&[&offline_only.unwrap()], Metric::Success);
        assert_eq!(g.final_scores().unwrap().1, [50.0], "a run without an online phase");
    }

    #[test]
    fn paired_tables_compare_each_method_with_fowm_by_seed() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        for seed in 1..=6 {
            let s = seed as f64 / 20.0;
            let fowm = format!("10,0,offline,0,{}\n35,50,online,0,{}\n", s + 0.1, s + 0.2);
            fake_run(&runs, "fowm", "fowm", seed, &fowm);
            fake_run(
                &runs,
                "tdmpc",
                "tdmpc",
                seed,
                &format!("10,0,offline,0,{s}\n35,50,online,0,{s}\n"),
            );
        }
        fake_run(&runs, "tdmpc", "tdmpc", 7, "10,0,offline,0,0\n35,50,online,0,0\n");
        let out = dir.path().join("report");
        report(&ReportOptions { runs: vec![runs], out: out.clone() }).unwrap();
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        // Six shared seeds, fowm ahead by 10 points offline and 20 final on each: p = 2 / 2⁶;
        // seed 7 has no fowm run to pair with. Final fowm 25–50 against tdmpc 0–30 (all 7 runs):
        // of the 42 pairs one loses (25 < 30) and one ties (30 = 30), (42 − 1.5) / 42 = 0.96.
        assert!(
            md.contains(
                "| tdmpc | 6 | +10.0 [10.0, 10.0], p = 0.031 | +20.0 [20.0, 20.0], p = 0.031 | \
                 +20.0 [20.0, 20.0], p = 0.031 | 0.96 ["
            ),
            "{md}"
        );
    }

    #[test]
    fn online_means_average_every_shared_online_evaluation() {
        let dir = tempfile::tempdir().unwrap();
        let rows = "10,0,offline,0,0.9\n35,50,online,0,0.1\n60,100,online,0,0.3\n";
        let run = read_curve(&fake_run(dir.path(), "fowm", "fowm", 1, rows)).unwrap();
        let means = Aggregate::of(&[&run], Metric::Success).online_means().unwrap();
        assert!((means[0] - 20.0).abs() < 1e-9, "{means:?}");
        let offline_only = read_curve(&fake_run(dir.path(), "iql", "iql", 1, rows.split_at(19).0));
        assert_eq!(Aggregate::of(&[&offline_only.unwrap()], Metric::Success).online_means(), None);
    }

    #[test]
    fn planner_diagnostics_are_read_per_evaluation_and_tabled_per_group() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        let header = "step,env_step,phase,episode,seed,episode_reward,episode_success,\
                      episode_length,pi_elite_share,penalty,abs_value,predicted_return,\
                      reward_error,expert_gap\n";
        for seed in 1..=2 {
            let run = fake_run(&runs, "fowm", "fowm", seed, "10,0,offline,0,0\n35,50,online,0,0\n");
            let p = seed as f64 / 10.0;
            let episodes = format!(
                "{header}10,0,offline,0,1,0,0,25,0.5,{p},2,0,0.25,\n\
                 10,0,offline,1,2,0,0,25,0.25,{p},1,0,0.75,\n\
                 35,50,online,0,3,0,0,25,0,0.5,1,0,0,\n"
            );
            std::fs::write(run.join("eval_episodes.csv"), episodes).unwrap();
        }
        let iql = fake_run(&runs, "iql", "iql", 1, "10,0,offline,0,0\n");
        let header_only = format!("{header}10,0,offline,0,1,0,0,25,,,,,,\n");
        std::fs::write(iql.join("eval_episodes.csv"), header_only).unwrap();
        let curve = read_curve(&runs.join("fowm/seed-1")).unwrap();
        let expected =
            Diagnostics { penalty: 0.1, abs_value: 1.5, pi_elite_share: 0.375, reward_error: 0.5 };
        assert_eq!(curve.points[0].diagnostics, Some(expected));
        assert_eq!(read_curve(&iql).unwrap().points[0].diagnostics, None, "π acts alone");
        let out = dir.path().join("report");
        report(&ReportOptions { runs: vec![runs], out: out.clone() }).unwrap();
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        // Penalty 0.1 and 0.2 over the seeds offline: 0.15 of |value| 1.5, 10 %.
        assert!(
            md.contains("| fowm | 2 | offline | 0.150 | 1.500 | 10.0 % | 0.375 | 0.500 |"),
            "{md}"
        );
        assert!(
            md.contains("| fowm | 2 | final | 0.500 | 1.000 | 50.0 % | 0.000 | 0.000 |"),
            "{md}"
        );
        assert!(!md.contains("| iql | 1 | offline"), "no diagnostics without a planner: {md}");
    }

    #[test]
    fn d4rl_runs_are_scored_and_reported_per_dataset() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        let header = "step,env_step,phase,episode_reward,episode_success,normalized_score\n";
        for (dataset, score) in [("medium", 40.0), ("medium-replay", 20.0)] {
            for (method, offset) in [("fowm", 10.0), ("iql", 0.0)] {
                for seed in 1..=2 {
                    let folder = runs.join(dataset);
                    let run = fake_run(&folder, method, method, seed, "");
                    let info = format!(
                        "task = \"d4rl/hopper\"\nmethod = \"{method}\"\nseed = {seed}\n\
                         obs_mode = \"state\"\naction_dim = 3\ndataset = \"data/{dataset}\"\n\
                         [observations.state]\ndtype = \"float32\"\nshape = [11]\n"
                    );
                    std::fs::write(run.join("run.toml"), info).unwrap();
                    let s = score + offset;
                    let rows =
                        format!("{header}10,0,offline,1,0,{s}\n20,100,online,2,0,{}\n", s + 5.0);
                    std::fs::write(run.join("eval.csv"), rows).unwrap();
                }
            }
        }
        // TD-MPC from scratch learned from no dataset: it joins each of the task's sections.
        let scratch = fake_run(&runs, "tdmpc", "tdmpc", 1, "");
        std::fs::write(
            scratch.join("run.toml"),
            "task = \"d4rl/hopper\"\nmethod = \"tdmpc\"\nseed = 1\nobs_mode = \"state\"\n\
             action_dim = 3\n[observations.state]\ndtype = \"float32\"\nshape = [11]\n",
        )
        .unwrap();
        std::fs::write(scratch.join("eval.csv"), format!("{header}20,100,online,2,0,3.0\n"))
            .unwrap();
        let curve = read_curve(&runs.join("medium/fowm/seed-1")).unwrap();
        assert_eq!(curve.dataset.as_deref(), Some("medium"));
        assert_eq!(curve.points[0].score, Some(50.0));
        let out = dir.path().join("report");
        let written = report(&ReportOptions { runs: vec![runs], out: out.clone() }).unwrap();
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        for section in ["## d4rl/hopper (medium)", "## d4rl/hopper (medium-replay)"] {
            assert!(md.contains(section), "{md}");
        }
        assert!(
            md.contains("### normalised score (D4RL)") && !md.contains("### success rate"),
            "{md}"
        );
        // medium: FOWM 50 offline and 55 final, IQL 40 and 45; medium-replay 30/35 and 20/25.
        assert!(md.contains("| fowm | 2 | 100 | 50.0 (range 50.0–50.0) |"), "{md}");
        assert!(md.contains("| iql | 2 | 100 | 20.0 (range 20.0–20.0) |"), "{md}");
        assert_eq!(
            md.matches("| tdmpc | 1 | 100 |").count(),
            4,
            "in both sections, two metrics: {md}"
        );
        assert!(
            written.iter().any(|p| p.ends_with("d4rl-hopper-medium-replay.svg")),
            "{written:?}"
        );
    }

    #[test]
    fn the_report_writes_figures_and_a_table_per_task() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        for seed in 1..=4 {
            let s = seed as f64 / 10.0;
            let rows =
                format!("0,0,offline,-9,0\n10,0,offline,-5,{s}\n35,50,online,-1,{}\n", 2.0 * s);
            fake_run(&runs, "fowm", "fowm", seed, &rows);
        }
        fake_run(&runs, "tdmpc", "tdmpc", 1, "25,50,online,-3,0.5\n");
        let out = dir.path().join("report");
        let written = report(&ReportOptions { runs: vec![runs], out: out.clone() }).unwrap();
        let names: Vec<String> =
            written.iter().map(|p| p.file_name().unwrap().to_string_lossy().into()).collect();
        for name in ["xarm-reach.png", "xarm-reach.svg", "xarm-reach-iqm.svg", "report.md"] {
            assert!(names.contains(&name.to_owned()), "{name} in {names:?}");
        }
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains("## xarm/reach") && md.contains("### success rate (%)"), "{md}");
        // Offline success of the 4 seeds: 10, 20, 30, 40 %; IQM: the middle two, 25 %.
        assert!(md.contains("| fowm | 4 | 50 | 25.0 (range 10.0–40.0) | 25.0 (range"), "{md}");
        assert!(
            md.contains("| tdmpc | 1 | 50 | — | — | 50.0 (range 50.0–50.0) | — (1 < 4 seeds) |"),
            "{md}"
        );
        assert!(md.contains("leaves out the groups with fewer than 4 seeds"), "{md}");
        let svg = std::fs::read_to_string(out.join("xarm-reach.svg")).unwrap();
        assert!(svg.contains("fowm (4 seeds)") && svg.contains("\nonline\n"), "{svg}");
        assert!(svg.contains("success rate (%)") && svg.contains("episode return"), "both panels");
        // Offline (20 updates × 2 = 40 env steps) is longer than a third of online (50): squeezed.
        assert!(svg.contains("offline (not to scale)"), "{svg}");
    }
}
