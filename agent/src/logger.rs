//! The run's records: RUN/metrics.csv (update figures, per 100 offline updates and per online
//! episode), RUN/eval.csv (every evaluation's means), RUN/eval_episodes.csv (every evaluation
//! episode), and RUN/curve.png (success against steps, the offline phase shaded) drawn from them
//! at the end; and `fowm-agent eval --csv`'s file of one evaluation's episodes.

use crate::evaluate::{EpisodeRecord, Evaluation};
use crate::learner::UpdateMetrics;
use anyhow::Context;
use fowm_chart::{self as chart, LineChart, Series};
use serde::Serialize;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

/// The training phase a record belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Offline,
    Online,
}

/// Where in the run a record was taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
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

/// The run's evaluations, as in RUN/eval.csv and RUN/eval_episodes.csv.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub evaluations: Vec<(At, Evaluation)>,
}

/// Appends the run's CSV files (headers only when new, so a resumed run continues them).
pub struct Logger {
    dir: PathBuf,
    metrics: csv::Writer<File>,
    evals: csv::Writer<File>,
    eval_episodes: csv::Writer<File>,
    pub summary: Summary,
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
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let metrics_header: Vec<&str> = At::COLUMNS
            .into_iter()
            .chain(["episode_reward", "episode_success"])
            .chain(UpdateMetrics::NAMES.iter().copied())
            .collect();
        let eval_header: Vec<&str> =
            At::COLUMNS.into_iter().chain(["episode_reward", "episode_success"]).collect();
        let episodes_header: Vec<&str> =
            At::COLUMNS.into_iter().chain(EpisodeRecord::COLUMNS).collect();
        Ok(Self {
            dir: dir.to_owned(),
            metrics: append_csv(&dir.join("metrics.csv"), &metrics_header)?,
            evals: append_csv(&dir.join("eval.csv"), &eval_header)?,
            eval_episodes: append_csv(&dir.join("eval_episodes.csv"), &episodes_header)?,
            summary: Summary::default(),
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
        write_row(&mut self.metrics, (at, reward, success, metrics), "metrics.csv")
    }

    /// The evaluation's eval_episodes.csv rows and its eval.csv row (its means), also kept in
    /// the summary.
    pub fn evaluation(&mut self, at: At, e: Evaluation) -> anyhow::Result<()> {
        for episode in &e.episodes {
            write_row(&mut self.eval_episodes, (at, episode), "eval_episodes.csv")?;
        }
        write_row(&mut self.evals, (at, e.episode_reward, e.success_rate), "eval.csv")?;
        self.summary.evaluations.push((at, e));
        Ok(())
    }

    /// Draws RUN/curve.png from this run's evaluations; returns the summary.
    pub fn finish(self, title: &str) -> anyhow::Result<Summary> {
        let points = |phase: Phase| -> Vec<(f64, f64)> {
            let evaluations = self.summary.evaluations.iter();
            evaluations
                .filter(|(at, _)| at.phase == phase)
                .map(|(at, e)| (at.step as f64, 100.0 * e.success_rate))
                .collect()
        };
        let (offline, mut online) = (points(Phase::Offline), points(Phase::Online));
        let boundary = offline.last().copied();
        if let (Some(last), false) = (boundary, online.is_empty()) {
            online.insert(0, last);
        }
        let series: Vec<Series> = [("offline pretraining", offline), ("online finetuning", online)]
            .into_iter()
            .filter(|(_, points)| !points.is_empty())
            .map(|(label, points)| Series { label: label.to_owned(), points, runs: Vec::new() })
            .collect();
        let chart = LineChart {
            title,
            x_label: "step (offline updates, then online agent steps)",
            y_label: "evaluation success (%)",
            series: &series,
            y_range: Some((0.0, 100.0)),
            phase_boundary: boundary.map(|(step, _)| (step, "online finetuning starts")),
            shaded_label: None,
        };
        chart::line_chart(&self.dir.join("curve.png"), &chart)?;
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
    fn at_columns_are_its_serialised_field_names() {
        let mut writer = csv::Writer::from_writer(vec![]);
        writer.serialize(At { step: 1, env_step: 2, phase: Phase::Online }).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        assert_eq!(text.lines().next().unwrap(), At::COLUMNS.join(","));
    }
}
