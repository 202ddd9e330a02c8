//! `fowm-agent sweep` and `report` as a user runs them: a tiny experiment (2 methods × 2 seeds on
//! xarm/reach) run twice (the second time every run is skipped), one run resumed after its end
//! mark is removed, then the report's figures and table.

use fowm_tests::{agent, collect_reach, text};
use std::path::Path;

/// The experiment: tiny sizes (as train_cli's), one short online episode.
fn experiment(data: &Path) -> String {
    format!(
        r#"
seeds = [1, 2]

[tasks."xarm/reach"]
dataset = "reach"

[datasets.reach]
path = "{}"

[[methods]]
method = "fowm"

[[methods]]
method = "iql"

[budgets.tiny]
obs = "state"
set = [
    "mlp_dim=32", "batch_size=16", "num_samples=16", "num_elites=4", "iterations=1",
    "eval_episodes=2", "offline_steps=20", "eval_freq=20", "train_steps=25",
]
"#,
        data.display()
    )
}

/// The fields of the row starting with `label`.
fn row_fields(out: &str, label: &str) -> Vec<String> {
    let row = out.lines().find(|l| l.starts_with(label));
    let row = row.unwrap_or_else(|| panic!("no {label:?} row in {out}"));
    row[label.len()..].split_whitespace().map(str::to_owned).collect()
}

fn headers(log: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(log).unwrap();
    text.lines().filter(|l| l.starts_with("== ")).map(String::from).collect()
}

#[test]
fn a_sweep_runs_once_resumes_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let data = collect_reach(dir.path(), &[]);
    let file = dir.path().join("tiny.toml");
    std::fs::write(&file, experiment(&data)).unwrap();
    let out = dir.path().join("out");
    let sweep = |extra: &[&str]| {
        let args = [
            &["sweep", file.to_str().unwrap(), "--budget", "tiny", "--out", out.to_str().unwrap()]
                [..],
            extra,
        ]
        .concat();
        agent(&args)
    };
    let first = sweep(&["--parallel", "2"]);
    assert!(first.status.success(), "{}", text(&first));
    assert!(text(&first).contains("4 runs, 0 finished, 4 to run, 2 at a time"), "{}", text(&first));
    assert!(text(&first).contains("4 done, 0 failed, 0 pending"), "{}", text(&first));
    let summary = std::fs::read_to_string(out.join("sweep.toml")).unwrap();
    assert!(summary.contains("done = 4") && summary.contains("budget = \"tiny\""), "{summary}");
    let runs: Vec<_> = ["fowm", "iql"]
        .iter()
        .flat_map(|m| [1, 2].map(|s| out.join(format!("xarm/reach/{m}/seed-{s}"))))
        .collect();
    for run in &runs {
        assert!(
            run.join("curve.png").exists() && run.join("eval.csv").exists(),
            "{}",
            run.display()
        );
        assert_eq!(headers(&run.join("train.log")).len(), 1);
    }

    // Again: every run is finished, so nothing runs; a dry run prints that too.
    let second = sweep(&[]);
    assert!(second.status.success(), "{}", text(&second));
    assert!(text(&second).contains("4 runs, 4 finished, 0 to run"), "{}", text(&second));
    assert!(runs.iter().all(|run| headers(&run.join("train.log")).len() == 1), "no run again");
    let dry = sweep(&["--dry-run"]);
    assert_eq!(text(&dry).matches("# finished: ").count(), 4, "{}", text(&dry));
    // The estimate times each kind of run's parts here; nothing is left to run.
    let estimate = sweep(&["--dry-run", "--estimate"]);
    let said = text(&estimate);
    assert!(estimate.status.success(), "{said}");
    for label in ["xarm/reach fowm", "xarm/reach iql"] {
        let fields = row_fields(&said, label);
        assert_eq!(fields.len(), 8, "{label}: {fields:?}");
        assert_eq!(fields[0], "0", "no run of {label} left: {fields:?}");
        assert!(fields.iter().all(|f| f.parse::<f64>().is_ok_and(|v| v >= 0.0)), "{fields:?}");
    }
    assert!(said.contains("the 0 runs left: 0.0 h of runs"), "{said}");
    let alone = agent(&["sweep", file.to_str().unwrap(), "--budget", "tiny", "--estimate"]);
    assert!(!alone.status.success() && text(&alone).contains("--dry-run"), "{}", text(&alone));

    // A run without its end mark (as if interrupted) is resumed, the others skipped.
    std::fs::remove_file(runs[0].join("curve.png")).unwrap();
    let status = sweep(&["--status"]);
    let said = text(&status);
    assert!(said.contains("4 runs: 3 finished, 1 started"), "{said}");
    assert!(said.lines().any(|l| l.starts_with("started") && l.ends_with("fowm/seed-1")), "{said}");
    let dry = sweep(&["--dry-run"]);
    assert!(text(&dry).contains(" train --task xarm/reach --method fowm --out "), "{}", text(&dry));
    assert!(text(&dry).contains("seed-1 --resume"), "{}", text(&dry));
    let third = sweep(&[]);
    assert!(third.status.success(), "{}", text(&third));
    assert!(text(&third).contains("4 runs, 3 finished, 1 to run"), "{}", text(&third));
    let log = headers(&runs[0].join("train.log"));
    assert!(log.len() == 2 && log[1].ends_with("--resume"), "{log:?}");
    assert!(runs[0].join("curve.png").exists());

    // The report: a figure per metric (PNG and SVG) and the table's rows.
    let report_dir = dir.path().join("report");
    let report = agent(&["report", out.to_str().unwrap(), "--out", report_dir.to_str().unwrap()]);
    assert!(report.status.success(), "{}", text(&report));
    for ext in ["png", "svg"] {
        let path = report_dir.join(format!("xarm-reach.{ext}"));
        assert!(std::fs::metadata(&path).unwrap().len() > 1000, "{}", path.display());
    }
    let md = std::fs::read_to_string(report_dir.join("report.md")).unwrap();
    for expected in [
        "## xarm/reach",
        "### success rate (%)",
        "### episode return",
        "| fowm | 2 | 50 |",
        "| iql | 2 | 50 |",
        "— (2 < 4 seeds)",
        "No IQM figure",
    ] {
        assert!(md.contains(expected), "{expected:?} in {md}");
    }
    let bad = agent(&["report", dir.path().join("nowhere").to_str().unwrap(), "--out", "x"]);
    assert!(!bad.status.success() && text(&bad).contains("is not a folder"), "{}", text(&bad));
}

