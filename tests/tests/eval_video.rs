//! Evaluation you can watch: `fowm-agent eval --video` writes a GIF per episode (the reset frame
//! and one per step), `--csv` and the run's eval_episodes.csv a row per episode beside the means
//! of eval.csv, `train --video-every` videos of its evaluations; bad video options are named
//! before any episode runs. What the planner saw (its diagnostics), π acting alone and the
//! distance to the scripted expert's actions come with the episodes.

use fowm_tests::{agent, collect_reach, text};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A short run in `dir`/run (20 offline updates; evaluations of 2 episodes at steps 0 and 20, each
/// with videos of 32 px); returns the run folder.
fn short_run(dir: &Path) -> PathBuf {
    let data = collect_reach(dir, &[]);
    let run = dir.join("run");
    let mut args = vec!["train", "--task", "xarm/reach", "--dataset", path(&data), "--out"];
    args.extend([path(&run), "--video-every", "20", "--video-size", "32"]);
    for set in [
        "mlp_dim=32",
        "batch_size=16",
        "num_samples=16",
        "num_elites=4",
        "iterations=1",
        "eval_episodes=2",
        "offline_steps=20",
        "eval_freq=20",
        "train_steps=0",
    ] {
        args.extend(["--set", set]);
    }
    let train = agent(&args);
    assert!(train.status.success(), "{}", text(&train));
    run
}

/// A CSV file's rows, each column by its header's name.
fn rows(file: &Path) -> Vec<HashMap<String, String>> {
    let mut reader = csv::Reader::from_path(file).unwrap();
    let header: Vec<String> = reader.headers().unwrap().iter().map(str::to_owned).collect();
    let records = reader.records().map(|r| r.unwrap());
    records.map(|r| header.iter().cloned().zip(r.iter().map(str::to_owned)).collect()).collect()
}

fn number(row: &HashMap<String, String>, column: &str) -> f64 {
    row[column].parse().unwrap_or_else(|_| panic!("{column} in {row:?}"))
}

/// A GIF's size and its frames (RGBA).
fn decode_gif(file: &Path) -> ((u16, u16), Vec<Vec<u8>>) {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options.read_info(std::fs::File::open(file).unwrap()).unwrap();
    let size = (decoder.width(), decoder.height());
    let mut frames = Vec::new();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!((frame.width, frame.height), size, "full frames in {}", file.display());
        frames.push(frame.buffer.to_vec());
    }
    (size, frames)
}

/// The files in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let mut names: Vec<String> =
        entries.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

/// The GIFs of an evaluation's episodes (eval_episodes.csv rows), each named by its episode,
/// seed and outcome.
fn gifs<'a>(episodes: impl IntoIterator<Item = &'a HashMap<String, String>>) -> Vec<String> {
    let name = |row: &HashMap<String, String>| {
        let outcome = if row["episode_success"] == "1" { "success" } else { "failure" };
        format!("episode-{:0>3}-seed-{}-{outcome}.gif", row["episode"], row["seed"])
    };
    episodes.into_iter().map(name).collect()
}

