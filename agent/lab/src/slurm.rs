//! The Slurm executor of `fowm-agent sweep`: the runs still to do as one `sbatch --array` job
//! (one task per run, after a job that collects the datasets they need), and the states of
//! submitted tasks from Slurm's accounting (`sacct`) or, where a cluster keeps none, its queue.
//!
//! Each task's script picks `train` for a new run or `train --resume` for a started one when it
//! starts, so a task that was killed is resumed by the next submission.

use anyhow::Context;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// How each run of a Slurm sweep asks for resources (`sweep --executor slurm`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SlurmOptions {
    /// `--partition`, or the cluster's default.
    pub partition: Option<String>,
    /// `--time` per run (Slurm's formats: `MM`, `HH:MM:SS`, `D-HH`), or the partition's limit.
    pub time: Option<String>,
    /// Cores per run; its libtorch threads too (OMP_NUM_THREADS).
    pub cpus_per_run: usize,
    /// GPUs per run (`--gres=gpu:N`); with any, runs train with `--device cuda`.
    pub gpus_per_run: usize,
}

impl Default for SlurmOptions {
    fn default() -> Self {
        Self { partition: None, time: None, cpus_per_run: 1, gpus_per_run: 0 }
    }
}

/// One run as its array task runs it.
pub struct ArrayRun {
    pub dir: PathBuf,
    /// `fowm-agent` arguments of a new run and of its resumption.
    pub new: Vec<String>,
    pub resume: Vec<String>,
}

/// A submitted task's state, reduced from Slurm's names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TaskState {
    Pending,
    Running,
    /// Left the queue (COMPLETED, FAILED, CANCELLED, TIMEOUT, OUT_OF_MEMORY, ...).
    Ended(String),
}

impl TaskState {
    fn parse(slurm: &str) -> Self {
        // sacct writes "CANCELLED by 0"; squeue's and sacct's names are otherwise alike.
        let name = slurm.split_whitespace().next().unwrap_or("");
        match name {
            "PENDING" | "REQUEUED" | "REQUEUE_HOLD" | "REQUEUE_FED" | "RESV_DEL_HOLD" => {
                TaskState::Pending
            }
            "RUNNING" | "CONFIGURING" | "COMPLETING" | "SUSPENDED" | "STAGE_OUT" | "SIGNALING"
            | "RESIZING" => TaskState::Running,
            other => TaskState::Ended(other.to_owned()),
        }
    }

    /// In the queue: neither to submit again nor failed yet.
    pub fn is_live(&self) -> bool {
        matches!(self, TaskState::Pending | TaskState::Running)
    }
}

impl SlurmOptions {
    /// Checks the options before anything is submitted.
    pub fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.cpus_per_run >= 1, "--cpus-per-run must be at least 1");
        for (flag, value) in [("--partition", &self.partition), ("--time", &self.time)] {
            if let Some(value) = value {
                anyhow::ensure!(
                    !value.is_empty()
                        && value.chars().all(|c| c.is_ascii_alphanumeric() || "-_:,.".contains(c)),
                    "{flag} {value:?}: letters, digits and -_:,. only"
                );
            }
        }
        Ok(())
    }

    /// The `#SBATCH` lines every job of the sweep shares.
    fn directives(&self, name: &str, cwd: &Path, output: &Path) -> Vec<String> {
        let mut lines = vec![
            format!("--job-name={name}"),
            format!("--chdir={}", cwd.display()),
            format!("--output={}", output.display()),
            "--ntasks=1".to_owned(),
        ];
        if let Some(partition) = &self.partition {
            lines.push(format!("--partition={partition}"));
        }
        if let Some(time) = &self.time {
            lines.push(format!("--time={time}"));
        }
        lines.into_iter().map(|l| format!("#SBATCH {l}")).collect()
    }
}

/// The batch script of a job that collects the sweep's datasets (`sweep_args`: the `fowm-agent`
/// arguments of `sweep --collect-only`).
pub fn collect_script(
    options: &SlurmOptions,
    name: &str,
    cwd: &Path,
    output: &Path,
    exe: &Path,
    sweep_args: &[String],
) -> String {
    let mut lines = vec!["#!/bin/bash".to_owned()];
    lines.extend(options.directives(&format!("{name}-data"), cwd, output));
    lines.push(format!("#SBATCH --cpus-per-task={}", options.cpus_per_run));
    lines.push("set -euo pipefail".to_owned());
    lines.push(format!("exec {}", crate::sweep::shell_line(exe, sweep_args)));
    lines.join("\n") + "\n"
}

