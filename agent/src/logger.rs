//! The run's records: RUN/metrics.csv (update figures, per 100 offline updates and per online
//! episode), RUN/eval.csv (every evaluation's means), RUN/eval_episodes.csv (every evaluation
//! episode), the same scalars (and the speed) as TensorBoard events in RUN/tb/, and RUN/curve.png
//! (success beside return against steps, the offline phase shaded) drawn at the end from every
//! evaluation of the run, a resumed one's earlier part included; and `fowm-agent eval --csv`'s
//! file of one evaluation's episodes.

use crate::evaluate::{EpisodeRecord, Evaluation};
use crate::learner::UpdateMetrics;
use crate::tensorboard::EventWriter;
use anyhow::Context;
use fowm_chart::{self as chart, LineChart, Series};
use fowm_envs::d4rl::{normalized_score, reference_returns};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The folder of a run's TensorBoard event files.
pub const TENSORBOARD_DIR: &str = "tb";

/// The training phase a record belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Offline,
    Online,
}

/// Where in the run a record was taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct At {
    /// Updates and agent steps so far (offline updates, then online agent steps).
    pub step: usize,
    /// Env steps so far (online agent steps × action repeat).
    pub env_step: usize,
    pub phase: Phase,
}

impl At {
    /// The column names of the fields, which lead every row (a test checks them against serde).
    const COLUMNS: [&str; 3] = ["step", "env_step", "phase"];
}

/// The run's evaluations, as in RUN/eval.csv and RUN/eval_episodes.csv: those of a resumed run's
/// earlier part (read back from eval.csv: their means, no episodes), then this process's.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub evaluations: Vec<(At, Evaluation)>,
    /// The task, when D4RL scores it ([`Summary::score`]).
    pub scored_task: Option<String>,
}

impl Summary {
    /// D4RL's normalised score of an evaluation, for a task D4RL scores.
    pub fn score(&self, evaluation: &Evaluation) -> Option<f64> {
        normalized_score(self.scored_task.as_deref()?, evaluation.episode_reward)
    }
}

/// An RUN/eval.csv row.
#[derive(Deserialize)]
struct EvalRow {
    step: usize,
    env_step: usize,
    phase: Phase,
    episode_reward: f64,
    episode_success: f64,
}

/// The column of D4RL's normalised score, in eval.csv of the tasks D4RL scores.
const NORMALIZED_SCORE: &str = "normalized_score";

/// The evaluations RUN/eval.csv already holds (none if it does not exist), each step once (its
/// last row: a resume may log a step again).
fn earlier_evaluations(path: &Path) -> anyhow::Result<Vec<(At, Evaluation)>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut evaluations: Vec<(At, Evaluation)> = Vec::new();
    for row in reader.deserialize() {
        let row: EvalRow = row.with_context(|| format!("{}: a malformed row", path.display()))?;
        let evaluation = Evaluation {
            episode_reward: row.episode_reward,
            success_rate: row.episode_success,
            episodes: Vec::new(),
        };
        let at = At { step: row.step, env_step: row.env_step, phase: row.phase };
        evaluations.retain(|(earlier, _)| (earlier.step, earlier.phase) != (at.step, at.phase));
        evaluations.push((at, evaluation));
    }
    Ok(evaluations)
}

/// Appends the run's CSV files (headers only when new, so a resumed run continues them).
pub struct Logger {
    dir: PathBuf,
    metrics: csv::Writer<File>,
    evals: csv::Writer<File>,
    eval_episodes: csv::Writer<File>,
    /// The run's TensorBoard events (none with `--no-tb`), and (with them) the last update row's
    /// time and place, for the speed between rows.
    tensorboard: Option<EventWriter>,
    last_update: Option<(Instant, At)>,
    /// With the task when D4RL scores it: eval.csv then has its normalised score, and the curve
    /// shows it instead of success.
    pub summary: Summary,
}

/// What a run keeps of its folder's earlier rows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Continue {
    /// None: a new run, or one resumed before its first checkpoint (it starts over).
    Fresh,
    /// Those up to the checkpoint a resumed run starts from, taken at this point: the rows
    /// logged after it are logged again, so they are dropped and each step is logged once.
    After(At),
}

impl Continue {
    /// Whether a row at `step` in `phase` stays.
    fn keeps(&self, step: usize, phase: Phase) -> bool {
        let rank = |phase: Phase| phase == Phase::Online;
        match self {
            Continue::Fresh => false,
            Continue::After(at) => (step, rank(phase)) <= (at.step, rank(at.phase)),
        }
    }
}

