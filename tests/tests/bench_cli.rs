//! `fowm-agent bench` as a user runs it: ours alone, next to the authors' code from their source
//! tree (`../shared/reference/fowm` beside the repository; skipped where it is absent), and
//! refusing a reference path that is not that tree; and scripts/authors_offline.py, their agent
//! trained on our data and evaluated in our env.

use fowm_tests::{agent, text};
use std::path::PathBuf;
use std::process::Command;

/// The repository's root (this crate's parent).
fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The authors' tree beside the repository, or None (with a note) where it or the .venv is absent.
fn authors_tree() -> Option<PathBuf> {
    let tree = root().join("../shared/reference/fowm");
    if !tree.join("src/algorithm/tdmpc.py").is_file() {
        eprintln!("skipped: no authors' tree at {}", tree.display());
        return None;
    }
    if !root().join(".venv/bin/python").exists() {
        eprintln!("skipped: no .venv/bin/python (scripts/setup makes it)");
        return None;
    }
    Some(tree)
}

/// The fields of the (first) table's row starting with `label`.
fn row_fields(out: &str, label: &str) -> Vec<String> {
    let row = out.lines().find(|l| l.starts_with(label));
    let row = row.unwrap_or_else(|| panic!("no {label:?} row in {out}"));
    row[label.len()..].split_whitespace().map(str::to_owned).collect()
}

/// The fields of the floor table's row starting with `label` (the last such row).
fn floor_fields(out: &str, label: &str) -> Vec<String> {
    let row = out.lines().rfind(|l| l.starts_with(label));
    let row = row.unwrap_or_else(|| panic!("no {label:?} row in {out}"));
    row[label.len()..].split_whitespace().map(str::to_owned).collect()
}

#[test]
fn bench_times_a_case_alone_against_its_target() {
    let out = agent(&["bench", "--case", "update_state", "--runs", "1", "--rounds", "2"]);
    assert!(out.status.success(), "{}", text(&out));
    // ours, no reference nor ratio, the target, whether it is met
    let fields = row_fields(&text(&out), "update, state only (35)");
    assert!(fields.len() == 5 && fields[1] == "-" && fields[3] == "40", "{fields:?}");
    assert!(["yes", "no"].contains(&fields[4].as_str()), "{fields:?}");
    assert!(!text(&out).contains("update, rgb"), "only the case asked for runs: {}", text(&out));
    // Without the authors' code to count them, the update's FLOPs (and floor) are unknown.
    assert!(text(&out).contains("floor: a 2048³ matmul runs at "), "{}", text(&out));
    let floor = floor_fields(&text(&out), "update, state only (35)");
    assert_eq!([&floor[0], &floor[1], &floor[4]], ["-", "-", "-"], "{floor:?}");
    let bad = agent(&["bench", "--case", "update_all"]);
    assert!(
        !bad.status.success()
            && text(&bad).contains("update_all")
            && text(&bad).contains("update_state"),
        "{}",
        text(&bad)
    );
    let both = agent(&["bench", "--case", "plan", "--run-estimate"]);
    assert!(!both.status.success() && text(&both).contains("--run-estimate"), "{}", text(&both));
}

#[test]
fn an_unknown_kernel_path_is_refused_by_name() {
    let out = Command::new(fowm_tests::workspace_binary("fowm-agent"))
        .args(["bench", "--case", "plan"])
        .env("FOWM_KERNELS", "avx9000")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let text = text(&out);
    assert!(text.contains("FOWM_KERNELS=\"avx9000\": expected \"portable\" or \"auto\""), "{text}");
}

#[test]
fn bench_refuses_a_reference_that_is_not_the_authors_tree() {
    let out = agent(&["bench", "--reference", "/nonexistent/fowm", "--case", "plan"]);
    assert!(!out.status.success(), "{}", text(&out));
    let message = text(&out);
    assert!(
        message.contains("--reference /nonexistent/fowm")
            && message.contains("src/algorithm/tdmpc.py")
            && !message.contains("ours ms"),
        "refused before timing anything, naming the path: {message}"
    );
}

