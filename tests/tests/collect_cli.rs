//! `fowm-agent collect` and `fowm-agent dataset` as a user runs them: over a real server, killed
//! with SIGKILL mid-collection and resumed, and with bad arguments.

use fowm_tests::{agent, eventually, text, workspace_binary, ServerProcess};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn remote_collection_writes_what_in_process_collection_writes() {
    let server = ServerProcess::start();
    let dir = tempfile::tempdir().unwrap();
    let (local, remote) = (dir.path().join("local"), dir.path().join("remote"));
    let common = [
        "collect",
        "--task",
        "xarm/push",
        "--policy",
        "scripted:noise=0.2",
        "--episodes",
        "4",
        "--seed",
        "9",
    ];
    let out = agent(&[&common[..], &["--out", local.to_str().unwrap()]].concat());
    assert!(out.status.success(), "{}", text(&out));
    let remote_args = [
        "--out",
        remote.to_str().unwrap(),
        "--envs",
        "2",
        "--connect",
        &server.endpoint,
        "--namespace",
        &server.namespace,
    ];
    let out = agent(&[&common[..], &remote_args].concat());
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("4 episodes, 100 steps"), "{}", text(&out));
    let chunk = "chunk-00000.safetensors";
    assert_eq!(
        std::fs::read(local.join(chunk)).unwrap(),
        std::fs::read(remote.join(chunk)).unwrap()
    );

    let out = agent(&["dataset", "check", remote.to_str().unwrap()]);
    assert!(
        out.status.success() && text(&out).contains("ok (4 episodes, 100 steps)"),
        "{}",
        text(&out)
    );
    let plot = dir.path().join("returns.png");
    let out = agent(&[
        "dataset",
        "stats",
        remote.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
        "--bins",
        "5",
    ]);
    assert!(out.status.success(), "{}", text(&out));
    for expected in
        ["episodes: 4", "steps: 100", "success rate: ", "episode return: mean", "return histogram:"]
    {
        assert!(text(&out).contains(expected), "{expected:?} missing from {}", text(&out));
    }
    assert_eq!(&std::fs::read(&plot).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
}

