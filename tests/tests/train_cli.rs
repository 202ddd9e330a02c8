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
    let out = train(&["--set", "train_steps=25", "--log-format", "json", "--threads", "1"]);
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
        "threads = 1\n",
        "started = \"20",
    ] {
        assert!(provenance.contains(field), "{field} in {provenance}");
    }
    let commit = provenance.lines().find(|l| l.starts_with("commit = ")).unwrap();
    assert!(commit.len() == "commit = \"\"".len() + 40 || commit.contains("unknown"), "{commit}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("mlp_dim = 32") && config.contains("expectile = 0.9"), "{config}");

    let zero = train(&["--threads", "0"]);
    assert!(
        !zero.status.success() && text(&zero).contains("--threads <THREADS>"),
        "{}",
        text(&zero)
    );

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
    // Flags that would contradict the run are refused; it needs none of what run.toml holds.
    let out = run.to_str().unwrap();
    let refused: &[(&[&str], &str)] = &[
        (&["--set", "train_steps=60"], "--set and --config do not apply with --resume"),
        (&["--task", "xarm/push"], "has task xarm/reach, not xarm/push"),
        (&["--method", "iql"], "has method fowm, not iql"),
    ];
    for (extra, expected) in refused {
        let out = agent(&[&["train", "--out", out, "--resume"][..], extra].concat());
        assert!(!out.status.success(), "{extra:?} succeeded");
        assert!(text(&out).contains(expected), "{expected:?} not in {}", text(&out));
    }
    let resumed = agent(&["train", "--out", out, "--resume"]);
    assert!(resumed.status.success(), "{}", text(&resumed));
    // The closing line tells the whole run: before, end of offline, online at 25 and at 50.
    assert!(text(&resumed).contains("(4 evaluations;"), "{}", text(&resumed));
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
        (&["--dataset", nowhere.to_str().unwrap()], "no dataset at"),
        (&["--dataset", "/tmp"], "/tmp is not a fowm dataset (no manifest.json in it)"),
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
    // A dataset of another task: both observation specs in words, and the dataset's task.
    let other_task = agent(&[
        "train",
        "--task",
        "xarm/push",
        "--dataset",
        &data,
        "--out",
        run,
        "--set",
        "action_repeat=1",
    ]);
    let expected = "xarm/push observes state float32[35], the run state float32[14] (from its \
                    dataset, collected on xarm/reach)";
    assert!(text(&other_task).contains(expected), "{}", text(&other_task));
    assert!(!Path::new(run).exists(), "a refused run leaves no folder behind");
    // Nothing listens on port 1: said in plain words, without zenoh's source locations or logs.
    let unreachable = agent(&[
        "train",
        "--task",
        "xarm/reach",
        "--dataset",
        &data,
        "--out",
        run,
        "--connect",
        "tcp/127.0.0.1:1",
    ]);
    let said = text(&unreachable);
    assert!(!unreachable.status.success(), "{said}");
    assert!(said.contains("no fowm-server answered at tcp/127.0.0.1:1 (namespace fowm"), "{said}");
    assert!(!said.contains(".rs:") && !said.contains("zenoh::"), "{said}");
    let expected = "no checkpoint or run folder at";
    assert!(!missing.status.success() && text(&missing).contains(expected), "{}", text(&missing));
}

/// A TD-MPC run from scratch of `task` with `obs` observations at tiny sizes in DIR/NAME.
fn scratch_run(
    dir: &Path,
    name: &str,
    task: &str,
    obs: &str,
    extra: &[&str],
) -> std::process::Output {
    let run = dir.join(name);
    let args = [
        &["train", "--task", task, "--method", "tdmpc", "--obs", obs][..],
        &["--out", run.to_str().unwrap(), "--set", "seed_steps=25", "--set", "num_channels=4"],
        &["--set", "img_size=64", "--set", "eval_episodes=1", "--set", "eval_freq=1000"],
        TINY,
        extra,
    ]
    .concat();
    agent(&args)
}

/// The checkpoint's tensors by name (their raw bytes).
fn tensors(run: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    file.tensors().into_iter().map(|(name, view)| (name, view.data().to_vec())).collect()
}