#[test]
fn the_authors_code_runs_at_tiny_sizes() {
    let Some(tree) = authors_tree() else { return };
    let out = Command::new(root().join(".venv/bin/python"))
        .arg(root().join("scripts/bench_authors.py"))
        .arg("--reference")
        .arg(&tree)
        .args(["--sizes", "tiny", "--runs", "1", "--threads", "1", "--json"])
        .output()
        .expect("run scripts/bench_authors.py");
    assert!(out.status.success(), "{}", text(&out));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let figures: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"));
    for case in ["update_rgb", "update_state", "plan"] {
        let ms = figures[format!("{case}_ms")].as_f64();
        assert!(ms.is_some_and(|ms| ms > 0.0), "{case}: {figures}");
        let gflop = figures[format!("{case}_gflop")].as_f64();
        assert!(gflop.is_some_and(|g| g > 0.0), "{case}: {figures}");
    }
    assert_eq!(figures["threads"], 1, "{figures}");
}

#[test]
fn the_authors_agent_trains_on_our_data_and_plays_our_env() {
    let Some(tree) = authors_tree() else { return };
    let dir = tempfile::tempdir().unwrap();
    let data = fowm_tests::collect_reach(dir.path(), &[]);
    let table = dir.path().join("episodes.csv");
    let mut command = Command::new(root().join(".venv/bin/python"));
    command.arg(root().join("scripts/authors_offline.py")).arg("--reference").arg(&tree);
    command.arg("--dataset").arg(&data).arg("--csv").arg(&table);
    command.args(["--updates", "3", "--eval-at", "1", "--episodes", "2", "--threads", "1"]);
    for set in ["mlp_dim=16", "enc_dim=16", "latent_dim=8", "batch_size=8", "num_samples=16"] {
        command.args(["--set", set]);
    }
    command.args(["--set", "num_elites=4", "--set", "iterations=1"]);
    let out = command.output().expect("run scripts/authors_offline.py");
    assert!(out.status.success(), "{}", text(&out));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("6 episodes, 150 steps, the data's own success"), "{stdout}");
    for line in ["updates 1 (", "updates 3 ("] {
        assert_eq!(stdout.matches(line).count(), 2, "their plan and their pi at {line}: {stdout}");
    }
    // A row per episode, policy and evaluation, seeded as `fowm-agent eval` seeds them.
    let rows = std::fs::read_to_string(&table).unwrap();
    let mut lines = rows.lines();
    assert_eq!(
        lines.next(),
        Some("updates,policy,episode,seed,episode_reward,episode_success"),
        "{rows}"
    );
    let seeds: Vec<String> =
        lines.map(|l| l.split(',').take(4).collect::<Vec<_>>().join(",")).collect();
    let expected: Vec<String> = ["1", "3"]
        .iter()
        .flat_map(|u| ["plan", "pi"].map(move |p| (u, p)))
        .flat_map(|(u, p)| (0..2).map(move |i| format!("{u},{p},{i},{}", 1_000_000 + i)))
        .collect();
    assert_eq!(seeds, expected, "{rows}");
}

#[test]
fn bench_times_the_authors_code_just_before_ours() {
    let Some(tree) = authors_tree() else { return };
    let tree = tree.to_str().unwrap();
    let args =
        ["bench", "--reference", tree, "--case", "update_state", "--runs", "1", "--rounds", "2"];
    let out = agent(&args);
    assert!(out.status.success(), "{}", text(&out));
    // ours, the authors' median, the median ratio, the target, met, each round's ratio
    let fields = row_fields(&text(&out), "update, state only (35)");
    assert!(fields.len() == 8 && fields[2].ends_with('x') && fields[5] == "(rounds:", "{fields:?}");
    assert!(fields[1].parse::<f64>().is_ok_and(|ms| ms > 0.0), "{fields:?}");
    assert!(text(&out).contains("bench_authors.py"), "{}", text(&out));
    // The authors' update counts ~28 GFLOP (FlopCounterMode); its floor at the fp32 GEMM rate.
    let floor = floor_fields(&text(&out), "update, state only (35)");
    let gflop: f64 = floor[0].parse().unwrap();
    assert!((20.0..40.0).contains(&gflop), "{floor:?}");
    assert!(floor[1].parse::<f64>().is_ok_and(|ms| ms > 0.0) && floor[5] == "%", "{floor:?}");
}
