//! `fowm-agent sweep`: an experiment file (tasks × methods and their variants × seeds, the
//! datasets, named budgets) expanded into runs, each trained by this binary's `train` as a child
//! process in its own folder OUT/<task>/<method>[-<variant>]/seed-<n>, K at a time, or as the tasks
//! of a Slurm array job (crate::slurm). Finished runs are skipped and interrupted ones resumed, so
//! running a sweep again continues it; the state of every run is written to OUT/sweep.toml after
//! each one ends (or is submitted), and `--status` reports them.

use crate::config::Config;
use crate::method::Method;
use crate::slurm::{self, ArrayRun, SlurmOptions, TaskState};
use anyhow::Context;
use fowm_envs::ObsMode;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;

/// An experiment file (agent/experiments/*.toml; docs/agent.md, "Experiments").
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// What the experiment shows (free text).
    #[serde(default)]
    pub description: String,
    /// Run seeds (a budget may replace them).
    pub seeds: Vec<u64>,
    /// Config overrides (`key=value`) of every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// The tasks, by task id.
    pub tasks: BTreeMap<String, TaskEntry>,
    /// The methods and their variants: each entry is one curve of the comparison.
    pub methods: Vec<MethodEntry>,
    /// Offline datasets, by name: an existing folder, or collected into OUT/data/<name>.
    #[serde(default)]
    pub datasets: BTreeMap<String, DatasetEntry>,
    /// Named budgets (`--budget NAME`): config overrides applied before every other.
    pub budgets: BTreeMap<String, Budget>,
}

/// A task of the experiment.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskEntry {
    /// The name of the offline dataset (in `[datasets]`) the task's runs learn from; required
    /// when a method uses offline data (or `datasets`).
    pub dataset: Option<String>,
    /// Several datasets of the task (D4RL's hopper-medium and hopper-medium-replay): the runs of
    /// methods that use offline data go to OUT/<task>/<dataset>/<label>/seed-N, one set per
    /// dataset; methods without offline data run once, in OUT/<task>/<label>/seed-N.
    #[serde(default)]
    pub datasets: Vec<String>,
    /// Config overrides of the task's runs.
    #[serde(default)]
    pub set: Vec<String>,
}

/// A method, or a named variant of one, run on every task.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodEntry {
    pub method: Method,
    /// Names the variant: its runs go to <method>-<variant>.
    pub variant: Option<String>,
    /// Config overrides of the method's (or variant's) runs.
    #[serde(default)]
    pub set: Vec<String>,
}

/// An offline dataset: `path` (an existing dataset folder, relative to the current folder),
/// `collect` (arguments of `fowm-agent collect` besides --task, --out and --obs, e.g. the policy
/// and --episodes), or `train` (arguments of `fowm-agent train` besides --task, --out, --obs and
/// --keep-episodes: the dataset is a training run's online episodes, e.g. the paper's first N
/// steps of TD-MPC from scratch), each with the `task` to run on; `sha256`, if given, the
/// content hash the dataset must have (`fowm-data dataset hash`), so a sweep on another machine
/// checks that it trains on the same data.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    pub path: Option<PathBuf>,
    pub task: Option<String>,
    pub collect: Option<Vec<String>>,
    pub train: Option<Vec<String>>,
    /// With `collect`: collect with the final agent of this other dataset's `train` run
    /// (`--policy checkpoint:...`), made first: D4RL's "medium" data, the policy whose training
    /// episodes are the "medium-replay" data.
    pub policy_of: Option<String>,
    pub sha256: Option<String>,
}

/// A named budget.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Config overrides (`key=value`) of every run, before the experiment's, the task's and the
    /// method's.
    #[serde(default)]
    pub set: Vec<String>,
    /// Config overrides of one method's runs (all its variants) under this budget, by method
    /// name, after `set` (e.g. TD-MPC's seed steps and schedules scaled to a short run).
    #[serde(default)]
    pub methods: BTreeMap<String, Vec<String>>,
    /// Replaces the experiment's seeds.
    pub seeds: Option<Vec<u64>>,
    /// Observations of collected datasets and of runs without a dataset (TD-MPC from scratch).
    #[serde(default)]
    pub obs: ObsMode,
}

impl Experiment {
    /// Reads and checks an experiment file; errors name the file and the field.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the experiment file {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("experiment file {}", path.display()))
    }

    /// Parses and checks an experiment's TOML text.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let experiment: Experiment = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
        experiment.check()?;
        Ok(experiment)
    }

    /// The references between fields and the names that become folders.
    fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(!self.tasks.is_empty(), "`tasks` is empty");
        anyhow::ensure!(!self.methods.is_empty(), "`methods` is empty");
        anyhow::ensure!(!self.budgets.is_empty(), "`budgets` is empty");
        check_seeds(&self.seeds, "seeds")?;
        for (name, budget) in &self.budgets {
            check_name(name, &format!("budget name {name:?}"))?;
            for method in budget.methods.keys() {
                <Method as clap::ValueEnum>::from_str(method, false).map_err(|_| {
                    anyhow::anyhow!("budgets.{name}.methods: {method:?} is not a method")
                })?;
            }
            if let Some(seeds) = &budget.seeds {
                check_seeds(seeds, &format!("budgets.{name}.seeds"))?;
            }
        }
        let mut labels = BTreeSet::new();
        for (i, entry) in self.methods.iter().enumerate() {
            if let Some(variant) = &entry.variant {
                check_name(variant, &format!("methods[{i}].variant"))?;
            }
            let label = entry.label();
            anyhow::ensure!(labels.insert(label.clone()), "methods[{i}]: {label} is listed twice");
        }
        for (name, d) in &self.datasets {
            check_name(name, &format!("dataset name {name:?}"))?;
            match (&d.path, &d.collect, &d.train, &d.task) {
                (Some(_), None, None, None)
                | (None, Some(_), None, Some(_))
                | (None, None, Some(_), Some(_)) => {}
                (None, Some(_), None, None) => {
                    anyhow::bail!("datasets.{name}: `collect` needs `task`")
                }
                (None, None, Some(_), None) => anyhow::bail!("datasets.{name}: `train` needs `task`"),
                _ => anyhow::bail!(
                    "datasets.{name}: give one of `path`, `collect` and `task`, or `train` and `task`"
                ),
            }
        }
        let known = || self.datasets.keys().cloned().collect::<Vec<_>>().join(", ");
        for (name, d) in &self.datasets {
            let Some(source) = &d.policy_of else { continue };
            let trained = self.datasets.get(source).is_some_and(|s| s.train.is_some());
            anyhow::ensure!(
                d.collect.is_some() && trained,
                "datasets.{name}.policy_of: {source:?} must be a `train` dataset of [datasets] \
                 and {name} a `collect` one (known: {})",
                known()
            );
        }
        let offline = self.methods.iter().any(|m| m.method.uses_offline_data());
        for (task, entry) in &self.tasks {
            check_name(task, &format!("task {task:?}"))?;
            anyhow::ensure!(
                entry.dataset.is_none() || entry.datasets.is_empty(),
                "tasks.{task:?}: give `dataset` or `datasets`, not both"
            );
            let names: Vec<&String> = entry.dataset.iter().chain(&entry.datasets).collect();
            for name in &names {
                anyhow::ensure!(
                    self.datasets.contains_key(*name),
                    "tasks.{task:?}: no dataset {name:?} in [datasets] (known: {})",
                    known()
                );
            }
            anyhow::ensure!(
                !offline || !names.is_empty(),
                "tasks.{task:?}: `dataset` is missing (a method learns from offline data)"
            );
        }
        Ok(())
    }
}