#[test]
fn init_from_starts_a_run_from_another_runs_weights() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let source = scratch_run(dir, "reach", "xarm/reach", "all", &["--set", "train_steps=25"]);
    assert!(source.status.success(), "{}", text(&source));
    let reach = dir.join("reach");
    let models = |run: &Path| {
        let all = tensors(run);
        all.into_iter().filter(|(name, _)| name.starts_with("model.")).collect::<Vec<_>>()
    };

    // The same task, another seed, no steps: the checkpoint it writes is the source's model.
    let from = ["--init-from", reach.to_str().unwrap(), "--seed", "2", "--set", "train_steps=0"];
    let same = scratch_run(dir, "again", "xarm/reach", "all", &from);
    assert!(same.status.success(), "{}", text(&same));
    assert!(!models(&reach).is_empty());
    assert_eq!(models(&dir.join("again")), models(&reach), "started from the source's weights");
    let info = std::fs::read_to_string(dir.join("again/run.toml")).unwrap();
    for field in ["[init_from]", "task = \"xarm/reach\"", "method = \"tdmpc\"", "seed = 1"] {
        assert!(info.contains(field), "{field} in {info}");
    }
    assert!(info.contains("sha256 = \"") && info.contains("optimiser = false"), "{info}");
    let fresh_seed = scratch_run(dir, "fresh", "xarm/reach", "all", &from[2..]);
    assert!(fresh_seed.status.success(), "{}", text(&fresh_seed));
    assert_ne!(models(&dir.join("fresh")), models(&reach), "without --init-from: its own");

    // Another task whose observations and actions have the same shapes (pixels and the arm's
    // proprioception), from the checkpoint file itself, with the optimisers' state.
    let file = reach.join("checkpoint.safetensors");
    let from_file = ["--init-from", file.to_str().unwrap(), "--init-optimiser"];
    let push = scratch_run(dir, "push", "xarm/push", "all", &[&from_file[..], &from[2..]].concat());
    assert!(push.status.success(), "{}", text(&push));
    let push_tensors = tensors(&dir.join("push"));
    let optimiser = |t: &std::collections::BTreeMap<String, Vec<u8>>| {
        t.iter()
            .filter(|(n, _)| n.starts_with("optim."))
            .map(|(_, v)| v.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(optimiser(&push_tensors), optimiser(&tensors(&reach)), "the Adam moments too");
    let info = std::fs::read_to_string(dir.join("push/run.toml")).unwrap();
    assert!(info.contains("task = \"xarm/push\"") && info.contains("optimiser = true"), "{info}");

    // States of another size (reach 14, push 35): refused, naming the tensors; with
    // --init-partial the rest is kept and the refused ones named in run.toml.
    let state = scratch_run(dir, "reach-state", "xarm/reach", "state", &["--set", "train_steps=0"]);
    assert!(state.status.success(), "{}", text(&state));
    let reach_state = dir.join("reach-state");
    let from_state = ["--init-from", reach_state.to_str().unwrap()];
    let refused = scratch_run(dir, "push-state", "xarm/push", "state", &from_state);
    assert!(!refused.status.success(), "{}", text(&refused));
    for expected in ["--init-from", "do not fit", "model.", "there, ", " here)"] {
        assert!(text(&refused).contains(expected), "{expected:?} in {}", text(&refused));
    }
    let partial = [&from_state[..], &["--init-partial", "--set", "train_steps=0"]].concat();
    let kept = scratch_run(dir, "push-partial", "xarm/push", "state", &partial);
    assert!(kept.status.success(), "{}", text(&kept));
    let info = std::fs::read_to_string(dir.join("push-partial/run.toml")).unwrap();
    assert!(info.contains("fresh = [") && info.contains("there, "), "{info}");
    let (source, partial) = (tensors(&reach_state), tensors(&dir.join("push-partial")));
    let model: Vec<&String> = source.keys().filter(|n| n.starts_with("model.")).collect();
    let kept: Vec<&&String> = model.iter().filter(|n| partial[**n] == source[**n]).collect();
    // Only the encoder's first layer reads the state: every other tensor of the model is kept.
    assert_eq!(kept.len(), model.len() - 1, "kept {kept:?} of {model:?}");
    assert_eq!(info.matches("there, ").count(), 2, "the model's and the target's: {info}");

    // What cannot be started from, by name.
    let cases: &[(&[&str], &str)] = &[
        (&["--init-from", "/nonexistent/run"], "no checkpoint or run folder at /nonexistent/run"),
        (&["--init-from", dir.to_str().unwrap()], "is a folder without a checkpoint.safetensors"),
        (&["--init-optimiser"], "--init-from"),
        (&["--init-from", reach.to_str().unwrap(), "--resume"], "cannot be used with"),
    ];
    for (extra, expected) in cases {
        let out = scratch_run(dir, "bad", "xarm/reach", "all", extra);
        assert!(!out.status.success(), "{extra:?} succeeded");
        assert!(text(&out).contains(expected), "{extra:?}: {expected:?} not in {}", text(&out));
    }

    // eval takes a run folder as well as its checkpoint.
    let eval = agent(&["eval", "--checkpoint", reach.to_str().unwrap(), "--episodes", "1"]);
    assert!(eval.status.success(), "{}", text(&eval));
}
