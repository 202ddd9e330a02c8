//! The dataset format end to end in-process: write, read back, chunking, deterministic parallel
//! collection, and every kind of damage reported by `check` (never a panic).

use fowm_data::collect::{collect, CollectPlan, Target};
use fowm_data::source::EnvSource;
use fowm_data::{
    check::check, format, stats::Stats, Dataset, DatasetWriter, Episode, Manifest, ObsSlice,
};
use fowm_envs::{DType, EnvOptions, ObsMode};
use safetensors::{Dtype, SafeTensors};
use std::path::Path;

fn plan(task: &str, policy: &str, episodes: usize, envs: usize, obs: ObsMode) -> CollectPlan {
    CollectPlan {
        task: task.into(),
        options: EnvOptions { obs, action_repeat: 2, ..Default::default() },
        policy: policy.into(),
        seed: 5,
        target: Target::Episodes(episodes),
        envs,
        source: EnvSource::InProcess,
        command: "test".into(),
    }
}

fn collected(dir: &Path, plan: &CollectPlan) -> Manifest {
    collect(plan, dir, false, None, |_| {}).unwrap()
}

#[test]
fn collected_data_reads_back_as_the_env_produced_it() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = collected(dir.path(), &plan("xarm/reach", "scripted", 3, 1, ObsMode::All));
    assert_eq!((manifest.episodes, manifest.steps, manifest.successes), (3, 75, 3));
    let dataset = Dataset::open(dir.path()).unwrap();
    assert_eq!(dataset.manifest, manifest);
    assert_eq!(
        manifest.observations["rgb"],
        format::FieldSpec { dtype: DType::Uint8, shape: vec![3, 84, 84] }
    );
    assert_eq!(manifest.observations["state"].shape, vec![4]);

    // Replay episode 1 by hand: the same seed and actions give the same observations and rewards.
    let episode = dataset.episodes().nth(1).unwrap();
    assert_eq!(episode.len(), 25);
    let mut env = fowm_envs::make_with(
        "xarm/reach",
        &EnvOptions { obs: ObsMode::All, action_repeat: 2, ..Default::default() },
    )
    .unwrap();
    let first = env.reset(Some(fowm_data::collect::episode_seed(5, 1))).unwrap().obs;
    let ObsSlice::U8(rgb) = episode.obs("rgb", DType::Uint8) else { panic!("rgb is uint8") };
    let ObsSlice::F32(state) = episode.obs("state", DType::Float32) else {
        panic!("state is float32")
    };
    assert_eq!(rgb.len(), 26 * 3 * 84 * 84);
    assert_eq!(&rgb[..3 * 84 * 84], first.get("rgb").unwrap().as_u8().unwrap());
    let actions = episode.actions();
    let rewards = episode.rewards();
    for t in 0..25 {
        let step = env.step(&actions[3 * t..3 * t + 3]).unwrap();
        assert_eq!(
            &state[4 * (t + 1)..4 * (t + 2)],
            step.obs.get("state").unwrap().as_f32().unwrap(),
            "step {t}"
        );
        assert_eq!(rewards[t], step.reward as f32);
        assert_eq!(episode.truncated()[t], step.truncated as u8);
    }
    assert_eq!(episode.succeeded(), Some(true));
    assert!(check(dir.path()).is_empty());
}

/// The state observations of `seed`'s reset of a push env as evaluations make it.
fn push_start(seed: u64) -> Vec<f32> {
    let options = EnvOptions { obs: ObsMode::State, action_repeat: 2, ..Default::default() };
    let mut env = fowm_envs::make_with("xarm/push", &options).unwrap();
    env.reset(Some(seed)).unwrap().obs.get("state").unwrap().to_f32_vec()
}

#[test]
fn push_data_pairs_each_action_with_the_state_the_expert_chose_it_in() {
    // The plain expert (no noise) at action repeat 2, as the near-expert data is collected.
    let dir = tempfile::tempdir().unwrap();
    let plan = plan("xarm/push", "scripted", 3, 1, ObsMode::State);
    let manifest = collected(dir.path(), &plan);
    assert_eq!(manifest.action_repeat, 2);
    let dataset = Dataset::open(dir.path()).unwrap();
    let mut env = fowm_envs::make_with("xarm/push", &plan.options).unwrap();
    for (i, episode) in dataset.episodes().enumerate() {
        let ObsSlice::F32(state) = episode.obs("state", DType::Float32) else { panic!("f32") };
        let (actions, rewards) = (episode.actions(), episode.rewards());
        let success = episode.success().expect("push records success");
        let mut obs = env.reset(Some(fowm_data::collect::episode_seed(5, i))).unwrap().obs;
        for t in 0..episode.len() {
            // What the agent will see at step t is the state the expert acted in.
            assert_eq!(&state[35 * t..35 * (t + 1)], obs.get("state").unwrap().as_f32().unwrap());
            let expert = env.expert_action().unwrap();
            assert_eq!(&actions[3 * t..3 * (t + 1)], expert.as_slice(), "episode {i} step {t}");
            let step = env.step(&expert).unwrap();
            assert_eq!(rewards[t], step.reward as f32, "episode {i} step {t}");
            let succeeded =
                matches!(step.info.get("is_success"), Some(fowm_envs::InfoValue::Bool(true)));
            assert_eq!(success[t], succeeded as u8, "episode {i} step {t}");
            obs = step.obs;
        }
    }
}