/// Seeds must be given and distinct.
fn check_seeds(seeds: &[u64], field: &str) -> anyhow::Result<()> {
    anyhow::ensure!(!seeds.is_empty(), "`{field}` is empty");
    let distinct: BTreeSet<_> = seeds.iter().collect();
    anyhow::ensure!(distinct.len() == seeds.len(), "`{field}` lists a seed twice");
    Ok(())
}

/// A name that becomes part of a path: letters, digits, `-`, `_`, `.` and (tasks) `/`, never `..`.
fn check_name(name: &str, what: &str) -> anyhow::Result<()> {
    let ok = !name.is_empty()
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_./".contains(c))
        && name.split('/').all(|part| !part.is_empty() && part != "." && part != "..");
    anyhow::ensure!(ok, "{what}: use letters, digits, - _ . (and / in task ids)");
    Ok(())
}

impl MethodEntry {
    /// The run folder's name: the method, and `-<variant>` for a variant.
    pub fn label(&self) -> String {
        match &self.variant {
            Some(v) => format!("{}-{v}", self.method),
            None => self.method.to_string(),
        }
    }
}

/// A dataset the sweep collects before the runs that need it.
#[derive(Clone, Debug, PartialEq)]
pub struct Collection {
    pub name: String,
    pub dir: PathBuf,
    /// `fowm-agent` arguments (collect, --resume when the folder holds a dataset; or train
    /// --keep-episodes), none when the dataset is complete.
    pub args: Vec<String>,
    /// Folders removed before running `args` (an unfinished training run and its episodes).
    pub fresh: Vec<PathBuf>,
    /// The content hash the dataset must have, if the experiment pins it.
    pub sha256: Option<String>,
    /// The dataset whose training run's agent collects this one (`policy_of`): made first, and
    /// this one fails when it does.
    pub after: Option<String>,
}

/// `names` and, transitively, the datasets their collections come after.
fn with_sources<'a>(names: BTreeSet<&'a str>, collections: &'a [Collection]) -> BTreeSet<&'a str> {
    let mut all = names;
    loop {
        let sources: Vec<&str> = collections
            .iter()
            .filter(|c| all.contains(c.name.as_str()))
            .filter_map(|c| c.after.as_deref())
            .filter(|s| !all.contains(s))
            .collect();
        if sources.is_empty() {
            return all;
        }
        all.extend(sources);
    }
}

impl Collection {
    /// Makes the dataset (unless complete) and verifies it.
    fn collect(&self, exe: &Path, log: &Path) -> anyhow::Result<()> {
        if !self.args.is_empty() {
            for dir in self.fresh.iter().filter(|d| d.exists()) {
                std::fs::remove_dir_all(dir)
                    .with_context(|| format!("cannot clear {}", dir.display()))?;
            }
            run_logged(exe, &self.args, log, 1)?;
        }
        self.verify()
    }

    /// Checks the collected dataset's content hash against the pinned one (printing it, to pin).
    pub fn verify(&self) -> anyhow::Result<()> {
        let hash = fowm_data::Manifest::content_hash(&self.dir)?;
        println!("dataset {}: sha256 {hash}", self.name);
        match &self.sha256 {
            Some(pinned) if *pinned != hash => anyhow::bail!(
                "its content hash is {hash}, the experiment file pins {pinned}: this machine \
                 collected other data from the same recipe (another build, CPU or simulator?)"
            ),
            _ => Ok(()),
        }
    }
}

/// One run of the matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    pub task: String,
    pub method: Method,
    /// `<method>[-<variant>]`.
    pub label: String,
    pub seed: u64,
    pub dir: PathBuf,
    pub dataset: Option<PathBuf>,
    /// The name of the dataset to collect first, if the sweep collects it.
    pub collection: Option<String>,
    pub obs: ObsMode,
    /// Config overrides, in order: the budget's, the budget's for the method, the experiment's,
    /// the task's, the method entry's.
    pub sets: Vec<String>,
}

/// An experiment expanded for one budget: what to collect and what to run.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub collections: Vec<Collection>,
    pub runs: Vec<RunSpec>,
}

/// Expands `experiment` under `budget` into runs in `out` (tasks, then methods, then seeds), and
/// resolves each run's config so bad overrides fail before anything runs.
pub fn plan(experiment: &Experiment, budget: &str, out: &Path) -> anyhow::Result<Plan> {
    let chosen = experiment.budgets.get(budget).with_context(|| {
        let known: Vec<&str> = experiment.budgets.keys().map(String::as_str).collect();
        format!("no budget {budget:?} in the experiment (it has {})", known.join(", "))
    })?;
    let seeds = chosen.seeds.as_ref().unwrap_or(&experiment.seeds);
    let dataset_dir = |name: &str| out.join("data").join(name);
    let mut runs = Vec::new();
    let mut used = BTreeSet::new();
    for (task, task_entry) in &experiment.tasks {
        for entry in &experiment.methods {
            let no_sets = Vec::new();
            let budget_method = chosen.methods.get(entry.method.name()).unwrap_or(&no_sets);
            let sets: Vec<String> =
                [&chosen.set, budget_method, &experiment.set, &task_entry.set, &entry.set]
                    .into_iter()
                    .flatten()
                    .cloned()
                    .collect();
            let label = entry.label();
            Config::resolve(task, entry.method, None, &sets)
                .with_context(|| format!("the config of {label} on {task} (budget {budget})"))?;
            // The datasets this method's runs learn from (none for a method without offline
            // data), each with the folder its runs go to.
            let task_dir = out.join(task);
            let sources: Vec<(Option<&str>, PathBuf)> = match entry.method.uses_offline_data() {
                false => vec![(None, task_dir.join(&label))],
                true if task_entry.datasets.is_empty() => {
                    vec![(task_entry.dataset.as_deref(), task_dir.join(&label))]
                }
                true => task_entry
                    .datasets
                    .iter()
                    .map(|name| (Some(name.as_str()), task_dir.join(name).join(&label)))
                    .collect(),
            };
            for (named, dir) in sources {
                let source = named.map(|name| (name, &experiment.datasets[name]));
                let dataset =
                    source.map(|(name, d)| d.path.clone().unwrap_or_else(|| dataset_dir(name)));
                let collection =
                    source.filter(|(_, d)| d.path.is_none()).map(|(name, _)| name.to_owned());
                used.extend(collection.clone());
                for &seed in seeds {
                    runs.push(RunSpec {
                        task: task.clone(),
                        method: entry.method,
                        label: label.clone(),
                        seed,
                        dir: dir.join(format!("seed-{seed}")),
                        dataset: dataset.clone(),
                        collection: collection.clone(),
                        obs: chosen.obs,
                        sets: sets.clone(),
                    });
                }
            }
        }
    }
    // A dataset collected by another's trained agent comes after that one.
    let sources: Vec<String> =
        used.iter().filter_map(|name| experiment.datasets[name].policy_of.clone()).collect();
    let mut ordered: Vec<String> = sources.iter().filter(|s| !used.contains(*s)).cloned().collect();
    ordered.sort();
    ordered.dedup();
    ordered.extend(used.iter().filter(|n| experiment.datasets[*n].policy_of.is_none()).cloned());
    ordered.extend(used.iter().filter(|n| experiment.datasets[*n].policy_of.is_some()).cloned());
    let collections = ordered
        .into_iter()
        .map(|name| {
            let d = &experiment.datasets[&name];
            let dir = dataset_dir(&name);
            let task = d.task.as_deref().unwrap_or_default();
            let obs = chosen.obs.to_string();
            let sha256 = d.sha256.clone();
            if let Some(train) = &d.train {
                // The run that keeps its episodes, beside the dataset; a run that did not finish
                // is started again from nothing (--keep-episodes starts a new dataset).
                let run = out.join("data").join(format!("{name}-run"));
                let done = run_state(&run) == RunState::Finished
                    && dir.join(fowm_data::format::MANIFEST).exists();
                let mut args: Vec<String> = ["train", "--task", task].map(str::to_owned).into();
                args.extend(["--out".into(), path_arg(&run), "--obs".into(), obs]);
                args.extend(["--keep-episodes".into(), path_arg(&dir)]);
                args.extend(train.iter().cloned());
                let (args, fresh) = match done {
                    true => (Vec::new(), Vec::new()),
                    false => (args, vec![dir.clone(), run]),
                };
                return Collection { name, dir, args, fresh, sha256, after: None };
            }
            let mut args: Vec<String> = ["collect", "--task", task].map(str::to_owned).into();
            args.extend(["--out".into(), path_arg(&dir), "--obs".into(), obs]);
            args.extend(d.collect.iter().flatten().cloned());
            // Collected by another dataset's trained agent: continued only while that agent is
            // the finished run's, else made again from nothing (no episodes of two policies).
            let mut source_done = true;
            if let Some(source) = &d.policy_of {
                let run = out.join("data").join(format!("{source}-run"));
                source_done = run_state(&run) == RunState::Finished;
                args.extend(["--policy".into(), format!("checkpoint:{}", path_arg(&run))]);
            }
            let mut fresh = Vec::new();
            if dir.join(fowm_data::format::MANIFEST).exists() {
                match source_done {
                    true => args.push("--resume".into()),
                    false => fresh.push(dir.clone()),
                }
            }
            Collection { name, dir, args, fresh, sha256, after: d.policy_of.clone() }
        })
        .collect();
    Ok(Plan { collections, runs })
}

