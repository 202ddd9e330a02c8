//! The on-disk format: `manifest.json` and `chunk-NNNNN.safetensors` files (docs/datasets.md).

use anyhow::Context;
use fowm_common::write_atomically;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

/// `format` of every manifest.
pub const FORMAT: &str = "fowm-dataset";
/// The format version this build reads and writes.
pub const VERSION: u32 = 1;
/// The manifest's file name in a dataset folder.
pub const MANIFEST: &str = "manifest.json";

/// Tensor names in a chunk. Observations are `obs.{key}` (e.g. `obs.state`, `obs.rgb`).
pub const ACTION: &str = "action";
pub const REWARD: &str = "reward";
pub const TERMINATED: &str = "terminated";
pub const TRUNCATED: &str = "truncated";
pub const SUCCESS: &str = "success";
pub const EPISODE_LENGTH: &str = "episode_length";
pub const OBS_PREFIX: &str = "obs.";

/// The tensor name of observation key `key`.
pub fn obs_tensor(key: &str) -> String {
    format!("{OBS_PREFIX}{key}")
}

/// The file name of chunk `index`.
pub fn chunk_file(index: usize) -> String {
    format!("chunk-{index:05}.safetensors")
}

/// What one row of an observation key holds (the wire's own, [`fowm_proto::FieldSpec`]).
pub use fowm_proto::FieldSpec;

/// One chunk file and what it holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkEntry {
    pub file: String,
    pub episodes: usize,
    pub steps: usize,
    /// Episodes that succeeded (success at their last step); 0 when success is unknown.
    pub successes: usize,
}

/// `manifest.json`: what the dataset is, how it was made, and its chunks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub task: String,
    /// `state`, `rgb` or `all` (the env's observation mode), or `state` for imports.
    pub obs_mode: fowm_proto::ObsMode,
    pub image_size: u32,
    pub action_repeat: u32,
    pub frame_stack: u32,
    /// Observation keys and their per-row dtype and shape.
    pub observations: BTreeMap<String, FieldSpec>,
    /// Bounds of the action space, one per action element.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// The policy that produced the data, e.g. `scripted:noise=0.3` or `d4rl:FILE`.
    pub source_policy: String,
    /// The command line that made the dataset.
    pub command: String,
    pub seed: u64,
    /// Whether chunks carry a per-step `success` tensor.
    pub has_success: bool,
    pub episodes: usize,
    pub steps: usize,
    pub successes: usize,
    /// successes / episodes, when success is known.
    pub success_rate: Option<f64>,
    pub chunks: Vec<ChunkEntry>,
}

impl Manifest {
    /// A manifest with no chunks yet.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        task: &str,
        options: &fowm_proto::EnvOptions,
        observations: BTreeMap<String, FieldSpec>,
        action_low: Vec<f32>,
        action_high: Vec<f32>,
        source_policy: &str,
        command: &str,
        seed: u64,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            task: task.into(),
            obs_mode: options.obs,
            image_size: options.image_size,
            action_repeat: options.action_repeat,
            frame_stack: options.frame_stack,
            observations,
            action_low,
            action_high,
            source_policy: source_policy.into(),
            command: command.into(),
            seed,
            has_success: true,
            episodes: 0,
            steps: 0,
            successes: 0,
            success_rate: None,
            chunks: Vec::new(),
        }
    }

    /// Action elements per step.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Recomputes the totals from the chunk entries.
    pub fn update_totals(&mut self) {
        self.episodes = self.chunks.iter().map(|c| c.episodes).sum();
        self.steps = self.chunks.iter().map(|c| c.steps).sum();
        self.successes = self.chunks.iter().map(|c| c.successes).sum();
        self.success_rate = (self.has_success && self.episodes > 0)
            .then(|| self.successes as f64 / self.episodes as f64);
    }

    /// Reads and checks `dir/manifest.json`.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(MANIFEST);
        anyhow::ensure!(dir.exists(), "no dataset at {}: no such folder", dir.display());
        anyhow::ensure!(
            path.exists(),
            "{} is not a fowm dataset (no {MANIFEST} in it)",
            dir.display()
        );
        let text =
            fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let manifest: Manifest = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid manifest", path.display()))?;
        anyhow::ensure!(
            manifest.format == FORMAT && manifest.version == VERSION,
            "{}: format {:?} version {} is not {FORMAT:?} version {VERSION}",
            path.display(),
            manifest.format,
            manifest.version
        );
        anyhow::ensure!(
            manifest.action_low.len() == manifest.action_high.len(),
            "{}: action_low has {} elements, action_high {}",
            path.display(),
            manifest.action_low.len(),
            manifest.action_high.len()
        );
        Ok(manifest)
    }

    /// The SHA-256 of the dataset in `dir` as hex: of each chunk's file name and bytes, in the
    /// manifest's order. It names the data alone (not the command, paths or machine that made
    /// it), so a dataset collected again from the same recipe and seed has the same hash.
    pub fn content_hash(dir: &Path) -> anyhow::Result<String> {
        use sha2::{Digest, Sha256};
        let manifest = Self::read(dir)?;
        let mut hasher = Sha256::new();
        for chunk in &manifest.chunks {
            let path = dir.join(&chunk.file);
            let bytes =
                fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
            hasher.update((chunk.file.len() as u64).to_le_bytes());
            hasher.update(chunk.file.as_bytes());
            hasher.update((bytes.len() as u64).to_le_bytes());
            hasher.update(&bytes);
        }
        Ok(hex(&hasher.finalize()))
    }

    /// Replaces `dir/manifest.json` atomically.
    pub fn write(&self, dir: &Path) -> anyhow::Result<()> {
        let text = serde_json::to_string_pretty(self).expect("a manifest serialises");
        write_atomically(&dir.join(MANIFEST), text.as_bytes())
    }
}

/// Bytes as lower-case hex.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The SHA-256 of the file at `path` as hex.
pub fn file_sha256(path: &Path) -> anyhow::Result<String> {
    use sha2::{Digest, Sha256};
    let bytes = fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(hex(&Sha256::digest(&bytes)))
}

/// The safetensors dtype of a wire dtype (datasets store float observations as float32).
pub fn dtype_of(dtype: fowm_proto::DType) -> safetensors::Dtype {
    match dtype {
        fowm_proto::DType::Uint8 => safetensors::Dtype::U8,
        fowm_proto::DType::Float32 | fowm_proto::DType::Float64 => safetensors::Dtype::F32,
    }
}
