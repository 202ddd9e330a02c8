//! Dataset benchmarks: collection throughput with 1 and 4 envs, and writing, opening and reading a
//! 40k-step rgb dataset (800 episodes of 50 steps, 3×84×84 frames) against reading its files whole.
//!
//! `cargo bench --workspace --bench dataset`. Memory figures come from /proc/self/status: RssAnon
//! is private memory (copies), RssFile the page cache mapped in (shared, not a copy).

use fowm_data::collect::{collect, CollectPlan, Target};
use fowm_data::source::EnvSource;
use fowm_data::{format::FieldSpec, Column, Dataset, DatasetWriter, Episode, Manifest, ObsSlice};
use fowm_envs::{DType, EnvOptions, ObsMode};
use std::time::Instant;

/// A figure of /proc/self/status, in MiB.
fn status_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn collection_steps_per_second(obs: ObsMode, envs: usize, episodes: usize) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let plan = CollectPlan {
        task: "xarm/reach".into(),
        options: EnvOptions { obs, action_repeat: 2, ..Default::default() },
        policy: "scripted:noise=mixed".into(),
        seed: 0,
        target: Target::Episodes(episodes),
        envs,
        source: EnvSource::InProcess,
        command: "bench".into(),
    };
    let started = Instant::now();
    let manifest = collect(&plan, dir.path(), false, None, |_| {}).unwrap();
    manifest.steps as f64 / started.elapsed().as_secs_f64()
}

fn main() {
    println!("collection, xarm/reach, scripted expert, action repeat 2 (agent steps/s):");
    for (obs, name, episodes) in
        [(ObsMode::State, "state", 80), (ObsMode::All, "all (84² rgb)", 24)]
    {
        let one = collection_steps_per_second(obs, 1, episodes);
        let four = collection_steps_per_second(obs, 4, episodes);
        println!("  {name:14}  1 env {one:7.0}   4 envs {four:7.0}   ({:.2}x)", four / one);
    }

    const EPISODES: usize = 800;
    const STEPS: usize = 50;
    let frame = 3 * 84 * 84;
    let dir = tempfile::tempdir().unwrap();
    let observations = [
        ("rgb".to_owned(), FieldSpec { dtype: DType::Uint8, shape: vec![3, 84, 84] }),
        ("state".to_owned(), FieldSpec { dtype: DType::Float32, shape: vec![4] }),
    ]
    .into();
    let options = EnvOptions { obs: ObsMode::All, ..Default::default() };
    let manifest = Manifest::new(
        "xarm/reach",
        &options,
        observations,
        vec![-1.0; 3],
        vec![1.0; 3],
        "synthetic",
        "bench",
        0,
    );
    let mut writer = DatasetWriter::create(dir.path(), manifest).unwrap();
    let started = Instant::now();
    for e in 0..EPISODES {
        let mut truncated = vec![0; STEPS];
        truncated[STEPS - 1] = 1;
        let episode = Episode {
            observations: [
                (
                    "rgb".to_owned(),
                    Column::U8((0..(STEPS + 1) * frame).map(|i| (i + e) as u8).collect()),
                ),
                ("state".to_owned(), Column::F32(vec![e as f32; (STEPS + 1) * 4])),
            ]
            .into(),
            actions: vec![0.1; STEPS * 3],
            rewards: vec![1.0; STEPS],
            terminated: vec![0; STEPS],
            truncated,
            success: vec![0; STEPS],
        };
        writer.append(episode).unwrap();
    }
    let write_seconds = started.elapsed().as_secs_f64();
    let bytes: u64 =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
    let mib = bytes as f64 / (1 << 20) as f64;
    println!();
    println!(
        "40k-step rgb dataset ({EPISODES} episodes × {STEPS} steps, {mib:.0} MiB in {} chunks):",
        writer.manifest().chunks.len()
    );
    println!(
        "  write (crash-safe appends)   {write_seconds:7.2} s   {:6.0} MiB/s",
        mib / write_seconds
    );
    drop(writer);

    let anon_before = status_mib("RssAnon:");
    let started = Instant::now();
    let dataset = Dataset::open(dir.path()).unwrap();
    let open_ms = started.elapsed().as_secs_f64() * 1e3;
    let started = Instant::now();
    let mut checksum = 0u64;
    for episode in dataset.episodes() {
        if let ObsSlice::U8(rgb) = episode.obs("rgb", DType::Uint8) {
            checksum += rgb.iter().step_by(4096).map(|&b| b as u64).sum::<u64>() + rgb.len() as u64;
        }
    }
    let touch_seconds = started.elapsed().as_secs_f64();
    let anon_mmap = status_mib("RssAnon:") - anon_before;
    println!(
        "  open (mmap)                  {open_ms:7.2} ms   then every frame page touched in {touch_seconds:.2} s; private memory +{anon_mmap:.1} MiB"
    );
    drop(dataset);

    let anon_before = status_mib("RssAnon:");
    let started = Instant::now();
    let copies: Vec<Vec<u8>> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    let read_seconds = started.elapsed().as_secs_f64();
    let anon_read = status_mib("RssAnon:") - anon_before;
    println!(
        "  reference: read files whole  {:7.2} ms   private memory +{anon_read:.1} MiB",
        read_seconds * 1e3
    );
    println!("  open is {:.0}x faster; mmap private memory is {:.1}% of a full copy  (checksum {checksum})", read_seconds * 1e3 / open_ms, 100.0 * anon_mmap / anon_read);
    drop(copies);
}