fn path_arg(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// How far a run folder got.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunState {
    /// No run yet (no RUN/run.toml).
    New,
    /// Started and not finished: resumed with `train --resume`.
    Started,
    /// Finished: `train` draws RUN/curve.png last, after the final checkpoint.
    Finished,
}

/// The file `train` writes last: its presence marks a finished run.
pub const FINISHED_MARK: &str = "curve.png";
/// The run folder's log of the sweep's `train` processes (stdout and stderr, appended).
pub const LOG: &str = "train.log";

/// The state of the run in `dir`.
pub fn run_state(dir: &Path) -> RunState {
    if dir.join(FINISHED_MARK).exists() {
        RunState::Finished
    } else if dir.join("run.toml").exists() {
        RunState::Started
    } else {
        RunState::New
    }
}

impl RunSpec {
    /// The `fowm-agent` arguments that continue the run from `state` (none when finished): a new
    /// run with the resolved overrides, or `train --resume` (the run keeps its own config).
    pub fn train_args(&self, state: RunState) -> Option<Vec<String>> {
        let dir = path_arg(&self.dir);
        let mut args: Vec<String> =
            ["train", "--task", &self.task, "--method", self.method.name(), "--out", &dir]
                .map(str::to_owned)
                .into();
        match state {
            RunState::Finished => return None,
            RunState::Started => args.push("--resume".into()),
            RunState::New => {
                args.extend(["--seed".into(), self.seed.to_string()]);
                args.extend(["--obs".into(), self.obs.to_string()]);
                if let Some(dataset) = &self.dataset {
                    args.extend(["--dataset".into(), path_arg(dataset)]);
                }
                for set in &self.sets {
                    args.extend(["--set".into(), set.clone()]);
                }
            }
        }
        Some(args)
    }
}

/// What became of a run, as OUT/sweep.toml records it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Finished (now or by an earlier sweep).
    Done,
    /// Its `train` failed (see RUN/train.log); the next sweep resumes it.
    Failed,
    /// Not run to the end yet.
    Pending,
}

/// One run's line of OUT/sweep.toml.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunRecord {
    pub task: String,
    pub label: String,
    pub seed: u64,
    pub dir: PathBuf,
    pub status: Status,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The Slurm array task (`JOB_K`) the run was last submitted as.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slurm: Option<String>,
}

/// One submission of a Slurm sweep, as OUT/sweep.toml records it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SlurmJob {
    /// The array job's id (its tasks are `JOB_0`, `JOB_1`, ...).
    pub job: String,
    /// The job collecting the datasets first, if any had to be made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_job: Option<String>,
    pub script: PathBuf,
    pub submitted: String,
    pub runs: usize,
}

/// OUT/sweep.toml: the experiment, the budget, the counts and every run's status.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepSummary {
    pub experiment: PathBuf,
    pub budget: String,
    pub done: usize,
    pub failed: usize,
    pub pending: usize,
    pub runs: Vec<RunRecord>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub slurm_jobs: Vec<SlurmJob>,
}

impl SweepSummary {
    fn new(experiment: &Path, budget: &str, runs: Vec<RunRecord>) -> Self {
        let mut summary = Self {
            experiment: experiment.to_owned(),
            budget: budget.to_owned(),
            done: 0,
            failed: 0,
            pending: 0,
            runs,
            slurm_jobs: Vec::new(),
        };
        summary.count();
        summary
    }

    /// OUT/sweep.toml as an earlier sweep left it, if any.
    pub fn read(out: &Path) -> anyhow::Result<Option<Self>> {
        let path = out.join("sweep.toml");
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        toml::from_str(&text)
            .map(Some)
            .with_context(|| format!("{} is not a sweep's", path.display()))
    }

    fn count(&mut self) {
        let count = |s: Status| self.runs.iter().filter(|r| r.status == s).count();
        (self.done, self.failed, self.pending) =
            (count(Status::Done), count(Status::Failed), count(Status::Pending));
    }

    /// Writes OUT/sweep.toml atomically.
    pub fn write(&self, out: &Path) -> anyhow::Result<()> {
        let text = toml::to_string(self).context("cannot describe the sweep")?;
        fowm_common::write_atomically(&out.join("sweep.toml"), text.as_bytes())
    }
}

/// Where a sweep's runs run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Executor {
    /// Child processes of this one, `parallel` at a time.
    Local { parallel: usize },
    /// One `sbatch --array` job on the Slurm cluster this machine submits to.
    Slurm(SlurmOptions),
}

/// What `fowm-agent sweep` is asked to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SweepAction {
    /// Collect the datasets and run (or submit) the runs.
    Run,
    /// Print the commands instead of running them.
    DryRun,
    /// Only collect and verify the datasets the runs need (a Slurm sweep's first job).
    CollectOnly,
}

/// `fowm-agent sweep`'s inputs.
pub struct SweepOptions {
    pub experiment: PathBuf,
    pub budget: String,
    pub out: PathBuf,
    pub executor: Executor,
    pub action: SweepAction,
    /// The `fowm-agent` binary the runs use.
    pub exe: PathBuf,
    /// Only these tasks and seeds of the experiment (all when empty): a part of a sweep, whose
    /// runs the whole sweep later skips.
    pub only_tasks: Vec<String>,
    pub only_seeds: Vec<u64>,
}

/// Keeps the runs of `tasks` and `seeds` (all when empty) and the collections they use; a task
/// or seed the plan does not have is an error naming it.
pub fn select(mut plan: Plan, tasks: &[String], seeds: &[u64]) -> anyhow::Result<Plan> {
    for task in tasks {
        anyhow::ensure!(
            plan.runs.iter().any(|r| &r.task == task),
            "--task {task}: the experiment has no such task"
        );
    }
    for seed in seeds {
        anyhow::ensure!(
            plan.runs.iter().any(|r| r.seed == *seed),
            "--seed {seed}: the experiment (under this budget) has no such seed"
        );
    }
    plan.runs.retain(|r| {
        (tasks.is_empty() || tasks.contains(&r.task))
            && (seeds.is_empty() || seeds.contains(&r.seed))
    });
    let used: BTreeSet<&str> = plan.runs.iter().filter_map(|r| r.collection.as_deref()).collect();
    let used: BTreeSet<String> =
        with_sources(used, &plan.collections).into_iter().map(str::to_owned).collect();
    plan.collections.retain(|c| used.contains(&c.name));
    Ok(plan)
}