/// Rewrites the CSV at `path` (if any) without the rows `kept` drops, atomically.
fn drop_later_rows(path: &Path, kept: Continue) -> anyhow::Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let header =
        reader.headers().with_context(|| format!("cannot read {}", path.display()))?.clone();
    let (mut rows, mut dropped) = (Vec::new(), 0usize);
    for record in reader.records() {
        let record = record.with_context(|| format!("{}: a malformed row", path.display()))?;
        let at: At = record
            .deserialize(Some(&header))
            .with_context(|| format!("{}: a malformed row {record:?}", path.display()))?;
        match kept.keeps(at.step, at.phase) {
            true => rows.push(record),
            false => dropped += 1,
        }
    }
    if dropped == 0 {
        return Ok(());
    }
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record(&header)?;
    for row in &rows {
        writer.write_record(row)?;
    }
    let bytes = writer.into_inner().context("cannot write a CSV")?;
    fowm_common::write_atomically(path, &bytes)?;
    tracing::info!("{}: dropped {dropped} rows logged after the checkpoint", path.display());
    Ok(())
}

/// A CSV file opened for appending, with `header` written first when it is new; an existing
/// file must have `header` (a run written by another version is not appended to).
fn append_csv(path: &Path, header: &[&str]) -> anyhow::Result<csv::Writer<File>> {
    let new = !path.exists();
    if !new {
        let existing = csv::Reader::from_path(path)
            .and_then(|mut r| r.headers().cloned())
            .with_context(|| format!("cannot read {}", path.display()))?;
        anyhow::ensure!(
            existing.iter().eq(header.iter().copied()),
            "{} has the columns {:?}, this version writes {:?}: resume the run with the version \
             that started it, or start a new run",
            path.display(),
            existing.iter().collect::<Vec<_>>(),
            header
        );
    }
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    let mut writer = csv::WriterBuilder::new().has_headers(false).from_writer(file);
    if new {
        writer.write_record(header)?;
        writer.flush()?;
    }
    Ok(writer)
}

impl Logger {
    /// Opens the run's CSV files (continuing existing ones with the rows `kept` keeps) and, with
    /// `tensorboard`, a new event file in RUN/tb/. The evaluations of a task D4RL scores (`task`)
    /// carry its normalised score.
    pub fn open(dir: &Path, tensorboard: bool, task: &str, kept: Continue) -> anyhow::Result<Self> {
        for file in ["metrics.csv", "eval.csv", "eval_episodes.csv"] {
            drop_later_rows(&dir.join(file), kept)?;
        }
        let scored_task = reference_returns(task).map(|_| task.to_owned());
        let metrics_header: Vec<&str> = At::COLUMNS
            .into_iter()
            .chain(["episode_reward", "episode_success"])
            .chain(UpdateMetrics::NAMES.iter().copied())
            .collect();
        let score_column = scored_task.as_ref().map(|_| NORMALIZED_SCORE);
        let eval_header: Vec<&str> = At::COLUMNS
            .into_iter()
            .chain(["episode_reward", "episode_success"])
            .chain(score_column)
            .collect();
        let episodes_header: Vec<&str> =
            At::COLUMNS.into_iter().chain(EpisodeRecord::COLUMNS).collect();
        let evals = append_csv(&dir.join("eval.csv"), &eval_header)?;
        let evaluations = earlier_evaluations(&dir.join("eval.csv"))?;
        Ok(Self {
            dir: dir.to_owned(),
            metrics: append_csv(&dir.join("metrics.csv"), &metrics_header)?,
            evals,
            eval_episodes: append_csv(&dir.join("eval_episodes.csv"), &episodes_header)?,
            tensorboard: tensorboard
                .then(|| EventWriter::create(&dir.join(TENSORBOARD_DIR)))
                .transpose()?,
            last_update: None,
            summary: Summary { evaluations, scored_task },
        })
    }

    /// A metrics.csv row: the figures of updates, with the episode they came with (online).
    pub fn update(
        &mut self,
        at: At,
        episode: Option<(f64, bool)>,
        metrics: &UpdateMetrics,
    ) -> anyhow::Result<()> {
        let reward = episode.map(|(reward, _)| reward);
        let success = episode.map(|(_, success)| success as u8);
        write_row(&mut self.metrics, (at, reward, success, metrics), "metrics.csv")?;
        let Some(events) = &mut self.tensorboard else { return Ok(()) };
        let mut scalars: Vec<(String, f64)> =
            metrics.named().into_iter().map(|(name, v)| (format!("train/{name}"), v)).collect();
        if let Some((reward, success)) = episode {
            scalars.push(("episode/reward".into(), reward));
            scalars.push(("episode/success".into(), f64::from(u8::from(success))));
        }
        let now = Instant::now();
        if let Some((then, last)) = self.last_update.filter(|(_, last)| last.phase == at.phase) {
            let speed = at.step.saturating_sub(last.step) as f64 / (now - then).as_secs_f64();
            let tag = match at.phase {
                Phase::Offline => "speed/offline_updates_per_second",
                Phase::Online => "speed/online_agent_steps_per_second",
            };
            scalars.push((tag.into(), speed));
        }
        self.last_update = Some((now, at));
        events.scalars(at.step, scalars)
    }

