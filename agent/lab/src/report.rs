//! `fowm-agent report`: runs' evaluations (RUN/eval.csv) grouped by task and by method or variant,
//! aggregated over seeds (mean and IQM with 95 % bootstrap intervals, [`crate::stats`]) into
//! learning-curve figures (PNG and SVG, one per task and metric) and OUT/report.md, a table of the
//! performance at the end of offline pretraining and at the end of the run.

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
}

/// A run's evaluations and what it is.
#[derive(Clone, Debug)]
pub struct RunCurve {
    pub dir: PathBuf,
    pub task: String,
    /// The method, or `<method>-<variant>` from the sweep's folder layout.
    pub label: String,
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

/// Reads a run: its task and method (RUN/run.toml), action repeat (RUN/config.toml) and
/// evaluations (RUN/eval.csv; a step logged twice, as after a resume, counts its last row).
pub fn read_curve(dir: &Path) -> anyhow::Result<RunCurve> {
    let (info, config) = read_run(dir)?;
    let path = dir.join("eval.csv");
    let mut reader =
        csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let rows: Vec<EvalRow> = reader
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: a malformed row", path.display()))?;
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
        points.insert(x, Point { x, offline, success, episode_reward });
    }
    let method = info.method.name();
    let folder = dir.parent().and_then(Path::file_name).map(|n| n.to_string_lossy().into_owned());
    let label = folder.filter(|f| f.starts_with(method)).unwrap_or_else(|| method.to_owned());
    Ok(RunCurve {
        dir: dir.to_owned(),
        task: info.task,
        label,
        points: points.into_values().collect(),
    })
}

/// The report's two metrics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Metric {
    Success,
    Return,
}

impl Metric {
    const ALL: [Metric; 2] = [Metric::Success, Metric::Return];

    fn of(self, p: &Point) -> f64 {
        match self {
            Metric::Success => p.success,
            Metric::Return => p.episode_reward,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Metric::Success => "success",
            Metric::Return => "return",
        }
    }

    fn title(self) -> &'static str {
        match self {
            Metric::Success => "success rate (%)",
            Metric::Return => "episode return",
        }
    }
}

/// A group's curve of one metric: at each x every seed has, the seeds' values.
pub struct Aggregate {
    pub seeds: usize,
    /// (x, whether offline, the seeds' values), ascending in x.
    pub points: Vec<(i64, bool, Vec<f64>)>,
    /// The largest x any seed reached (beyond the last shared one when runs differ in length).
    pub longest: i64,
}

impl Aggregate {
    /// Aligns `runs` (one group's seeds) at their shared x values.
    pub fn of(runs: &[&RunCurve], metric: Metric) -> Self {
        let curves: Vec<Vec<(i64, f64)>> =
            runs.iter().map(|r| r.points.iter().map(|p| (p.x, metric.of(p))).collect()).collect();
        let offline = |x: i64| runs[0].points.iter().any(|p| p.x == x && p.offline);
        let points = stats::align(&curves).into_iter().map(|(x, v)| (x, offline(x), v)).collect();
        let longest = runs.iter().filter_map(|r| r.points.last()).map(|p| p.x).max().unwrap_or(0);
        Aggregate { seeds: runs.len(), points, longest }
    }

    /// The values at the end of offline pretraining (its last shared evaluation), if any.
    pub fn offline_end(&self) -> Option<&[f64]> {
        self.points.iter().rev().find(|p| p.1).map(|p| p.2.as_slice())
    }

    /// The values at the last shared evaluation, and its x.
    pub fn last(&self) -> Option<(i64, &[f64])> {
        self.points.last().map(|p| (p.0, p.2.as_slice()))
    }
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
    let mut groups: BTreeMap<&str, BTreeMap<&str, Vec<&RunCurve>>> = BTreeMap::new();
    for c in &curves {
        groups.entry(&c.task).or_default().entry(&c.label).or_default().push(c);
    }
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let mut written = Vec::new();
    let mut md = String::new();
    writeln!(md, "# Report\n")?;
    writeln!(
        md,
        "{} runs. Means over seeds with 95 % percentile-bootstrap confidence intervals over seeds \
         ({} resamples, RNG seed {}); IQM = interquartile mean (the mean of the middle half of \
         the seeds, as rliable computes it) with its bootstrap interval, given where a group has \
         at least {IQM_MIN_SEEDS} seeds. \"Offline\" is the evaluation at the end of offline \
         pretraining, \"final\" the last evaluation every seed of the group has. In the figures \
         the shaded region left of env step 0 is offline pretraining, drawn at one update per \
         agent step (× action repeat).\n",
        curves.len(),
        stats::RESAMPLES,
        stats::BOOTSTRAP_SEED
    )?;
    for (task, labels) in &groups {
        writeln!(md, "## {task}\n")?;
        let slug = task.replace('/', "-");
        for metric in Metric::ALL {
            let aggregates: Vec<(&str, Aggregate)> =
                labels.iter().map(|(label, runs)| (*label, Aggregate::of(runs, metric))).collect();
            let name = format!("{slug}-{}", metric.name());
            written.extend(figure(
                &options.out,
                &name,
                task,
                metric,
                &aggregates,
                ("mean", stats::mean),
            )?);
            let enough: Vec<(&str, Aggregate)> = labels
                .iter()
                .filter(|(_, runs)| runs.len() >= IQM_MIN_SEEDS)
                .map(|(label, runs)| (*label, Aggregate::of(runs, metric)))
                .collect();
            let iqm_name = format!("{name}-iqm");
            if !enough.is_empty() {
                written.extend(figure(
                    &options.out,
                    &iqm_name,
                    task,
                    metric,
                    &enough,
                    ("IQM", stats::iqm),
                )?);
            }
            writeln!(md, "### {}\n", metric.title())?;
            writeln!(md, "![{task} {}: mean]({name}.svg)", metric.name())?;
            match enough.len() {
                0 => writeln!(
                    md,
                    "\nNo IQM figure: every group has fewer than {IQM_MIN_SEEDS} seeds."
                )?,
                n if n < aggregates.len() => writeln!(
                    md,
                    "![{task} {}: IQM]({iqm_name}.svg)\n\nThe IQM figure leaves out the groups \
                     with fewer than {IQM_MIN_SEEDS} seeds.",
                    metric.name()
                )?,
                _ => writeln!(md, "![{task} {}: IQM]({iqm_name}.svg)", metric.name())?,
            }
            writeln!(md)?;
            table(&mut md, &aggregates)?;
        }
    }
    let path = options.out.join("report.md");
    fowm_common::write_atomically(&path, md.as_bytes())?;
    written.push(path);
    Ok(written)
}