/// The selected runs of a sweep, each run's folder state and record (carrying the Slurm task
/// an earlier submission recorded): `summary.runs[i]` is `plan.runs[i]`'s, followed by the records
/// of runs outside the selection.
struct Selected {
    plan: Plan,
    states: Vec<RunState>,
    summary: SweepSummary,
}

/// The plan of `options`' experiment and budget, with only its tasks and seeds.
pub fn selected_plan(options: &SweepOptions) -> anyhow::Result<Plan> {
    let experiment = Experiment::read(&options.experiment)?;
    select(
        plan(&experiment, &options.budget, &options.out)?,
        &options.only_tasks,
        &options.only_seeds,
    )
}

fn selected(options: &SweepOptions) -> anyhow::Result<Selected> {
    let plan = selected_plan(options)?;
    let states: Vec<RunState> = plan.runs.iter().map(|r| run_state(&r.dir)).collect();
    let previous = SweepSummary::read(&options.out)?;
    let earlier = |dir: &Path| previous.as_ref()?.runs.iter().find(|r| r.dir == dir).cloned();
    let mut records: Vec<RunRecord> = plan
        .runs
        .iter()
        .zip(&states)
        .map(|(run, &state)| {
            let earlier = earlier(&run.dir);
            RunRecord {
                task: run.task.clone(),
                label: run.label.clone(),
                seed: run.seed,
                dir: run.dir.clone(),
                status: match (state, &earlier) {
                    (RunState::Finished, _) => Status::Done,
                    (_, Some(e)) if e.status == Status::Failed => Status::Failed,
                    _ => Status::Pending,
                },
                error: earlier.as_ref().and_then(|e| e.error.clone()),
                slurm: earlier.and_then(|e| e.slurm),
            }
        })
        .collect();
    // The runs an earlier sweep recorded outside this selection (another --task or --seed) stay
    // recorded after the selected ones, so that a part of a sweep forgets none of its tasks.
    let (jobs, others) = match previous {
        Some(p) => (p.slurm_jobs, p.runs),
        None => (Vec::new(), Vec::new()),
    };
    let selected: BTreeSet<&Path> = plan.runs.iter().map(|r| r.dir.as_path()).collect();
    let kept: Vec<RunRecord> =
        others.into_iter().filter(|r| !selected.contains(r.dir.as_path())).collect();
    records.extend(kept);
    let mut summary = SweepSummary::new(&options.experiment, &options.budget, records);
    summary.slurm_jobs = jobs;
    Ok(Selected { plan, states, summary })
}

/// The collections the runs `todo` need, with the datasets theirs are collected from.
fn needed<'a>(plan: &'a Plan, todo: &[usize]) -> Vec<&'a Collection> {
    let names: BTreeSet<&str> =
        todo.iter().filter_map(|&i| plan.runs[i].collection.as_deref()).collect();
    let names = with_sources(names, &plan.collections);
    plan.collections.iter().filter(|c| names.contains(c.name.as_str())).collect()
}

/// Collects `collections` in order; the error of each that failed, by name (one collected from
/// a failed one fails too).
fn collect_all(collections: &[&Collection], options: &SweepOptions) -> BTreeMap<String, String> {
    let mut failed = BTreeMap::new();
    for c in collections {
        println!("collecting the dataset {} into {}", c.name, c.dir.display());
        let log = options.out.join("data").join(format!("{}.log", c.name));
        let collected = match c.after.as_ref().filter(|a| failed.contains_key(*a)) {
            Some(source) => {
                Err(anyhow::anyhow!("the dataset {source} it is collected from failed"))
            }
            None => c.collect(&options.exe, &log),
        };
        if let Err(e) = collected {
            eprintln!("sweep: the dataset {} failed: {e:#}", c.name);
            failed.insert(c.name.clone(), format!("dataset {}: {e:#}", c.name));
        }
    }
    failed
}

/// Runs (or submits, or with a dry run prints) the sweep; returns its summary (also in
/// OUT/sweep.toml).
pub fn sweep(options: &SweepOptions) -> anyhow::Result<SweepSummary> {
    match &options.executor {
        Executor::Local { parallel } => {
            anyhow::ensure!(*parallel >= 1, "--parallel must be at least 1")
        }
        Executor::Slurm(slurm) => slurm.check()?,
    }
    let Selected { plan, states, summary } = selected(options)?;
    // A Slurm task still queued or running keeps its run: it is not submitted twice.
    let live = match &options.executor {
        Executor::Slurm(_) if options.action == SweepAction::Run => live_tasks(&summary)?,
        _ => BTreeSet::new(),
    };
    let todo: Vec<usize> = (0..plan.runs.len())
        .filter(|&i| states[i] != RunState::Finished)
        .filter(|&i| summary.runs[i].slurm.as_ref().is_none_or(|id| !live.contains(id)))
        .collect();
    let collections = needed(&plan, &todo);
    if options.action == SweepAction::CollectOnly {
        let failed = collect_all(&collections, options);
        anyhow::ensure!(
            failed.is_empty(),
            "{}",
            failed.into_values().collect::<Vec<_>>().join("; ")
        );
        return Ok(summary);
    }
    let unfinished = (0..plan.runs.len()).filter(|&i| states[i] != RunState::Finished).count();
    println!(
        "sweep {} (budget {}): {} runs, {} finished, {} to run{}",
        options.experiment.display(),
        options.budget,
        plan.runs.len(),
        plan.runs.len() - unfinished,
        todo.len(),
        match &options.executor {
            Executor::Local { parallel } if *parallel > 1 => format!(", {parallel} at a time"),
            Executor::Local { .. } => String::new(),
            Executor::Slurm(_) => format!(
                " on Slurm{}",
                match unfinished - todo.len() {
                    0 => String::new(),
                    n => format!(" ({n} more queued or running there)"),
                }
            ),
        }
    );
    if options.action == SweepAction::DryRun {
        for c in &collections {
            match c.args.is_empty() {
                true => println!("# collected: {}", c.dir.display()),
                false => println!("{}", shell_line(&options.exe, &c.args)),
            }
        }
        for (i, (run, &state)) in plan.runs.iter().zip(&states).enumerate() {
            match run.train_args(state) {
                Some(_) if !todo.contains(&i) => println!("# queued: {}", run.dir.display()),
                Some(args) => println!("{}", shell_line(&options.exe, &args)),
                None => println!("# finished: {}", run.dir.display()),
            }
        }
        return Ok(summary);
    }
    match &options.executor {
        Executor::Local { parallel } => {
            run_locally(options, *parallel, &plan, summary, &todo, &collections)
        }
        Executor::Slurm(slurm) => {
            submit_to_slurm(options, slurm, &plan, summary, &todo, &collections)
        }
    }
}

/// The Slurm tasks of `summary`'s runs still queued or running.
fn live_tasks(summary: &SweepSummary) -> anyhow::Result<BTreeSet<String>> {
    let states = slurm::task_states(&submitted_jobs(summary))?;
    Ok(states.into_iter().filter(|(_, s)| s.is_live()).map(|(id, _)| id).collect())
}

/// The array jobs `summary`'s runs were last submitted in.
fn submitted_jobs(summary: &SweepSummary) -> Vec<&str> {
    let jobs: BTreeSet<&str> =
        summary.runs.iter().filter_map(|r| r.slurm.as_deref()?.split('_').next()).collect();
    jobs.into_iter().collect()
}