/// The batch script of the array job: task K runs `runs[K]`, new or resumed as its folder says,
/// its output appended to RUN/train.log (as the local executor does); `after` is the job it waits
/// for (the datasets'), its failure cancelling the array.
pub fn array_script(
    options: &SlurmOptions,
    name: &str,
    cwd: &Path,
    output: &Path,
    exe: &Path,
    runs: &[ArrayRun],
    after: Option<&str>,
) -> String {
    let quote = |args: &[String]| crate::sweep::shell_line(exe, args);
    let mut lines = vec!["#!/bin/bash".to_owned()];
    lines.extend(options.directives(name, cwd, output));
    lines.push(format!("#SBATCH --array=0-{}", runs.len().saturating_sub(1)));
    lines.push(format!("#SBATCH --cpus-per-task={}", options.cpus_per_run));
    if options.gpus_per_run > 0 {
        lines.push(format!("#SBATCH --gres=gpu:{}", options.gpus_per_run));
    }
    if let Some(job) = after {
        lines.push(format!("#SBATCH --dependency=afterok:{job}"));
        lines.push("#SBATCH --kill-on-invalid-dep=yes".to_owned());
    }
    lines.push("set -euo pipefail".to_owned());
    lines.push(format!("export OMP_NUM_THREADS=${{OMP_NUM_THREADS:-{}}}", options.cpus_per_run));
    lines.push("case \"$SLURM_ARRAY_TASK_ID\" in".to_owned());
    for (k, run) in runs.iter().enumerate() {
        lines.push(format!("{k})"));
        lines.push(format!("  dir={}", crate::sweep::quote(&run.dir.to_string_lossy())));
        lines.push(format!("  new=({})", args_of(&quote(&run.new))));
        lines.push(format!("  resume=({})", args_of(&quote(&run.resume))));
        lines.push("  ;;".to_owned());
    }
    lines.push("*) echo \"no run for array task $SLURM_ARRAY_TASK_ID\" >&2; exit 2 ;;".to_owned());
    lines.push("esac".to_owned());
    lines.push(format!(
        "if [ -e \"$dir/{}\" ]; then echo \"finished already: $dir\"; exit 0; fi",
        crate::sweep::FINISHED_MARK
    ));
    lines.push("mkdir -p \"$dir\"".to_owned());
    lines.push(
        "if [ -e \"$dir/run.toml\" ]; then args=(\"${resume[@]}\"); else args=(\"${new[@]}\"); fi"
            .to_owned(),
    );
    lines.push(format!(
        "echo \"== $(date -u +%Y-%m-%dT%H:%M:%SZ) slurm task ${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}} runs: {} ${{args[*]}}\" >> \"$dir/{}\"",
        crate::sweep::quote(&exe.to_string_lossy()),
        crate::sweep::LOG
    ));
    lines.push(format!(
        "exec {} \"${{args[@]}}\" >> \"$dir/{}\" 2>&1",
        crate::sweep::quote(&exe.to_string_lossy()),
        crate::sweep::LOG
    ));
    lines.join("\n") + "\n"
}

/// A shell line's arguments without its program: `exe a b` → `a b`.
fn args_of(line: &str) -> &str {
    line.split_once(' ').map_or("", |(_, rest)| rest)
}

/// Submits `script` (written to `path`) with `sbatch`; returns the job id.
pub fn submit(path: &Path, script: &str) -> anyhow::Result<String> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    fowm_common::write_atomically(path, script.as_bytes())?;
    let output = Command::new("sbatch")
        .arg("--parsable")
        .arg(path)
        .output()
        .context("cannot run sbatch: the Slurm executor needs Slurm's commands on PATH")?;
    anyhow::ensure!(
        output.status.success(),
        "sbatch {} failed ({}): {}",
        path.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr).trim()
    );
    // `--parsable` prints "JOBID" or "JOBID;CLUSTER".
    let text = String::from_utf8_lossy(&output.stdout);
    let job = text.trim().split(';').next().unwrap_or("").to_owned();
    anyhow::ensure!(
        !job.is_empty() && job.chars().all(|c| c.is_ascii_digit()),
        "sbatch printed no job id: {text:?}"
    );
    Ok(job)
}