    /// The evaluation's eval_episodes.csv rows and its eval.csv row (its means), also kept in
    /// the summary.
    pub fn evaluation(&mut self, at: At, e: Evaluation) -> anyhow::Result<()> {
        for episode in &e.episodes {
            write_row(&mut self.eval_episodes, (at, episode), "eval_episodes.csv")?;
        }
        let score = self.summary.score(&e);
        match score {
            Some(score) => write_row(
                &mut self.evals,
                (at, e.episode_reward, e.success_rate, score),
                "eval.csv",
            )?,
            None => write_row(&mut self.evals, (at, e.episode_reward, e.success_rate), "eval.csv")?,
        }
        if let Some(events) = &mut self.tensorboard {
            let mut scalars = vec![
                ("eval/episode_reward", e.episode_reward),
                ("eval/episode_success", e.success_rate),
            ];
            scalars.extend(score.map(|score| ("eval/normalized_score", score)));
            events.scalars(at.step, scalars)?;
        }
        let evaluations = &mut self.summary.evaluations;
        evaluations.retain(|(earlier, _)| (earlier.step, earlier.phase) != (at.step, at.phase));
        evaluations.push((at, e));
        Ok(())
    }

    /// Draws RUN/curve.png from the run's evaluations (success, or D4RL's normalised score,
    /// beside return); returns the summary.
    pub fn finish(self, title: &str) -> anyhow::Result<Summary> {
        let series = |value: &dyn Fn(&Evaluation) -> f64| -> Vec<Series> {
            let points = |phase: Phase| -> Vec<(f64, f64)> {
                let evaluations = self.summary.evaluations.iter();
                evaluations
                    .filter(|(at, _)| at.phase == phase)
                    .map(|(at, e)| (at.step as f64, value(e)))
                    .collect()
            };
            let (offline, mut online) = (points(Phase::Offline), points(Phase::Online));
            if let (Some(&last), false) = (offline.last(), online.is_empty()) {
                online.insert(0, last);
            }
            [("offline pretraining", offline), ("online finetuning", online)]
                .into_iter()
                .filter(|(_, points)| !points.is_empty())
                .map(|(label, points)| Series { label: label.to_owned(), points, runs: Vec::new() })
                .collect()
        };
        let boundary =
            self.summary.evaluations.iter().rev().find(|(at, _)| at.phase == Phase::Offline);
        let boundary = boundary.map(|(at, _)| (at.step as f64, "online finetuning starts"));
        let (success, success_label, success_range) = match &self.summary.scored_task {
            Some(_) => {
                let score = |e: &Evaluation| self.summary.score(e).expect("a scored task");
                (series(&score), "normalised score (D4RL)", None)
            }
            None => {
                (series(&|e| 100.0 * e.success_rate), "evaluation success (%)", Some((0.0, 100.0)))
            }
        };
        let returns = series(&|e| e.episode_reward);
        let chart = |series, y_label, y_range| LineChart {
            title,
            x_label: "step (offline updates, then online agent steps)",
            y_label,
            series,
            y_range,
            phase_boundary: boundary,
            shaded_label: None,
        };
        let success = chart(&success, success_label, success_range);
        let returns = chart(&returns, "evaluation return", None);
        let panels: [(&LineChart, &[chart::Band]); 2] = [(&success, &[]), (&returns, &[])];
        chart::line_charts_side_by_side(&self.dir.join("curve.png"), &panels)?;
        Ok(self.summary)
    }
}

/// Writes `episodes` to `path` as CSV (a header, then a row per episode), atomically.
pub fn write_episodes(path: &Path, episodes: &[EpisodeRecord]) -> anyhow::Result<()> {
    let mut writer = csv::WriterBuilder::new().has_headers(false).from_writer(Vec::new());
    writer.write_record(EpisodeRecord::COLUMNS)?;
    for episode in episodes {
        writer.serialize(episode)?;
    }
    let bytes = writer.into_inner().context("cannot serialise the episodes")?;
    fowm_common::write_atomically(path, &bytes)
}