#[test]
fn eval_writes_a_video_and_a_row_per_episode() {
    let dir = tempfile::tempdir().unwrap();
    let run = short_run(dir.path());

    // The run: eval.csv keeps its means, eval_episodes.csv a row per episode beside them.
    let means = rows(&run.join("eval.csv"));
    let episodes = rows(&run.join("eval_episodes.csv"));
    assert_eq!(means.len(), 2, "evaluations at steps 0 and 20: {means:?}");
    assert_eq!(episodes.len(), 2 * means.len(), "{episodes:?}");
    let (mut first_seeds, mut videos_of_rounds) = (Vec::new(), Vec::new());
    for mean in &means {
        let of_it: Vec<_> = episodes
            .iter()
            .filter(|e| e["step"] == mean["step"] && e["phase"] == mean["phase"])
            .collect();
        let seeds: Vec<u64> = of_it.iter().map(|e| e["seed"].parse().unwrap()).collect();
        assert_eq!(seeds[1], seeds[0] + 1, "a round's episodes start from consecutive seeds");
        assert!(seeds[0] >= 1 << 62, "apart from training's seeds: {seeds:?}");
        first_seeds.push(seeds[0]);
        videos_of_rounds.push(gifs(of_it.iter().copied()));
        let returns: f64 = of_it.iter().map(|e| number(e, "episode_reward")).sum();
        assert!(
            (returns / 2.0 - number(mean, "episode_reward")).abs() < 1e-9,
            "{of_it:?} {mean:?}"
        );
        let successes: f64 = of_it.iter().map(|e| number(e, "episode_success")).sum();
        assert_eq!(successes / 2.0, number(mean, "episode_success"), "{of_it:?} {mean:?}");
    }
    assert_ne!(first_seeds[0], first_seeds[1], "each round starts from other states");
    for (step, videos) in ["step-00000", "step-00020"].iter().zip(&videos_of_rounds) {
        assert_eq!(&names(&run.join("videos").join(step)), videos, "train --video-every 20");
    }

    // `eval --video --csv --seed` on the run's checkpoint, from its last round's seeds.
    let last = first_seeds[1];
    let videos = dir.path().join("videos");
    let table = dir.path().join("episodes.csv");
    let checkpoint = run.join("checkpoint.safetensors");
    let out = agent(&[
        "eval",
        "--checkpoint",
        path(&checkpoint),
        "--episodes",
        "2",
        "--video",
        path(&videos),
        "--video-size",
        "48",
        "--csv",
        path(&table),
        "--seed",
        &last.to_string(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let evaluated = rows(&table);
    assert_eq!(names(&videos), gifs(&evaluated), "one GIF per episode, no temporary files left");
    assert_eq!(evaluated.len(), 2, "{evaluated:?}");
    for (i, row) in evaluated.iter().enumerate() {
        assert_eq!(
            (row["episode"].clone(), row["seed"].clone()),
            (i.to_string(), (last + i as u64).to_string())
        );
        assert!(["0", "1"].contains(&row["episode_success"].as_str()), "{row:?}");
        let length = number(row, "episode_length") as usize;
        assert!((1..=50).contains(&length), "{row:?}");
        let (size, frames) = decode_gif(&videos.join(&gifs(&evaluated)[i]));
        assert_eq!(size, (48, 48), "--video-size 48");
        assert_eq!(frames.len(), length + 1, "the reset frame and one per step");
        // Each frame is captioned (step, return, success) on a dark strip at its top.
        for frame in &frames {
            let strip = &frame[..4 * 48 * 10];
            assert!(frame[..3].iter().all(|&c| c <= 110), "the strip darkens the frame's top");
            assert!(strip.chunks(4).any(|p| p[..3].iter().all(|&c| c >= 150)), "caption text");
        }
        assert!(frames.iter().any(|f| f != &frames[0]), "the arm moves in episode {i}");
    }
    // The means printed are the episodes'; and the same model scores the same whenever it is
    // evaluated from the same seeds: these are the run's last evaluation's episodes (videos or
    // not).
    let mean = evaluated.iter().map(|r| number(r, "episode_reward")).sum::<f64>() / 2.0;
    assert!(
        text(&out).contains(&format!("mean episode reward {mean:.3} over 2 episodes")),
        "{}",
        text(&out)
    );
    for (row, logged) in evaluated.iter().zip(&episodes[2..]) {
        for column in ["seed", "episode_reward", "episode_success", "episode_length"] {
            assert_eq!(
                row[column], logged[column],
                "{column}: {row:?} against the run's {logged:?}"
            );
        }
    }
}

/// `eval --csv` of the run's checkpoint with `extra` arguments: its rows and its output.
fn evaluated(
    dir: &Path,
    run: &Path,
    name: &str,
    extra: &[&str],
) -> (Vec<HashMap<String, String>>, String) {
    let table = dir.join(name);
    let checkpoint = run.join("checkpoint.safetensors");
    let mut args = vec!["eval", "--checkpoint", path(&checkpoint), "--episodes", "2"];
    args.extend(["--csv", path(&table)]);
    args.extend(extra);
    let out = agent(&args);
    assert!(out.status.success(), "{}", text(&out));
    (rows(&table), text(&out))
}

#[test]
fn evaluations_say_what_the_planner_saw_and_pi_acts_alone_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let run = short_run(dir.path());
    const DIAGNOSTICS: [&str; 5] =
        ["pi_elite_share", "penalty", "abs_value", "predicted_return", "reward_error"];

    // The planner's diagnostics, in the run's episodes and in `eval`'s.
    let (planned, out) = evaluated(dir.path(), &run, "planned.csv", &["--expert-gap"]);
    for row in rows(&run.join("eval_episodes.csv")).iter().chain(&planned) {
        let share = number(row, "pi_elite_share");
        assert!((0.0..=1.0).contains(&share), "{row:?}");
        for column in ["penalty", "abs_value", "reward_error"] {
            assert!(number(row, column) >= 0.0, "{column}: {row:?}");
        }
        assert!(number(row, "predicted_return").is_finite(), "{row:?}");
    }
    for row in &planned {
        // reach's expert acts in every state: a distance of at most ‖2·1‖ over three axes.
        let gap = number(row, "expert_gap");
        assert!(gap > 0.0 && gap <= 2.0 * 3f64.sqrt(), "{row:?}");
    }
    assert!(out.contains("of the final elites from π"), "{out}");
    assert!(out.contains("mean distance to the scripted expert's action"), "{out}");

    // π's mean action alone: no planner, so no planner diagnostics; deterministic, so two
    // evaluations agree; and not what the planner does.
    let (alone, out) = evaluated(dir.path(), &run, "alone.csv", &["--policy", "pi"]);
    let (again, _) = evaluated(dir.path(), &run, "again.csv", &["--policy", "pi"]);
    for row in &alone {
        for column in DIAGNOSTICS.iter().chain(&["expert_gap"]) {
            assert_eq!(row[*column], "", "{column}: {row:?}");
        }
    }
    assert!(!out.contains("of the final elites from π"), "{out}");
    let returns = |rows: &[HashMap<String, String>]| -> Vec<String> {
        rows.iter().map(|r| r["episode_reward"].clone()).collect()
    };
    assert_eq!(returns(&alone), returns(&again), "π's mean action is deterministic");
    assert_ne!(returns(&alone), returns(&planned), "π alone is not the planner");

    // The planner set otherwise: a search near π (std 10⁻³, one iteration, no std floor to
    // widen it) acts about as π does; a setting of what was learnt is refused, naming it.
    let near = ["--set", "prior_std=0.001", "--set", "iterations=1", "--set", "min_std=0.001"];
    let (near_pi, _) = evaluated(dir.path(), &run, "near.csv", &near);
    for (a, b) in near_pi.iter().zip(&alone) {
        let (a, b) = (number(a, "episode_reward"), number(b, "episode_reward"));
        assert!((a - b).abs() < 0.05 * b.abs().max(1.0), "near π {a} against π {b}");
    }
    let checkpoint = run.join("checkpoint.safetensors");
    let args = ["eval", "--checkpoint", path(&checkpoint), "--set", "mlp_dim=64"];
    let refused = agent(&args);
    assert!(!refused.status.success(), "{}", text(&refused));
    assert!(
        text(&refused).contains("\"mlp_dim\" is not a setting of how a trained agent acts"),
        "{}",
        text(&refused)
    );
}

#[test]
fn bad_video_options_are_named_before_any_episode_runs() {
    let dir = tempfile::tempdir().unwrap();
    let run = short_run(dir.path());
    let checkpoint = run.join("checkpoint.safetensors");
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"").unwrap();
    // A folder files cannot be written in: read-only, or where that does not stop this user
    // (root), /proc/self.
    let read_only = dir.path().join("read-only");
    std::fs::create_dir(&read_only).unwrap();
    let mut permissions = std::fs::metadata(&read_only).unwrap().permissions();
    permissions.set_readonly(true);
    std::fs::set_permissions(&read_only, permissions).unwrap();
    let unwritable = match std::fs::write(read_only.join("probe"), b"") {
        Ok(()) => PathBuf::from("/proc/self"),
        Err(_) => read_only.clone(),
    };
    let videos = dir.path().join("videos");
    let nowhere = dir.path().join("none/episodes.csv");
    let cases: &[(&[&str], &str)] = &[
        (&["--video", path(&file)], "--video"),
        (&["--video", path(&file)], "not a folder"),
        (&["--video", path(&unwritable)], "cannot write files there"),
        (&["--video", path(&videos), "--video-size", "0"], "--video-size 0 must be in 1..=1024"),
        (&["--video-size", "64"], "--video <DIR>"),
        (&["--csv", path(&nowhere)], "--csv"),
    ];
    for (extra, expected) in cases {
        let args =
            [&["eval", "--checkpoint", path(&checkpoint), "--episodes", "2"][..], extra].concat();
        let out = agent(&args);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(text(&out).contains(expected), "{args:?}: {expected:?} not in {}", text(&out));
        assert!(!text(&out).contains("episodes ("), "{args:?} ran episodes: {}", text(&out));
    }
    let gifs_written = videos.is_dir() && names(&videos).iter().any(|n| n.ends_with(".gif"));
    assert!(!gifs_written, "no video of a refused evaluation");
    let train =
        agent(&["train", "--task", "xarm/reach", "--out", path(&run), "--video-every", "0"]);
    assert!(
        !train.status.success() && text(&train).contains("--video-every must be at least 1"),
        "{}",
        text(&train)
    );
}