#[test]
fn evaluation_resets_draw_from_the_collections_start_distribution() {
    // Collection seeds episode i with seed + i, evaluation with 1 000 000 + i: the same reset
    // of the same env, so the same start distribution. Compare 64 of each: every start inside the
    // documented ranges, and the means of object, goal and gripper positions within 3 standard
    // errors of each other (U(±h) has sd h/√3).
    let collection: Vec<Vec<f32>> =
        (0..64).map(|i| push_start(fowm_data::collect::episode_seed(0, i))).collect();
    let evaluation: Vec<Vec<f32>> = (0..64).map(|i| push_start(1_000_000 + i as u64)).collect();
    // State layout: eef − c at 0, goal − c at 6, object − c at 9 (docs/tasks.md); c = (1.655,
    // 0.3, 0.63625).
    let c = [1.655, 0.3, 0.63625];
    let ranges = [
        ("eef x", 0, 1.280, 0.05 + 0.01),
        ("eef y", 1, 0.295, 0.05 + 0.01),
        ("goal x", 6, 1.600, 0.1),
        ("goal y", 7, 0.200, 0.1),
        ("object x", 9, 1.405, 0.08),
        ("object y", 10, 0.300, 0.08),
    ];
    for (name, index, centre, half) in ranges {
        let world = |starts: &[Vec<f32>]| -> Vec<f64> {
            starts.iter().map(|s| s[index] as f64 + c[index % 3]).collect()
        };
        let (a, b) = (world(&collection), world(&evaluation));
        for x in a.iter().chain(&b) {
            assert!((x - centre).abs() <= half + 1e-3, "{name} {x} outside {centre} ± {half}");
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let standard_error = (half / 3f64.sqrt()) * (2.0 / 64.0f64).sqrt();
        let gap = (mean(&a) - mean(&b)).abs();
        assert!(gap < 3.0 * standard_error, "{name}: means {} and {} differ", mean(&a), mean(&b));
    }
}

#[test]
fn parallel_collection_writes_the_same_bytes_as_one_env() {
    let one = tempfile::tempdir().unwrap();
    let three = tempfile::tempdir().unwrap();
    collected(one.path(), &plan("xarm/push", "scripted:noise=0.3", 7, 1, ObsMode::State));
    collected(three.path(), &plan("xarm/push", "scripted:noise=0.3", 7, 3, ObsMode::State));
    let chunk = format::chunk_file(0);
    assert_eq!(
        std::fs::read(one.path().join(&chunk)).unwrap(),
        std::fs::read(three.path().join(&chunk)).unwrap()
    );
}

#[test]
fn steps_targets_keep_whole_episodes_and_random_actions_stay_in_bounds() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = plan("xarm/lift", "random", 0, 2, ObsMode::State);
    p.target = Target::Steps(60);
    let manifest = collected(dir.path(), &p);
    assert_eq!((manifest.episodes, manifest.steps), (3, 75));
    assert!(check(dir.path()).is_empty(), "{:?}", check(dir.path()));
    let dataset = Dataset::open(dir.path()).unwrap();
    assert!(dataset.episodes().all(|e| e.actions().iter().all(|a| (-1.0..=1.0).contains(a))));
}

/// A synthetic episode of `steps` steps with a 2-float state and 2-float actions.
fn synthetic(steps: usize, reward: f32, success: bool) -> Episode {
    let mut observations = std::collections::BTreeMap::new();
    observations.insert(
        "state".to_owned(),
        fowm_data::Column::F32((0..2 * (steps + 1)).map(|i| i as f32).collect()),
    );
    let mut truncated = vec![0; steps];
    truncated[steps - 1] = 1;
    let mut flags = vec![0; steps];
    flags[steps - 1] = success as u8;
    Episode {
        observations,
        actions: vec![0.5; 2 * steps],
        rewards: vec![reward; steps],
        terminated: vec![0; steps],
        truncated,
        success: flags,
    }
}

fn synthetic_manifest() -> Manifest {
    let observations =
        [("state".to_owned(), format::FieldSpec { dtype: DType::Float32, shape: vec![2] })].into();
    Manifest::new(
        "test/synthetic",
        &EnvOptions::default(),
        observations,
        vec![-1.0; 2],
        vec![1.0; 2],
        "synthetic",
        "test",
        0,
    )
}