/// Writes one serialised row and flushes it, so a crash keeps every finished row.
fn write_row(
    writer: &mut csv::Writer<File>,
    row: impl Serialize,
    file: &str,
) -> anyhow::Result<()> {
    writer.serialize(row).with_context(|| format!("cannot write a {file} row"))?;
    writer.flush().with_context(|| format!("cannot write {file}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_existing_csv_with_other_columns_is_not_appended_to() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval_episodes.csv");
        drop(append_csv(&path, &["a", "b"]).unwrap());
        drop(append_csv(&path, &["a", "b"]).unwrap());
        let error = append_csv(&path, &["a", "b", "c"]).expect_err("refused").to_string();
        assert!(error.contains("eval_episodes.csv has the columns [\"a\", \"b\"]"), "{error}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "a,b\n");
    }

    #[test]
    fn a_resumed_run_keeps_its_earlier_evaluations_each_step_once() {
        let dir = tempfile::tempdir().unwrap();
        let rows = "step,env_step,phase,episode_reward,episode_success\n0,0,offline,-9,0\n\
                    20,0,offline,-5,0.5\n45,50,online,-2,0.25\n45,50,online,-1,0.75\n";
        std::fs::write(dir.path().join("eval.csv"), rows).unwrap();
        let checkpoint = At { step: 45, env_step: 50, phase: Phase::Online };
        let mut logger =
            Logger::open(dir.path(), false, "xarm/reach", Continue::After(checkpoint)).unwrap();
        let at = At { step: 70, env_step: 100, phase: Phase::Online };
        logger.evaluation(at, Evaluation::of(Vec::new())).unwrap();
        let summary = logger.finish("a run").unwrap();
        let seen: Vec<(usize, Phase, f64)> =
            summary.evaluations.iter().map(|(at, e)| (at.step, at.phase, e.success_rate)).collect();
        assert_eq!(
            seen,
            [
                (0, Phase::Offline, 0.0),
                (20, Phase::Offline, 0.5),
                (45, Phase::Online, 0.75),
                (70, Phase::Online, 0.0)
            ]
        );
        assert!(dir.path().join("curve.png").is_file());
    }

    #[test]
    fn a_resume_drops_the_rows_logged_after_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let rows = "step,env_step,phase,episode_reward,episode_success\n0,0,offline,-9,0\n\
                    20,0,offline,-5,0.5\n45,50,online,-2,0.25\n70,100,online,-1,0.75\n";
        let episodes = "step,env_step,phase,x\n20,0,offline,1\n45,50,online,2\n70,100,online,3\n";
        std::fs::write(dir.path().join("eval.csv"), rows).unwrap();
        std::fs::write(dir.path().join("eval_episodes.csv"), episodes).unwrap();
        let checkpoint = At { step: 45, env_step: 50, phase: Phase::Online };
        for file in ["eval.csv", "eval_episodes.csv"] {
            drop_later_rows(&dir.path().join(file), Continue::After(checkpoint)).unwrap();
        }
        let eval = std::fs::read_to_string(dir.path().join("eval.csv")).unwrap();
        assert_eq!(eval, rows.replace("70,100,online,-1,0.75\n", ""));
        let kept = std::fs::read_to_string(dir.path().join("eval_episodes.csv")).unwrap();
        assert_eq!(kept, "step,env_step,phase,x\n20,0,offline,1\n45,50,online,2\n");
        // The end of the offline phase keeps its own rows and none of the online ones.
        let end_of_offline = At { step: 20, env_step: 0, phase: Phase::Offline };
        assert!(Continue::After(end_of_offline).keeps(20, Phase::Offline));
        assert!(!Continue::After(end_of_offline).keeps(21, Phase::Online));
        // Resumed before any checkpoint: the run starts over, its rows with it.
        drop_later_rows(&dir.path().join("eval.csv"), Continue::Fresh).unwrap();
        let eval = std::fs::read_to_string(dir.path().join("eval.csv")).unwrap();
        assert_eq!(eval, "step,env_step,phase,episode_reward,episode_success\n");
        std::fs::write(dir.path().join("bad.csv"), "step,env_step,phase\nx,0,offline\n").unwrap();
        let error = drop_later_rows(&dir.path().join("bad.csv"), Continue::Fresh).unwrap_err();
        assert!(format!("{error:#}").contains("bad.csv: a malformed row"), "{error:#}");
    }

    #[test]
    fn at_columns_are_its_serialised_field_names() {
        let mut writer = csv::Writer::from_writer(vec![]);
        writer.serialize(At { step: 1, env_step: 2, phase: Phase::Online }).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        assert_eq!(text.lines().next().unwrap(), At::COLUMNS.join(","));
    }
}