/// Runs `todo` here, `parallel` at a time, after collecting their datasets.
fn run_locally(
    options: &SweepOptions,
    parallel: usize,
    plan: &Plan,
    summary: SweepSummary,
    todo: &[usize],
    collections: &[&Collection],
) -> anyhow::Result<SweepSummary> {
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let summary = Mutex::new(summary);
    summary.lock().unwrap().write(&options.out)?;
    let failed_collections = collect_all(collections, options);
    let queue: Mutex<VecDeque<usize>> = Mutex::new(VecDeque::new());
    for &i in todo {
        let blocked = plan.runs[i].collection.as_ref().and_then(|c| failed_collections.get(c));
        match blocked {
            Some(error) => finish(&summary, &options.out, i, Err(anyhow::anyhow!("{error}")))?,
            None => queue.lock().unwrap().push_back(i),
        }
    }
    let threads = threads_per_run(parallel);
    let started = std::time::Instant::now();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let workers: Vec<_> = (0..parallel)
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let Some(i) = queue.lock().unwrap().pop_front() else { return Ok(()) };
                        let run = &plan.runs[i];
                        let args = run.train_args(run_state(&run.dir));
                        let Some(args) = args else {
                            finish(&summary, &options.out, i, Ok(()))?;
                            continue;
                        };
                        println!("start {} ({})", run.dir.display(), args.join(" "));
                        std::fs::create_dir_all(&run.dir)
                            .with_context(|| format!("cannot create {}", run.dir.display()))?;
                        let result = run_logged(&options.exe, &args, &run.dir.join(LOG), threads);
                        finish(&summary, &options.out, i, result)?;
                    }
                })
            })
            .collect();
        for worker in workers {
            worker.join().expect("a sweep worker panicked")?;
        }
        Ok(())
    })?;
    let summary = summary.into_inner().unwrap();
    println!(
        "sweep finished in {:.0} s: {} done, {} failed, {} pending ({})",
        started.elapsed().as_secs_f64(),
        summary.done,
        summary.failed,
        summary.pending,
        options.out.join("sweep.toml").display()
    );
    for r in summary.runs.iter().filter(|r| r.status == Status::Failed) {
        println!("  failed: {}: {}", r.dir.display(), r.error.as_deref().unwrap_or(""));
    }
    Ok(summary)
}

/// Submits `todo` as one array job (after a job collecting the datasets they need, when some
/// are not made yet) and records each run's task in OUT/sweep.toml.
fn submit_to_slurm(
    options: &SweepOptions,
    slurm: &SlurmOptions,
    plan: &Plan,
    mut summary: SweepSummary,
    todo: &[usize],
    collections: &[&Collection],
) -> anyhow::Result<SweepSummary> {
    if todo.is_empty() {
        println!("nothing to submit");
        return Ok(summary);
    }
    let dir = options.out.join("slurm");
    let cwd = std::env::current_dir().context("cannot read the working folder")?;
    let stem = options.experiment.file_stem().map_or("sweep".into(), |s| s.to_string_lossy());
    let name = format!("fowm-{stem}");
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace([':', '-'], "");
    for c in collections.iter().filter(|c| c.args.is_empty()) {
        c.verify()?;
    }
    let data_job = match collections.iter().any(|c| !c.args.is_empty()) {
        false => None,
        true => {
            let mut args: Vec<String> = vec!["sweep".into(), path_arg(&options.experiment)];
            args.extend(["--budget".into(), options.budget.clone()]);
            args.extend(["--out".into(), path_arg(&options.out), "--collect-only".into()]);
            for task in &options.only_tasks {
                args.extend(["--task".into(), task.clone()]);
            }
            for seed in &options.only_seeds {
                args.extend(["--seed".into(), seed.to_string()]);
            }
            let output = dir.join(format!("{stamp}-data.out"));
            let script = slurm::collect_script(slurm, &name, &cwd, &output, &options.exe, &args);
            let job = slurm::submit(&dir.join(format!("{stamp}-data.sh")), &script)?;
            println!("submitted the datasets' collection as Slurm job {job}");
            Some(job)
        }
    };
    let device: &[String] =
        if slurm.gpus_per_run > 0 { &["--device".into(), "cuda".into()] } else { &[] };
    let runs: Vec<ArrayRun> = todo
        .iter()
        .map(|&i| {
            let run = &plan.runs[i];
            let with_device = |state| {
                let mut args = run.train_args(state).expect("an unfinished run has arguments");
                args.extend_from_slice(device);
                args
            };
            ArrayRun {
                dir: run.dir.clone(),
                new: with_device(RunState::New),
                resume: with_device(RunState::Started),
            }
        })
        .collect();
    let script_path = dir.join(format!("{stamp}-runs.sh"));
    let output = dir.join("%A_%a.out");
    let script =
        slurm::array_script(slurm, &name, &cwd, &output, &options.exe, &runs, data_job.as_deref());
    let job = slurm::submit(&script_path, &script).with_context(|| match &data_job {
        Some(data) => format!("the runs were not submitted (cancel the datasets' job {data})"),
        None => "the runs were not submitted".into(),
    })?;
    for (k, &i) in todo.iter().enumerate() {
        let record = &mut summary.runs[i];
        record.slurm = Some(format!("{job}_{k}"));
        record.status = Status::Pending;
        record.error = None;
    }
    summary.slurm_jobs.push(SlurmJob {
        job: job.clone(),
        data_job,
        script: script_path,
        submitted: stamp,
        runs: todo.len(),
    });
    summary.count();
    summary.write(&options.out)?;
    println!(
        "submitted {} runs as Slurm array job {job} ({}); follow them with --status",
        todo.len(),
        options.out.join("sweep.toml").display()
    );
    Ok(summary)
}

/// Records how run `i` ended, prints it and rewrites OUT/sweep.toml.
fn finish(
    summary: &Mutex<SweepSummary>,
    out: &Path,
    i: usize,
    result: anyhow::Result<()>,
) -> anyhow::Result<()> {
    let mut summary = summary.lock().unwrap();
    let record = &mut summary.runs[i];
    match result {
        Ok(()) => {
            record.status = Status::Done;
            record.error = None;
            println!("done  {}", record.dir.display());
        }
        Err(e) => {
            record.status = Status::Failed;
            record.error = Some(format!("{e:#}"));
            eprintln!("sweep: {} failed: {e:#}", record.dir.display());
        }
    }
    summary.count();
    summary.write(out)
}

/// Runs `exe args` with stdout and stderr appended to `log` (after a line naming the command),
/// libtorch limited to `threads` threads unless OMP_NUM_THREADS is set; an error (naming the log
/// and its last lines) when it fails.
fn run_logged(exe: &Path, args: &[String], log: &Path, threads: usize) -> anyhow::Result<()> {
    if let Some(dir) = log.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    use std::io::Write;
    let now = humantime::format_rfc3339_seconds(std::time::SystemTime::now());
    writeln!(file, "== {now} fowm-agent sweep runs: {}", shell_line(exe, args))?;
    let mut command = Command::new(exe);
    command.args(args).stdin(Stdio::null()).stdout(file.try_clone()?).stderr(file);
    if std::env::var_os("OMP_NUM_THREADS").is_none() {
        command.env("OMP_NUM_THREADS", threads.to_string());
    }
    let status = command.status().with_context(|| format!("cannot start {}", exe.display()))?;
    if status.success() {
        return Ok(());
    }
    anyhow::bail!("{status}; log {}: {}", log.display(), log_tail(log))
}

/// The last three lines of the file at `path`, joined by " | " (empty when unreadable).
fn log_tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let tail: Vec<&str> = text.lines().rev().take(3).collect();
    tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
}