#[test]
fn chunks_close_and_resume_appends_a_new_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let mut writer = DatasetWriter::create(dir.path(), synthetic_manifest()).unwrap();
    for i in 0..105 {
        writer.append(synthetic(1 + i % 4, i as f32, i % 2 == 0)).unwrap();
    }
    drop(writer);
    let mut writer = DatasetWriter::resume(dir.path()).unwrap();
    writer.append(synthetic(3, -1.0, true)).unwrap();
    let manifest = writer.manifest().clone();
    let files: Vec<&str> = manifest.chunks.iter().map(|c| c.file.as_str()).collect();
    assert_eq!(
        files,
        ["chunk-00000.safetensors", "chunk-00001.safetensors", "chunk-00002.safetensors"]
    );
    assert_eq!(manifest.chunks.iter().map(|c| c.episodes).collect::<Vec<_>>(), [100, 5, 1]);
    assert_eq!(manifest.episodes, 106);
    assert_eq!(manifest.successes, 54);
    let dataset = Dataset::open(dir.path()).unwrap();
    let stats = Stats::of(&dataset);
    assert_eq!(stats.episodes, 106);
    assert_eq!(stats.returns[7], 7.0 * 4.0);
    assert_eq!(stats.success_rate(), Some(54.0 / 106.0));
    let last = dataset.episodes().last().unwrap();
    let ObsSlice::F32(state) = last.obs("state", DType::Float32) else { panic!() };
    assert_eq!(state.to_vec(), (0..8).map(|i| i as f32).collect::<Vec<_>>());
    assert!(check(dir.path()).is_empty());
    // A dataset is never overwritten by a new collection.
    let err = DatasetWriter::create(dir.path(), synthetic_manifest()).err().unwrap().to_string();
    assert!(err.contains("already holds a dataset"), "{err}");
}

#[test]
fn an_episode_a_crash_left_unlisted_is_ignored_by_readers_and_adopted_by_resume() {
    // 3: the crash came while the open chunk was rewritten; 100: while a new chunk was started.
    for listed in [3, 100] {
        let dir = tempfile::tempdir().unwrap();
        let manifest_path = dir.path().join("manifest.json");
        let mut writer = DatasetWriter::create(dir.path(), synthetic_manifest()).unwrap();
        for i in 0..listed {
            writer.append(synthetic(2, i as f32, true)).unwrap();
        }
        let before = std::fs::read(&manifest_path).unwrap();
        writer.append(synthetic(4, 9.0, false)).unwrap();
        drop(writer);
        std::fs::write(&manifest_path, &before).unwrap(); // the manifest's rename never happened
        assert!(check(dir.path()).is_empty(), "{listed}: {:?}", check(dir.path()));
        let dataset = Dataset::open(dir.path()).unwrap();
        assert_eq!((dataset.len(), Stats::of(&dataset).episodes), (listed, listed));
        drop(dataset);

        let mut writer = DatasetWriter::resume(dir.path()).unwrap();
        assert_eq!(
            (writer.manifest().episodes, writer.manifest().steps),
            (listed + 1, 2 * listed + 4),
            "{listed}"
        );
        writer.append(synthetic(3, 1.0, true)).unwrap();
        let manifest = writer.manifest().clone();
        assert_eq!((manifest.episodes, manifest.successes), (listed + 2, listed + 1));
        assert_eq!(Manifest::read(dir.path()).unwrap(), manifest);
        assert!(check(dir.path()).is_empty(), "{listed}: {:?}", check(dir.path()));
        let dataset = Dataset::open(dir.path()).unwrap();
        let returns: Vec<f64> =
            dataset.episodes().skip(listed).map(|e| e.episode_return()).collect();
        assert_eq!(returns, [36.0, 3.0]);
    }

    // A next chunk file that is not a chunk of this dataset stops the resume with its name.
    let dir = tempfile::tempdir().unwrap();
    DatasetWriter::create(dir.path(), synthetic_manifest())
        .unwrap()
        .append(synthetic(2, 0.0, true))
        .unwrap();
    std::fs::write(dir.path().join("chunk-00001.safetensors"), b"stray").unwrap();
    let err = format!("{:#}", DatasetWriter::resume(dir.path()).err().unwrap());
    assert!(err.contains("chunk-00001.safetensors is not a valid safetensors file"), "{err}");
}