/// The table of one task and metric: a row per group.
fn table(md: &mut String, aggregates: &[(&str, Aggregate)]) -> anyhow::Result<()> {
    writeln!(
        md,
        "| method | seeds | env steps | offline: mean [95 % CI] | offline: IQM [95 % CI] | final: \
         mean [95 % CI] | final: IQM [95 % CI] |"
    )?;
    writeln!(md, "| --- | ---: | ---: | --- | --- | --- | --- |")?;
    let cells = |values: Option<&[f64]>, seeds: usize| -> (String, String) {
        let Some(values) = values else { return ("—".into(), "—".into()) };
        let iqm = match seeds >= IQM_MIN_SEEDS {
            true => cell(stats::estimate(values, stats::iqm)),
            false => format!("— ({seeds} < {IQM_MIN_SEEDS} seeds)"),
        };
        (cell(stats::estimate(values, stats::mean)), iqm)
    };
    for (label, a) in aggregates {
        let (offline_mean, offline_iqm) = cells(a.offline_end(), a.seeds);
        let (final_mean, final_iqm) = cells(a.last().map(|l| l.1), a.seeds);
        let steps = match a.last() {
            Some((x, _)) if x < a.longest => format!("{x} (some seeds reach {})", a.longest),
            Some((x, _)) => x.to_string(),
            None => "—".into(),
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

/// `value [lo, hi]` with one decimal.
fn cell(e: Estimate) -> String {
    format!("{:.1} [{:.1}, {:.1}]", e.value, e.lo, e.hi)
}

/// OUT/NAME.png and OUT/NAME.svg: each group's `statistic` (named `which`) over seeds against env steps, its 95 %
/// bootstrap interval shaded around it, offline pretraining shaded left of 0.
fn figure(
    out: &Path,
    name: &str,
    task: &str,
    metric: Metric,
    aggregates: &[(&str, Aggregate)],
    (which, statistic): (&str, fn(&[f64]) -> f64),
) -> anyhow::Result<Vec<PathBuf>> {
    let mut series = Vec::new();
    let mut bands: Vec<Band> = Vec::new();
    for (label, a) in aggregates {
        let estimates: Vec<(f64, Estimate)> = a
            .points
            .iter()
            .map(|(x, _, values)| {
                (
                    *x as f64,
                    stats::bootstrap(values, statistic, stats::RESAMPLES, stats::BOOTSTRAP_SEED),
                )
            })
            .collect();
        series.push(Series {
            label: format!("{label} ({} seeds)", a.seeds),
            points: estimates.iter().map(|(x, e)| (*x, e.value)).collect(),
        });
        bands.push(estimates.iter().map(|(x, e)| (*x, e.lo, e.hi)).collect());
    }
    let offline = aggregates.iter().any(|(_, a)| a.points.iter().any(|p| p.1));
    let title = format!("{task}: {} ({which}, 95 % CI)", metric.title());
    let chart = LineChart {
        title: &title,
        x_label: "env steps (offline pretraining shaded, before 0)",
        y_label: metric.title(),
        series: &series,
        y_range: (metric == Metric::Success).then_some((0.0, 100.0)),
        phase_boundary: offline.then_some((0.0, "online finetuning starts")),
    };
    let paths = ["png", "svg"].map(|ext| out.join(format!("{name}.{ext}")));
    for path in &paths {
        chart::line_chart_with_bands(path, &chart, &bands)?;
    }
    Ok(paths.into())
}

#[cfg(test)]
mod tests {
    use super::*;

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
            "| fowm | 2 | 50 (some seeds reach 100) | 30.0 [20.0, 40.0] | — (2 < 4 seeds) | 60.0 \
             [40.0, 80.0] | — (2 < 4 seeds) |"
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
        for name in [
            "xarm-reach-success.png",
            "xarm-reach-return.svg",
            "xarm-reach-success-iqm.svg",
            "report.md",
        ] {
            assert!(names.contains(&name.to_owned()), "{name} in {names:?}");
        }
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains("## xarm/reach") && md.contains("### success rate (%)"), "{md}");
        // Offline success of the 4 seeds: 10, 20, 30, 40 %; IQM: the middle two, 25 %.
        assert!(md.contains("| fowm | 4 | 50 | 25.0 ["), "{md}");
        assert!(
            md.contains("| tdmpc | 1 | 50 | — | — | 50.0 [50.0, 50.0] | — (1 < 4 seeds) |"),
            "{md}"
        );
        assert!(md.contains("leaves out the groups with fewer than 4 seeds"), "{md}");
        let svg = std::fs::read_to_string(out.join("xarm-reach-success.svg")).unwrap();
        assert!(svg.contains("fowm (4 seeds)") && svg.contains("online finetuning starts"));
    }
}