/// Where a run stands, as `sweep --status` reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Progress {
    Finished,
    /// Its Slurm task runs.
    Running,
    /// Its Slurm task waits in the queue.
    Queued,
    /// It failed (why, and its log's last lines); the next sweep resumes it.
    Failed(String),
    /// Started and stopped before its end; the next sweep resumes it.
    Started,
    New,
}

impl Progress {
    pub fn name(&self) -> &'static str {
        match self {
            Progress::Finished => "finished",
            Progress::Running => "running",
            Progress::Queued => "pending",
            Progress::Failed(_) => "failed",
            Progress::Started => "started",
            Progress::New => "new",
        }
    }
}

/// One run's line of `sweep --status`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunProgress {
    pub dir: PathBuf,
    /// The Slurm array task it was last submitted as.
    pub slurm: Option<String>,
    pub progress: Progress,
}

/// Each selected run's progress: from its folder, OUT/sweep.toml and, for runs submitted to
/// Slurm, the cluster's accounting or queue.
pub fn status(options: &SweepOptions) -> anyhow::Result<Vec<RunProgress>> {
    let Selected { plan, states, summary } = selected(options)?;
    let jobs = submitted_jobs(&summary);
    let tasks = slurm::task_states(&jobs)?;
    let lines = plan.runs.iter().zip(&states).zip(&summary.runs);
    let progress = lines.map(|((run, &state), record)| {
        let log = run.dir.join(LOG);
        let failed = |why: String| {
            let tail = match log.exists() {
                true => log_tail(&log),
                false => {
                    let id = record.slurm.as_deref().unwrap_or("");
                    log_tail(&options.out.join("slurm").join(format!("{id}.out")))
                }
            };
            Progress::Failed(if tail.is_empty() { why } else { format!("{why}: {tail}") })
        };
        let progress = match (state, record.slurm.as_ref()) {
            (RunState::Finished, _) => Progress::Finished,
            (_, Some(id)) => match tasks.get(id) {
                Some(TaskState::Pending) => Progress::Queued,
                Some(TaskState::Running) => Progress::Running,
                Some(TaskState::Ended(how)) => failed(format!("Slurm task {id} {how}")),
                None => failed(format!("Slurm task {id} ended")),
            },
            (_, None) if record.status == Status::Failed => {
                Progress::Failed(record.error.clone().unwrap_or_else(|| "failed".into()))
            }
            (RunState::Started, None) => Progress::Started,
            (RunState::New, None) => Progress::New,
        };
        RunProgress { dir: run.dir.clone(), slurm: record.slurm.clone(), progress }
    });
    Ok(progress.collect())
}

/// libtorch threads per run when `parallel` runs share this machine's cores.
fn threads_per_run(parallel: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    (cores / parallel).max(1)
}

/// `exe args` as a shell line (arguments with spaces or quotes single-quoted).
pub(crate) fn shell_line(exe: &Path, args: &[String]) -> String {
    std::iter::once(quote(&exe.to_string_lossy()))
        .chain(args.iter().map(|a| quote(a)))
        .collect::<Vec<_>>()
        .join(" ")
}