#[test]
fn bad_experiment_files_are_refused_by_field() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, experiment(Path::new("data")).replace("seeds", "seed")).unwrap();
    let out = agent(&["sweep", file.to_str().unwrap(), "--budget", "tiny", "--dry-run"]);
    assert!(!out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("unknown field `seed`") && text(&out).contains("bad.toml"),
        "{}",
        text(&out)
    );
    std::fs::write(&file, experiment(Path::new("data"))).unwrap();
    let out = agent(&["sweep", file.to_str().unwrap(), "--budget", "cpu", "--dry-run"]);
    assert!(
        text(&out).contains("no budget \"cpu\" in the experiment (it has tiny)"),
        "{}",
        text(&out)
    );
}

#[test]
fn a_sweep_checks_the_collected_dataset_against_its_pinned_hash() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pinned.toml");
    let out = dir.path().join("out");
    let experiment = |sha256: &str| {
        format!(
            r#"
seeds = [1]

[tasks."xarm/reach"]
dataset = "reach"

[datasets.reach]
task = "xarm/reach"
collect = ["--policy", "scripted:noise=0.1", "--episodes", "2"]
sha256 = "{sha256}"

[[methods]]
method = "iql"

[budgets.tiny]
obs = "state"
set = ["mlp_dim=32", "batch_size=16", "eval_episodes=1", "offline_steps=5", "eval_freq=5", "train_steps=0"]
"#
        )
    };
    let sweep = || {
        let args =
            ["sweep", file.to_str().unwrap(), "--budget", "tiny", "--out", out.to_str().unwrap()];
        agent(&args)
    };
    std::fs::write(&file, experiment("0000")).unwrap();
    let wrong = sweep();
    let said = text(&wrong);
    assert!(!wrong.status.success(), "{said}");
    assert!(said.contains("the experiment file pins 0000"), "{said}");
    let hash = said
        .lines()
        .find_map(|l| l.strip_prefix("dataset reach: sha256 "))
        .unwrap_or_else(|| panic!("the sweep prints the hash: {said}"))
        .to_owned();
    assert_eq!(hash.len(), 64, "{hash}");
    let listed = agent(&["dataset", "hash", out.join("data/reach").to_str().unwrap()]);
    assert!(text(&listed).starts_with(&hash), "fowm-agent dataset hash agrees: {}", text(&listed));
    std::fs::write(&file, experiment(&hash)).unwrap();
    let pinned = sweep();
    assert!(pinned.status.success(), "{}", text(&pinned));
    assert!(out.join("xarm/reach/iql/seed-1/eval.csv").is_file());
}

#[test]
fn executor_flags_are_refused_by_name_off_their_executor() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tiny.toml");
    std::fs::write(&file, experiment(&dir.path().join("data"))).unwrap();
    let sweep = |extra: &[&str]| {
        let args = [&["sweep", file.to_str().unwrap(), "--budget", "tiny"][..], extra].concat();
        agent(&args)
    };
    for (args, expected) in [
        (&["--partition", "gpu"][..], "--partition is for --executor slurm"),
        (&["--cpus-per-run", "2"], "--cpus-per-run is for --executor slurm"),
        (&["--executor", "slurm", "--parallel", "2"], "--parallel is for the local executor"),
        (&["--executor", "slurm", "--cpus-per-run", "0"], "--cpus-per-run must be at least 1"),
        (&["--executor", "slurm", "--time", "1;reboot"], "--time \"1;reboot\": letters, digits"),
        (&["--executor", "pbs"], "invalid value 'pbs' for '--executor"),
    ] {
        let out = sweep(args);
        assert!(!out.status.success() && text(&out).contains(expected), "{args:?}: {}", text(&out));
    }
    // Without Slurm's commands on PATH, the submission says so (and writes no sweep.toml).
    let out = dir.path().join("out");
    let empty = dir.path().join("no-commands");
    std::fs::create_dir_all(&empty).unwrap();
    let submitted = std::process::Command::new(fowm_tests::workspace_binary("fowm-agent"))
        .args(["sweep", file.to_str().unwrap(), "--budget", "tiny", "--executor", "slurm"])
        .args(["--out", out.to_str().unwrap()])
        .env("PATH", &empty)
        .output()
        .unwrap();
    assert!(!submitted.status.success(), "{}", text(&submitted));
    assert!(text(&submitted).contains("needs Slurm's commands on PATH"), "{}", text(&submitted));
    assert!(!out.join("sweep.toml").exists());
}