/// Rewrites tensor `name` of `file` with `edit` applied to its bytes (keeping dtype and shape).
fn rewrite_tensor(file: &Path, name: &str, edit: impl Fn(&mut Vec<u8>)) {
    let bytes = std::fs::read(file).unwrap();
    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, v)| (n.to_owned(), v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    for t in &mut owned {
        if t.0 == name {
            edit(&mut t.3);
        }
    }
    let views: Vec<_> = owned
        .iter()
        .map(|(n, d, s, b)| {
            (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap())
        })
        .collect();
    std::fs::write(file, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn damaged(edit: impl Fn(&Path)) -> (tempfile::TempDir, Vec<String>) {
    let dir = tempfile::tempdir().unwrap();
    let mut writer = DatasetWriter::create(dir.path(), synthetic_manifest()).unwrap();
    for i in 0..4 {
        writer.append(synthetic(5, i as f32, true)).unwrap();
    }
    edit(dir.path());
    let problems = check(dir.path()).iter().map(|p| p.to_string()).collect();
    (dir, problems)
}

#[test]
fn check_names_every_problem_with_file_and_index() {
    let chunk = |d: &Path| d.join("chunk-00000.safetensors");
    let set_f32 = |bytes: &mut Vec<u8>, index: usize, value: f32| {
        bytes[4 * index..4 * index + 4].copy_from_slice(&value.to_le_bytes())
    };

    let (dir, problems) =
        damaged(|d| rewrite_tensor(&chunk(d), "obs.state", |b| set_f32(b, 13, f32::NAN)));
    assert_eq!(
        problems,
        ["chunk-00000.safetensors obs.state[6]: not a finite number (NaN or infinite)"]
    );
    let err = Dataset::open(dir.path()).err();
    assert!(err.is_none(), "NaN is a content problem: the dataset still opens");

    let (_, problems) = damaged(|d| rewrite_tensor(&chunk(d), "action", |b| set_f32(b, 9, 3.0)));
    assert_eq!(problems.len(), 1);
    assert!(
        problems[0].starts_with("chunk-00000.safetensors action[4]: outside the action bounds"),
        "{problems:?}"
    );

    let (_, problems) = damaged(|d| rewrite_tensor(&chunk(d), "truncated", |b| b[2] = 1));
    assert_eq!(problems, ["chunk-00000.safetensors terminated/truncated[2]: an episode ends before its last step (broken episode boundaries)"]);

    let (_, problems) = damaged(|d| rewrite_tensor(&chunk(d), "truncated", |b| b[9] = 0));
    assert_eq!(problems, ["chunk-00000.safetensors episode_length[1]: episode's last step is neither terminated nor truncated"]);

    // A chunk truncated mid-file: a clear error from both check and open, never a panic.
    let (dir, problems) = damaged(|d| {
        let bytes = std::fs::read(chunk(d)).unwrap();
        std::fs::write(chunk(d), &bytes[..bytes.len() / 2]).unwrap();
    });
    assert_eq!(problems.len(), 1);
    assert!(
        problems[0].starts_with(
            "chunk-00000.safetensors: chunk-00000.safetensors is not a valid safetensors file"
        ),
        "{problems:?}"
    );
    let err = format!("{:#}", Dataset::open(dir.path()).err().unwrap());
    assert!(err.contains("chunk-00000.safetensors is not a valid safetensors file"), "{err}");

    // Garbage, a missing file, a wrong dtype, a bad manifest.
    let (_, problems) = damaged(|d| std::fs::write(chunk(d), b"not a safetensors file").unwrap());
    assert!(problems[0].contains("is not a valid safetensors file"), "{problems:?}");
    let (_, problems) = damaged(|d| std::fs::remove_file(chunk(d)).unwrap());
    assert!(problems[0].starts_with("chunk-00000.safetensors: cannot open"), "{problems:?}");
    let (dir, problems) = damaged(|d| {
        let text = std::fs::read_to_string(d.join("manifest.json"))
            .unwrap()
            .replace("\"float32\"", "\"uint8\"");
        std::fs::write(d.join("manifest.json"), text).unwrap();
    });
    assert_eq!(
        problems,
        ["chunk-00000.safetensors obs.state: is F32 [24, 2], expected U8 [24, 2]"]
    );
    assert!(format!("{:#}", Dataset::open(dir.path()).err().unwrap()).contains("obs.state: is F32"));
    let (_, problems) =
        damaged(|d| std::fs::write(d.join("manifest.json"), "{\"format\": 3}").unwrap());
    assert_eq!(problems.len(), 1);
    assert!(
        problems[0].starts_with("manifest.json: ")
            && problems[0].contains("is not a valid manifest"),
        "{problems:?}"
    );
    let (_, problems) = damaged(|d| {
        let text = std::fs::read_to_string(d.join("manifest.json"))
            .unwrap()
            .replace("\"episodes\": 4,\n  \"steps\"", "\"episodes\": 5,\n  \"steps\"");
        std::fs::write(d.join("manifest.json"), text).unwrap();
    });
    assert_eq!(problems, ["manifest.json episodes: says 5, its chunks add up to 4"]);
}