/// The states of the array tasks `JOB_K` of `jobs` that Slurm still knows: from `sacct` where the
/// cluster keeps accounting, else from `squeue` (which forgets a task MinJobAge after it ends).
pub fn task_states(jobs: &[&str]) -> anyhow::Result<BTreeMap<String, TaskState>> {
    if jobs.is_empty() {
        return Ok(BTreeMap::new());
    }
    let list = jobs.join(",");
    let sacct = Command::new("sacct")
        .args(["--noheader", "--parsable2", "--allocations", "--format=JobID,State"])
        .arg(format!("--jobs={list}"))
        .output();
    if let Ok(output) = &sacct {
        if output.status.success() {
            return Ok(parse_states(&String::from_utf8_lossy(&output.stdout), '|'));
        }
    }
    let mut states = BTreeMap::new();
    // squeue refuses a list naming a job it has forgotten: ask for each job alone.
    for job in jobs {
        let output = Command::new("squeue")
            .args(["--noheader", "--array", "--states=all", "--format=%i|%T"])
            .arg(format!("--jobs={job}"))
            .output()
            .context("cannot run squeue: the Slurm executor needs Slurm's commands on PATH")?;
        let text = String::from_utf8_lossy(&output.stdout);
        let stderr = String::from_utf8_lossy(&output.stderr);
        if !output.status.success() && !stderr.contains("Invalid job id") {
            anyhow::bail!("squeue --jobs={job} failed ({}): {}", output.status, stderr.trim());
        }
        states.extend(parse_states(&text, '|'));
    }
    Ok(states)
}

/// `ID<sep>STATE` lines → states by id (array tasks as `JOB_K`; a pending range `JOB_[2-4]`
/// expands).
fn parse_states(text: &str, sep: char) -> BTreeMap<String, TaskState> {
    let mut states = BTreeMap::new();
    for line in text.lines() {
        let Some((id, state)) = line.trim().split_once(sep) else { continue };
        let state = TaskState::parse(state);
        match id.split_once("_[") {
            Some((job, range)) => {
                for k in expand_range(range.trim_end_matches(']')) {
                    states.insert(format!("{job}_{k}"), state.clone());
                }
            }
            None => {
                states.insert(id.to_owned(), state);
            }
        }
    }
    states
}

/// `0-3,7,9-10%2` → 0, 1, 2, 3, 7, 9, 10 (a `%` limit ignored).
fn expand_range(range: &str) -> Vec<u64> {
    let range = range.split('%').next().unwrap_or("");
    let mut out = Vec::new();
    for part in range.split(',') {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<u64>(), b.parse::<u64>()) {
                    out.extend(a..=b);
                }
            }
            None => out.extend(part.parse::<u64>().ok()),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_parse_from_sacct_and_squeue() {
        let sacct = "12_0|COMPLETED\n12_1|CANCELLED by 0\n12_2|RUNNING\n12_[3-5,7]|PENDING\n";
        let states = parse_states(sacct, '|');
        assert_eq!(states["12_0"], TaskState::Ended("COMPLETED".into()));
        assert_eq!(states["12_1"], TaskState::Ended("CANCELLED".into()));
        assert_eq!(states["12_2"], TaskState::Running);
        for k in [3, 4, 5, 7] {
            assert_eq!(states[&format!("12_{k}")], TaskState::Pending);
        }
        assert!(!states.contains_key("12_6"));
        assert_eq!(expand_range("0-2%1"), [0, 1, 2]);
    }

    #[test]
    fn the_array_script_resumes_a_started_run_and_skips_a_finished_one() {
        let options = SlurmOptions {
            partition: Some("gpu".into()),
            time: Some("04:00:00".into()),
            cpus_per_run: 4,
            gpus_per_run: 1,
        };
        let runs = [ArrayRun {
            dir: PathBuf::from("out/xarm/push/fowm/seed-1"),
            new: ["train", "--out", "out/xarm/push/fowm/seed-1", "--set", "x=linear(1, 2)"]
                .map(String::from)
                .into(),
            resume: ["train", "--out", "out/xarm/push/fowm/seed-1", "--resume"]
                .map(String::from)
                .into(),
        }];
        let script = array_script(
            &options,
            "fowm-push",
            Path::new("/shared/work"),
            Path::new("out/slurm/%A_%a.out"),
            Path::new("/opt/fowm-agent"),
            &runs,
            Some("41"),
        );
        for line in [
            "#SBATCH --array=0-0",
            "#SBATCH --cpus-per-task=4",
            "#SBATCH --gres=gpu:1",
            "#SBATCH --partition=gpu",
            "#SBATCH --time=04:00:00",
            "#SBATCH --chdir=/shared/work",
            "#SBATCH --dependency=afterok:41",
            "export OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}",
            "  new=(train --out out/xarm/push/fowm/seed-1 --set 'x=linear(1, 2)')",
            "  resume=(train --out out/xarm/push/fowm/seed-1 --resume)",
        ] {
            assert!(script.lines().any(|l| l == line), "{line:?} missing from\n{script}");
        }
        assert!(script.contains("if [ -e \"$dir/curve.png\" ]"), "{script}");
        assert!(SlurmOptions { time: Some("1; rm -rf /".into()), ..options.clone() }
            .check()
            .is_err());
        assert!(SlurmOptions { cpus_per_run: 0, ..options }.check().is_err());
    }
}