/// `fowm-data`, the torch-free binary: the same collection as `fowm-agent collect` (same bytes),
/// SVG histograms, plain progress lines when stderr is not a terminal, and no trained agents.
#[test]
fn fowm_data_collects_and_describes_datasets_without_libtorch() {
    let data_tool = |args: &[&str]| {
        Command::new(workspace_binary("fowm-data")).args(args).output().expect("run fowm-data")
    };
    let dir = tempfile::tempdir().unwrap();
    let (ours, agents) = (dir.path().join("ours"), dir.path().join("agents"));
    let common = ["collect", "--task", "xarm/reach", "--policy", "random", "--episodes", "3"];
    let out = data_tool(&[&common[..], &["--out", ours.to_str().unwrap()]].concat());
    assert!(out.status.success(), "{}", text(&out));
    assert!(!text(&out).contains('\r'), "plain lines when not on a terminal: {}", text(&out));
    assert!(text(&out).contains("collect 3/3 episodes"), "a final progress line: {}", text(&out));
    let out = agent(&[&common[..], &["--out", agents.to_str().unwrap()]].concat());
    assert!(out.status.success(), "{}", text(&out));
    let chunk = "chunk-00000.safetensors";
    assert_eq!(
        std::fs::read(ours.join(chunk)).unwrap(),
        std::fs::read(agents.join(chunk)).unwrap()
    );

    let svg = dir.path().join("returns.svg");
    let out =
        data_tool(&["dataset", "stats", ours.to_str().unwrap(), "--plot", svg.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    let drawn = std::fs::read_to_string(&svg).unwrap();
    assert!(drawn.starts_with("<svg") && drawn.contains("episode return"), "{drawn}");
    let out = data_tool(&["dataset", "check", ours.to_str().unwrap()]);
    assert!(out.status.success() && text(&out).contains("ok (3 episodes"), "{}", text(&out));

    let json = data_tool(&[
        "--log-format",
        "json",
        "collect",
        "--task",
        "xarm/reach",
        "--policy",
        "checkpoint:run/checkpoint.safetensors",
        "--episodes",
        "1",
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert!(
        !json.status.success() && text(&json).contains("use `fowm-agent collect`"),
        "{}",
        text(&json)
    );
    let bad_plot = data_tool(&["dataset", "stats", ours.to_str().unwrap(), "--plot", "r.jpg"]);
    assert!(!bad_plot.status.success() && text(&bad_plot).contains(".jpg"), "{}", text(&bad_plot));
}

#[test]
fn sigkill_mid_collection_keeps_every_finished_episode_and_resume_completes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("data");
    let args = [
        "collect",
        "--task",
        "xarm/reach",
        "--policy",
        "random",
        "--episodes",
        "400",
        "--out",
        out.to_str().unwrap(),
        "--envs",
        "2",
    ];
    let mut child = Command::new(workspace_binary("fowm-agent"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let progressed = eventually(Duration::from_secs(60), || {
        out.join("manifest.json").exists() && manifest(&out)["episodes"].as_u64().unwrap_or(0) >= 5
    });
    assert!(progressed, "collection made no progress");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let kept = manifest(&out)["episodes"].as_u64().unwrap();
    assert!((5..400).contains(&kept), "killed after {kept} episodes");
    let check = agent(&["dataset", "check", out.to_str().unwrap()]);
    assert!(check.status.success(), "{}", text(&check));

    // A different recipe cannot resume it; the same one completes it.
    let mut other = args.to_vec();
    other[4] = "scripted";
    let refused = agent(&[&other[..], &["--resume"]].concat());
    assert!(!refused.status.success());
    assert!(
        text(&refused).contains(
            "cannot resume: --policy is \"scripted\", the dataset was collected with \"random\""
        ),
        "{}",
        text(&refused)
    );
    let mut shorter = args.to_vec();
    shorter[6] = "12";
    let resumed = agent(&[&shorter[..], &["--resume"]].concat());
    assert!(resumed.status.success(), "{}", text(&resumed));
    // An episode the kill left written but not yet listed is kept too.
    let episodes = manifest(&out)["episodes"].as_u64().unwrap();
    assert!(
        [kept.max(12), (kept + 1).max(12)].contains(&episodes),
        "killed at {kept}, resumed to {episodes}"
    );
    let check = agent(&["dataset", "check", out.to_str().unwrap()]);
    assert!(check.status.success(), "{}", text(&check));
}

#[test]
fn bad_arguments_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    let cases: &[(&[&str], &str)] = &[
        (&["--policy", "greedy", "--episodes", "1"], "unknown policy \"greedy\""),
        (&["--policy", "scripted:noise=-1", "--episodes", "1"], "noise \"-1\" is not a number"),
        (&["--policy", "scripted:speed=2", "--episodes", "1"], "unknown option \"speed=2\""),
        (&["--policy", "random"], "--episodes"),
        (&["--policy", "random", "--episodes", "1", "--steps", "5"], "cannot be used with"),
        (
            &["--policy", "random", "--episodes", "1", "--image-size", "0", "--obs", "rgb"],
            "image_size",
        ),
        (
            &["--policy", "checkpoint:run/model.safetensors", "--episodes", "1"],
            "no checkpoint or run folder at run/model.safetensors",
        ),
        (&["--policy", "tdmpc-scratch", "--episodes", "1"], "--keep-episodes DIR"),
    ];
    for (extra, expected) in cases {
        let args =
            [&["collect", "--task", "xarm/reach", "--out", out.to_str().unwrap()][..], extra]
                .concat();
        let result = agent(&args);
        assert!(!result.status.success(), "{args:?} succeeded");
        assert!(
            text(&result).contains(expected),
            "{args:?}: {expected:?} not in {}",
            text(&result)
        );
    }
    let unknown = agent(&[
        "collect",
        "--task",
        "xarm/fly",
        "--policy",
        "random",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(text(&unknown).contains("unknown task \"xarm/fly\""), "{}", text(&unknown));
    for command in ["stats", "hash"] {
        let missing = agent(&["dataset", command, dir.path().join("nowhere").to_str().unwrap()]);
        assert!(
            !missing.status.success() && text(&missing).contains("no dataset at"),
            "{command}: {}",
            text(&missing)
        );
        let not_one = agent(&["dataset", command, dir.path().to_str().unwrap()]);
        assert!(
            text(&not_one).contains("is not a fowm dataset (no manifest.json in it)"),
            "{command}: {}",
            text(&not_one)
        );
    }
    // A dataset whose chunk is gone: the hash names the missing file.
    let broken = dir.path().join("broken");
    let args = ["collect", "--task", "xarm/reach", "--policy", "random", "--episodes", "1"];
    let made = agent(&[&args[..], &["--out", broken.to_str().unwrap()]].concat());
    assert!(made.status.success(), "{}", text(&made));
    std::fs::remove_file(broken.join("chunk-00000.safetensors")).unwrap();
    let hash = agent(&["dataset", "hash", broken.to_str().unwrap()]);
    assert!(
        !hash.status.success() && text(&hash).contains("chunk-00000.safetensors"),
        "{}",
        text(&hash)
    );
}

#[test]
fn trained_agents_collect_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = [
        "--set",
        "mlp_dim=32",
        "--set",
        "batch_size=16",
        "--set",
        "num_samples=16",
        "--set",
        "num_elites=4",
        "--set",
        "iterations=1",
        "--set",
        "eval_episodes=1",
        "--set",
        "eval_freq=1000",
    ];
    // tdmpc-scratch: TD-MPC trained from scratch, keeping its episodes as the dataset.
    let scratch = dir.path().join("scratch");
    let run = dir.path().join("tdmpc");
    let out = agent(
        &[
            &[
                "train",
                "--method",
                "tdmpc",
                "--task",
                "xarm/reach",
                "--out",
                run.to_str().unwrap(),
                "--keep-episodes",
                scratch.to_str().unwrap(),
                "--set",
                "train_steps=75",
            ][..],
            &tiny,
        ]
        .concat(),
    );
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(manifest(&scratch)["episodes"], 3);
    assert_eq!(manifest(&scratch)["source_policy"], "train:tdmpc");
    assert!(text(&out).contains("kept 3 episodes"), "{}", text(&out));
    assert!(run.join("checkpoint.safetensors").exists(), "the agent's run is kept");
    let check = agent(&["dataset", "check", scratch.to_str().unwrap()]);
    assert!(check.status.success(), "{}", text(&check));

    // checkpoint:PATH: that agent, acting as in training, in two parallel envs.
    let checkpoint = format!("checkpoint:{}", run.join("checkpoint.safetensors").display());
    let from_agent = dir.path().join("agent");
    let out = agent(&[
        "collect",
        "--task",
        "xarm/reach",
        "--policy",
        &checkpoint,
        "--episodes",
        "2",
        "--envs",
        "2",
        "--out",
        from_agent.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(manifest(&from_agent)["steps"], 50);
    let mismatch = agent(&[
        "collect",
        "--task",
        "xarm/reach",
        "--policy",
        &checkpoint,
        "--episodes",
        "1",
        "--obs",
        "all",
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert!(
        !mismatch.status.success() && text(&mismatch).contains("observes state at action repeat 2"),
        "{}",
        text(&mismatch)
    );
}
