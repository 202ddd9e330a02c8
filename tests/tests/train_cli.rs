//! `fowm-agent train` and `eval` as a user runs them: on a real server's envs, resumed from a
//! checkpoint, and refusing bad input with messages that name it.

use fowm_tests::{agent, collect_reach, text, ServerProcess};
use std::path::Path;

const TINY: &[&str] = &[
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
    "eval_episodes=2",
    "--set",
    "offline_steps=20",
    "--set",
    "eval_freq=20",
];

fn collect(dir: &Path, extra: &[&str]) -> String {
    collect_reach(dir, extra).to_str().unwrap().to_owned()
}

fn lines(path: &Path) -> usize {
    std::fs::read_to_string(path).unwrap().lines().count()
}

#[test]
fn trains_on_remote_envs_evaluates_and_resumes() {
    let server = ServerProcess::start();
    let dir = tempfile::tempdir().unwrap();
    let data = collect(dir.path(), &[]);
    let run = dir.path().join("run");
    let remote = ["--connect", server.endpoint.as_str(), "--namespace", server.namespace.as_str()];
    let train = |extra: &[&str]| {
        let args = [
            &["train", "--task", "xarm/reach", "--dataset", &data, "--out", run.to_str().unwrap()]
                [..],
            TINY,
            &remote,
            extra,
        ]
        .concat();
        agent(&args)
    };
    let out = train(&["--set", "train_steps=25", "--log-format", "json"]);
    assert!(out.status.success(), "{}", text(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains('\r'), "no carriage returns off a terminal: {stderr}");
    for phase in ["offline 20/20 updates", "online 25/25 steps", "eval 2/2 episodes"] {
        let line = stderr.lines().find(|l| l.contains(phase));
        let line = line.unwrap_or_else(|| panic!("no {phase:?} progress line in {stderr}"));
        let parsed: serde_json::Value = serde_json::from_str(line).expect("a JSON log line");
        assert_eq!(parsed["level"], "INFO", "{line}");
    }
    assert!(
        text(&out).contains("before training") && text(&out).contains("after"),
        "{}",
        text(&out)
    );
    assert_eq!(
        lines(&run.join("eval.csv")),
        1 + 3,
        "header, before, end of offline, end of online"
    );
    let provenance = std::fs::read_to_string(run.join("provenance.toml")).unwrap();
    for field in [
        "version = \"0.1.0\"",
        "command = ",
        "fowm-agent train --task xarm/reach",
        "device = \"Cpu\"",
        "started = \"20",
    ] {
        assert!(provenance.contains(field), "{field} in {provenance}");
    }
    let commit = provenance.lines().find(|l| l.starts_with("commit = ")).unwrap();
    assert!(commit.len() == "commit = \"\"".len() + 40 || commit.contains("unknown"), "{commit}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("mlp_dim = 32") && config.contains("expectile = 0.9"), "{config}");

    // Without --resume an existing run is never overwritten.
    let again = train(&["--set", "train_steps=25"]);
    assert!(
        !again.status.success() && text(&again).contains("already holds a run: pass --resume"),
        "{}",
        text(&again)
    );

    // Resuming a finished run loads its checkpoint and stops at once; eval reads the checkpoint.
    let resumed = agent(
        &[
            &["train", "--task", "xarm/reach", "--out", run.to_str().unwrap(), "--resume"][..],
            &remote,
        ]
        .concat(),
    );
    assert!(resumed.status.success(), "{}", text(&resumed));
    let provenance = std::fs::read_to_string(run.join("provenance.toml")).unwrap();
    assert_eq!(
        provenance.matches("[[invocation]]").count(),
        2,
        "the first run and the resume: {provenance}"
    );
    let checkpoint = run.join("checkpoint.safetensors");
    let ab = agent(&[
        "compare-precision",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--states",
        "4",
        "--episodes",
        "1",
        "--updates",
        "2",
    ]);
    let ab_text = text(&ab);
    assert!(ab.status.success() && ab_text.contains("final elites shared"), "{ab_text}");
    assert!(ab_text.contains("after 2 updates") || ab_text.contains("no AMX-BF16"), "{ab_text}");
    assert!(ab_text.contains("float32 ") && ab_text.contains("bfloat16"), "{ab_text}");
    let eval = agent(&["eval", "--checkpoint", checkpoint.to_str().unwrap(), "--episodes", "2"]);
    assert!(
        eval.status.success() && text(&eval).contains("xarm/reach: success rate"),
        "{}",
        text(&eval)
    );
    std::fs::write(&checkpoint, b"garbage").unwrap();
    let broken = agent(&["eval", "--checkpoint", checkpoint.to_str().unwrap()]);
    assert!(
        !broken.status.success() && text(&broken).contains("cannot read checkpoint"),
        "{}",
        text(&broken)
    );
}

#[test]
fn resume_finishes_the_online_budget_it_was_given() {
    let dir = tempfile::tempdir().unwrap();
    let data = collect(dir.path(), &[]);
    let run = dir.path().join("run");
    let base = [
        &["train", "--task", "xarm/reach", "--dataset", &data, "--out", run.to_str().unwrap()][..],
        TINY,
    ]
    .concat();
    let out = agent(&[&base[..], &["--set", "train_steps=25"]].concat());
    assert!(out.status.success(), "{}", text(&out));
    // A longer budget on resume: edit the run's config as a user would.
    let config = run.join("config.toml");
    let text_config =
        std::fs::read_to_string(&config).unwrap().replace("train_steps = 25", "train_steps = 50");
    std::fs::write(&config, text_config).unwrap();
    let resumed =
        agent(&["train", "--task", "xarm/reach", "--out", run.to_str().unwrap(), "--resume"]);
    assert!(resumed.status.success(), "{}", text(&resumed));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let online: Vec<&str> = metrics.lines().filter(|l| l.contains(",online,")).collect();
    assert_eq!(online.len(), 2, "one more online episode after resuming: {metrics}");
    assert!(
        online[1].starts_with("70,100,online,"),
        "step 20 offline + 50 online, env step 100: {}",
        online[1]
    );
}

#[test]
fn bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let data = collect(dir.path(), &["--action-repeat", "1"]);
    let run = dir.path().join("run");
    let run = run.to_str().unwrap();
    let nowhere = dir.path().join("nowhere");
    let cases: &[(&[&str], &str)] = &[
        (&["--method", "sac", "--dataset", &data], "invalid value 'sac' for '--method <METHOD>'"),
        (
            &["--method", "sac", "--dataset", &data],
            "[possible values: fowm, tdmpc, tdmpc-offline, iql]",
        ),
        (&["--method", "fowm"], "--method fowm needs --dataset"),
        (&["--dataset", &data, "--set", "horizn=3"], "unknown config key \"horizn\""),
        (&["--dataset", &data, "--set", "discount=2"], "discount must be in [0, 1]"),
        (&["--dataset", &data], "collected with action repeat 1, the config has action_repeat = 2"),
        (&["--dataset", &data, "--device", "cuda"], "--device cuda: no CUDA device"),
        (&["--dataset", &data, "--device", "tpu"], "invalid value 'tpu' for '--device <DEVICE>'"),
        (&["--dataset", nowhere.to_str().unwrap()], "manifest.json"),
        (&["--dataset", &data, "--robot", "arm=left"], "unknown robot option \"arm\""),
        (&["--dataset", &data, "--robot", "controller"], "\"controller\" is not KEY=VALUE"),
        (&["--dataset", &data, "--envs", "0"], "--envs must be at least 1"),
    ];
    for (extra, expected) in cases {
        let args = [&["train", "--task", "xarm/reach", "--out", run][..], extra].concat();
        let out = agent(&args);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(text(&out).contains(expected), "{args:?}: {expected:?} not in {}", text(&out));
    }
    let missing = agent(&[
        "eval",
        "--checkpoint",
        dir.path().join("none/checkpoint.safetensors").to_str().unwrap(),
    ]);
    assert!(!missing.status.success() && text(&missing).contains("run.toml"), "{}", text(&missing));
}