/// `word` as one shell word: as it is when plain, else single-quoted.
pub(crate) fn quote(word: &str) -> String {
    let plain = !word.is_empty()
        && word.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@".contains(c));
    if plain {
        word.to_owned()
    } else {
        format!("'{}'", word.replace('\'', r"'\''"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXPERIMENT: &str = r#"
        description = "test"
        seeds = [1, 2]
        set = ["eval_episodes=2"]

        [tasks."xarm/push"]
        dataset = "push"
        set = ["horizon=3"]

        [tasks."xarm/lift"]
        dataset = "lift"

        [[methods]]
        method = "fowm"

        [[methods]]
        method = "fowm"
        variant = "lambda-0"
        set = ["uncertainty_cost=0"]

        [[methods]]
        method = "tdmpc"

        [datasets.push]
        task = "xarm/push"
        collect = ["--policy", "scripted:noise=mixed", "--episodes", "10"]

        [datasets.lift]
        path = "data/lift"

        [budgets.paper]

        [budgets.cpu]
        set = ["offline_steps=100", "mlp_dim=64"]
        seeds = [7]
        obs = "state"
        methods.tdmpc = ["seed_steps=10"]
    "#;

    /// Options of a local sweep of `experiment`'s cpu budget into `out`, every task and seed.
    fn cpu_options(
        experiment: PathBuf,
        out: PathBuf,
        parallel: usize,
        action: SweepAction,
        exe: PathBuf,
    ) -> SweepOptions {
        SweepOptions {
            experiment,
            budget: "cpu".into(),
            out,
            executor: Executor::Local { parallel },
            action,
            exe,
            only_tasks: Vec::new(),
            only_seeds: Vec::new(),
        }
    }

    fn error_of(text: &str) -> String {
        format!("{:#}", Experiment::parse(text).unwrap_err())
    }

    #[test]
    fn experiments_parse_and_bad_fields_are_named() {
        let e = Experiment::parse(EXPERIMENT).unwrap();
        assert_eq!(e.methods[1].label(), "fowm-lambda-0");
        assert_eq!(e.budgets["cpu"].seeds, Some(vec![7]));
        let cases = [
            (EXPERIMENT.replace("description", "descripton"), "unknown field `descripton`"),
            (EXPERIMENT.replace("variant = ", "varient = "), "unknown field `varient`"),
            (EXPERIMENT.replace("method = \"tdmpc\"", "method = \"dreamer\""), "dreamer"),
            (
                EXPERIMENT.replace("dataset = \"lift\"", "dataset = \"lifts\""),
                "no dataset \"lifts\"",
            ),
            (EXPERIMENT.replace("dataset = \"lift\"", ""), "`dataset` is missing"),
            (EXPERIMENT.replace("seeds = [1, 2]", "seeds = [1, 1]"), "`seeds` lists a seed twice"),
            (EXPERIMENT.replace("seeds = [7]", "seeds = []"), "`budgets.cpu.seeds` is empty"),
            (EXPERIMENT.replace("task = \"xarm/push\"\n", ""), "datasets.push: `collect` needs"),
            (EXPERIMENT.replace("lambda-0", "../up"), "methods[1].variant"),
            (EXPERIMENT.replace("variant = \"lambda-0\"", ""), "fowm is listed twice"),
            (EXPERIMENT.replace("obs = \"state\"", "obs = \"depth\""), "depth"),
            (EXPERIMENT.replace("methods.tdmpc", "methods.tdmcp"), "\"tdmcp\" is not a method"),
        ];
        for (text, expected) in cases {
            let error = error_of(&text);
            assert!(error.contains(expected), "{expected:?} not in {error:?}");
        }
    }

    #[test]
    fn a_dataset_can_be_a_training_runs_kept_episodes() {
        // The paper's data: the online episodes of TD-MPC learning from scratch.
        let text = EXPERIMENT.replace(
            "collect = [\"--policy\", \"scripted:noise=mixed\", \"--episodes\", \"10\"]",
            "train = [\"--method\", \"tdmpc\", \"--set\", \"train_steps=500\"]",
        );
        let e = Experiment::parse(&text).unwrap();
        let out = tempfile::tempdir().unwrap();
        let c = plan(&e, "cpu", out.path()).unwrap().collections.remove(0);
        let (run, data) = (out.path().join("data/push-run"), out.path().join("data/push"));
        let expected = [
            "train",
            "--task",
            "xarm/push",
            "--out",
            &path_arg(&run),
            "--obs",
            "state",
            "--keep-episodes",
            &path_arg(&data),
            "--method",
            "tdmpc",
            "--set",
            "train_steps=500",
        ];
        assert_eq!(c.args, expected);
        assert_eq!(c.fresh, [data.clone(), run.clone()], "an unfinished run starts again");
        // A finished run with its dataset: nothing to run.
        std::fs::create_dir_all(&run).unwrap();
        std::fs::create_dir_all(&data).unwrap();
        std::fs::write(run.join("run.toml"), "").unwrap();
        std::fs::write(run.join(FINISHED_MARK), "").unwrap();
        std::fs::write(data.join(fowm_data::format::MANIFEST), "{}").unwrap();
        let c = plan(&e, "cpu", out.path()).unwrap().collections.remove(0);
        assert!(c.args.is_empty() && c.fresh.is_empty(), "{c:?}");
        let error = error_of(&text.replace("task = \"xarm/push\"\n", ""));
        assert!(error.contains("datasets.push: `train` needs `task`"), "{error}");
        let both = text.replace("train = [", "collect = [\"-x\"]\ntrain = [");
        assert!(error_of(&both).contains("give one of `path`"), "{}", error_of(&both));
    }

    #[test]
    fn a_task_runs_on_each_of_its_datasets_and_an_agents_data_follows_its_training() {
        let text = r#"
            description = "d4rl"
            seeds = [1]
            [tasks."d4rl/hopper"]
            datasets = ["medium", "medium-replay"]
            [[methods]]
            method = "fowm"
            [[methods]]
            method = "tdmpc"
            [datasets.medium-replay]
            task = "d4rl/hopper"
            train = ["--method", "tdmpc"]
            [datasets.medium]
            task = "d4rl/hopper"
            policy_of = "medium-replay"
            collect = ["--episodes", "5"]
            [budgets.cpu]
        "#;
        let e = Experiment::parse(text).unwrap();
        let out = Path::new("out");
        let p = plan(&e, "cpu", out).unwrap();
        let dirs: Vec<_> = p.runs.iter().map(|r| (r.dir.clone(), r.dataset.clone())).collect();
        let hopper = out.join("d4rl/hopper");
        assert_eq!(
            dirs,
            [
                (hopper.join("medium/fowm/seed-1"), Some(out.join("data/medium"))),
                (hopper.join("medium-replay/fowm/seed-1"), Some(out.join("data/medium-replay"))),
                (hopper.join("tdmpc/seed-1"), None),
            ],
            "offline methods run per dataset, TD-MPC from scratch once"
        );
        let names: Vec<&str> = p.collections.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["medium-replay", "medium"],
            "the trained agent's data comes after its run"
        );
        let medium = &p.collections[1].args;
        let policy = format!("checkpoint:{}", path_arg(&out.join("data/medium-replay-run")));
        assert!(medium.windows(2).any(|w| w[0] == "--policy" && w[1] == policy), "{medium:?}");
        let bad = text.replace("policy_of = \"medium-replay\"", "policy_of = \"medium\"");
        assert!(error_of(&bad)
            .contains("datasets.medium.policy_of: \"medium\" must be a `train` dataset"));
        let both = text.replace("datasets = [", "dataset = \"medium\"\ndatasets = [");
        assert!(
            error_of(&both).contains("give `dataset` or `datasets`, not both"),
            "{}",
            error_of(&both)
        );
        // A task learning from the agent's data alone still trains the agent first, also in a
        // part of the sweep; a dataset left from another agent is made again, not continued.
        let only_medium = text.replace("\"medium\", \"medium-replay\"", "\"medium\"");
        let tmp = tempfile::tempdir().unwrap();
        let e = Experiment::parse(&only_medium).unwrap();
        std::fs::create_dir_all(tmp.path().join("data/medium")).unwrap();
        std::fs::write(tmp.path().join("data/medium").join(fowm_data::format::MANIFEST), "{}")
            .unwrap();
        let p = select(plan(&e, "cpu", tmp.path()).unwrap(), &[], &[1]).unwrap();
        let names: Vec<&str> = p.collections.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["medium-replay", "medium"]);
        let medium = &p.collections[1];
        assert_eq!(medium.after.as_deref(), Some("medium-replay"));
        assert!(!medium.args.contains(&"--resume".to_owned()), "{:?}", medium.args);
        assert_eq!(medium.fresh, [tmp.path().join("data/medium")]);
        let unknown = text.replace("\"medium\", \"medium-replay\"", "\"medium\", \"expert\"");
        assert!(error_of(&unknown).contains("no dataset \"expert\""), "{}", error_of(&unknown));
    }

    #[test]
    fn the_matrix_is_tasks_by_methods_by_seeds() {
        let e = Experiment::parse(EXPERIMENT).unwrap();
        let out = Path::new("out");
        let plan = plan(&e, "paper", out).unwrap();
        assert_eq!(plan.runs.len(), 2 * 3 * 2);
        let dirs: Vec<String> = plan.runs.iter().map(|r| path_arg(&r.dir)).collect();
        assert_eq!(dirs[0], "out/xarm/lift/fowm/seed-1");
        assert!(dirs.contains(&"out/xarm/push/fowm-lambda-0/seed-2".to_owned()), "{dirs:?}");
        let push_variant = plan.runs.iter().find(|r| r.dir.ends_with("push/fowm-lambda-0/seed-2"));
        let run = push_variant.unwrap();
        assert_eq!(run.sets, ["eval_episodes=2", "horizon=3", "uncertainty_cost=0"]);
        assert_eq!(run.dataset.as_deref(), Some(Path::new("out/data/push")));
        assert_eq!(run.collection.as_deref(), Some("push"));
        // TD-MPC from scratch learns from no dataset; lift's dataset is a given folder.
        let tdmpc = plan.runs.iter().find(|r| r.method == Method::Tdmpc).unwrap();
        assert_eq!((tdmpc.dataset.as_ref(), tdmpc.collection.as_ref()), (None, None));
        let lift = &plan.runs[0];
        assert_eq!(
            (lift.dataset.as_deref(), lift.collection.as_ref()),
            (Some(Path::new("data/lift")), None)
        );
        assert_eq!(plan.collections.len(), 1);
        let c = &plan.collections[0];
        assert_eq!(
            c.args.join(" "),
            "collect --task xarm/push --out out/data/push --obs state --policy scripted:noise=mixed \
             --episodes 10"
        );
        // The cpu budget: its seeds, and its overrides first.
        let cpu = super::plan(&e, "cpu", out).unwrap();
        assert_eq!(cpu.runs.len(), 2 * 3);
        assert!(cpu
            .runs
            .iter()
            .all(|r| r.seed == 7 && r.sets[..2] == ["offline_steps=100", "mlp_dim=64"]));
        let tdmpc = cpu.runs.iter().find(|r| r.method == Method::Tdmpc).unwrap();
        assert_eq!(tdmpc.sets[2], "seed_steps=10", "the budget's sets for the method come next");
        assert!(cpu
            .runs
            .iter()
            .filter(|r| r.method != Method::Tdmpc)
            .all(|r| !r.sets.contains(&"seed_steps=10".to_owned())));
        let error = format!("{:#}", super::plan(&e, "gpu", out).unwrap_err());
        assert!(error.contains("no budget \"gpu\"") && error.contains("cpu, paper"), "{error}");
        let bad = EXPERIMENT.replace("horizon=3", "horizn=3");
        let error = format!(
            "{:#}",
            super::plan(&Experiment::parse(&bad).unwrap(), "cpu", out).unwrap_err()
        );
        assert!(
            error.contains("fowm on xarm/push (budget cpu)") && error.contains("horizn"),
            "{error}"
        );
    }

    #[test]
    fn the_shipped_experiments_plan_under_every_budget() {
        let three = ["cpu", "gpu", "paper"].as_slice();
        let files = [
            ("comparison", include_str!("../../experiments/comparison.toml"), 2 * 4 * 5, three),
            ("ablations", include_str!("../../experiments/ablations.toml"), 2 * 6 * 5, three),
            ("transfer", include_str!("../../experiments/transfer.toml"), 9 * 2 * 5, three),
            (
                "near_expert",
                include_str!("../../experiments/near_expert.toml"),
                6 * 4,
                &["cpu", "paper"],
            ),
            ("d4rl", include_str!("../../experiments/d4rl.toml"), 2 * 2 * 3 * 5, &["cpu", "paper"]),
            (
                "near_expert_offline",
                include_str!("../../experiments/near_expert_offline.toml"),
                2 * 4,
                &["cpu", "paper"],
            ),
        ];
        for (name, text, paper_runs, budgets) in files {
            let e = Experiment::parse(text).unwrap_or_else(|e| panic!("{name}: {e:#}"));
            assert_eq!(e.budgets.keys().collect::<Vec<_>>(), budgets, "{name}");
            for budget in e.budgets.keys() {
                let plan = plan(&e, budget, Path::new("out"))
                    .unwrap_or_else(|e| panic!("{name} --budget {budget}: {e:#}"));
                if budget == "paper" {
                    assert_eq!(plan.runs.len(), paper_runs, "{name}");
                }
            }
        }
    }

    #[test]
    fn finished_runs_are_skipped_and_started_ones_resumed() {
        let dir = tempfile::tempdir().unwrap();
        let e = Experiment::parse(EXPERIMENT).unwrap();
        let plan = plan(&e, "cpu", dir.path()).unwrap();
        let [new, started, finished] = [&plan.runs[0], &plan.runs[1], &plan.runs[2]];
        std::fs::create_dir_all(&started.dir).unwrap();
        std::fs::write(started.dir.join("run.toml"), "").unwrap();
        std::fs::create_dir_all(&finished.dir).unwrap();
        std::fs::write(finished.dir.join("run.toml"), "").unwrap();
        std::fs::write(finished.dir.join(FINISHED_MARK), "").unwrap();
        assert_eq!(
            [&new.dir, &started.dir, &finished.dir].map(|d| run_state(d)),
            [RunState::New, RunState::Started, RunState::Finished]
        );
        let args = new.train_args(RunState::New).unwrap().join(" ");
        assert!(args.starts_with("train --task xarm/lift --method fowm --out "), "{args}");
        assert!(
            args.contains("--seed 7 --obs state --dataset data/lift --set offline_steps=100"),
            "{args}"
        );
        let resume = started.train_args(RunState::Started).unwrap();
        assert_eq!(resume.last().map(String::as_str), Some("--resume"));
        assert!(!resume.contains(&"--set".to_owned()), "a resumed run keeps its config");
        assert_eq!(finished.train_args(RunState::Finished), None);
        // A collected dataset is continued with --resume once its folder holds one.
        let data = dir.path().join("data/push");
        std::fs::create_dir_all(&data).unwrap();
        std::fs::write(data.join(fowm_data::format::MANIFEST), "{}").unwrap();
        let again = super::plan(&e, "cpu", dir.path()).unwrap();
        assert_eq!(again.collections[0].args.last().map(String::as_str), Some("--resume"));
    }

    #[test]
    fn a_dry_run_prints_and_runs_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("e.toml");
        std::fs::write(&file, EXPERIMENT).unwrap();
        let out = dir.path().join("out");
        let options = cpu_options(
            file,
            out.clone(),
            2,
            SweepAction::DryRun,
            PathBuf::from("/nonexistent/fowm-agent"),
        );
        let summary = sweep(&options).unwrap();
        assert_eq!((summary.done, summary.failed, summary.pending), (0, 0, 6));
        assert!(!out.exists(), "a dry run writes nothing");
        // An OUT/sweep.toml that is not a sweep's is refused by name, and left as it is.
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("sweep.toml"), "runs = 3\n").unwrap();
        let error = format!("{:#}", sweep(&options).unwrap_err());
        assert!(error.contains("sweep.toml is not a sweep's"), "{error}");
        assert_eq!(std::fs::read_to_string(out.join("sweep.toml")).unwrap(), "runs = 3\n");
    }

    #[test]
    fn a_part_of_a_sweep_runs_only_its_tasks_and_seeds() {
        let experiment = Experiment::parse(EXPERIMENT).unwrap();
        let whole = plan(&experiment, "paper", Path::new("out")).unwrap();
        let tasks: BTreeSet<&String> = whole.runs.iter().map(|r| &r.task).collect();
        let first = (*tasks.iter().next().unwrap()).clone();
        let part = select(
            plan(&experiment, "paper", Path::new("out")).unwrap(),
            std::slice::from_ref(&first),
            &[2],
        )
        .unwrap();
        assert!(!part.runs.is_empty() && part.runs.len() < whole.runs.len());
        assert!(part.runs.iter().all(|r| r.task == first && r.seed == 2));
        let used: BTreeSet<&String> =
            part.runs.iter().filter_map(|r| r.collection.as_ref()).collect();
        assert!(part.collections.iter().all(|c| used.contains(&c.name)));
        let whole_again = plan(&experiment, "paper", Path::new("out")).unwrap();
        let error = select(whole_again, &["xarm/nope".into()], &[]).err().unwrap().to_string();
        assert!(error.contains("--task xarm/nope"), "{error}");
        let error = select(whole, &[], &[99]).err().unwrap().to_string();
        assert!(error.contains("--seed 99"), "{error}");
    }

    #[test]
    fn a_failing_run_is_recorded_and_the_others_go_on() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("e.toml");
        let text = EXPERIMENT.replace(
            r#"task = "xarm/push"
        collect = ["--policy", "scripted:noise=mixed", "--episodes", "10"]"#,
            r#"path = "data/push""#,
        );
        assert!(!text.contains("collect"), "no dataset to collect");
        std::fs::write(&file, text).unwrap();
        let out = dir.path().join("out");
        // `false` stands for a train that always fails, `true` for one that always succeeds.
        for (exe, status) in [("false", Status::Failed), ("true", Status::Done)] {
            let options = cpu_options(
                file.clone(),
                out.clone(),
                2,
                SweepAction::Run,
                PathBuf::from(format!("/bin/{exe}")),
            );
            let summary = sweep(&options).unwrap();
            assert!(summary.runs.iter().all(|r| r.status == status), "{:?}", summary.runs);
            let written: SweepSummary =
                toml::from_str(&std::fs::read_to_string(out.join("sweep.toml")).unwrap()).unwrap();
            assert_eq!(written.runs.len(), 6);
            assert_eq!(written.failed, if status == Status::Failed { 6 } else { 0 });
            let log = std::fs::read_to_string(summary.runs[0].dir.join(LOG)).unwrap();
            assert!(
                log.contains("fowm-agent sweep runs: ") && log.contains("train --task"),
                "{log}"
            );
        }
        // A part of the sweep keeps the other runs' records in sweep.toml.
        let task =
            plan(&Experiment::read(&file).unwrap(), "cpu", &out).unwrap().runs[0].task.clone();
        let part = SweepOptions {
            only_tasks: vec![task],
            ..cpu_options(
                file.clone(),
                out.clone(),
                1,
                SweepAction::Run,
                PathBuf::from("/bin/true"),
            )
        };
        let summary = sweep(&part).unwrap();
        assert!(summary.runs.len() == 6 && summary.done == 6, "{:?}", summary.runs);
        let status = status(&part).unwrap();
        assert!(
            status.len() < 6 && status.iter().all(|r| r.progress == Progress::New),
            "{status:?}"
        );
    }
}
