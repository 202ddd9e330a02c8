//! Appending episodes to a dataset so that a crash keeps every finished episode.
//!
//! Episodes go into the open chunk. After each episode the chunk file is rewritten and then the
//! manifest, each replaced atomically: a chunk file holds only whole episodes, and the manifest lists
//! a prefix of them. A crash between the two renames leaves an episode the manifest does not list
//! yet (at the end of the last chunk, or in a chunk file after it); readers ignore it and
//! [`DatasetWriter::resume`] adopts it. A chunk closes at [`CHUNK_BYTES`] or [`CHUNK_EPISODES`], so
//! rewriting it stays cheap.

use crate::check;
use crate::chunk::Chunk;
use crate::episode::{Column, Episode};
use crate::format::{self, chunk_file, ChunkEntry, Manifest};
use anyhow::Context;
use fowm_common::write_atomically;
use safetensors::tensor::{Dtype, TensorView};
use std::fs;
use std::path::{Path, PathBuf};

/// A chunk closes once it holds this many bytes...
pub const CHUNK_BYTES: usize = 4 << 20;
/// ...or this many episodes.
pub const CHUNK_EPISODES: usize = 100;

/// Appends episodes to a dataset folder.
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Manifest,
    /// Episodes of the open chunk (the last entry of the manifest once it has one episode).
    open: Vec<Episode>,
    open_bytes: usize,
}

impl DatasetWriter {
    /// Starts a new dataset in `dir` (created if missing; it must not hold a dataset already).
    pub fn create(dir: &Path, manifest: Manifest) -> anyhow::Result<Self> {
        anyhow::ensure!(
            !dir.join(format::MANIFEST).exists(),
            "{} already holds a dataset: pass --resume to continue it, or choose another --out",
            dir.display()
        );
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let writer = Self { dir: dir.to_owned(), manifest, open: Vec::new(), open_bytes: 0 };
        writer.manifest.write(dir)?;
        Ok(writer)
    }

    /// Continues the dataset in `dir`: episodes written but not yet listed when it was interrupted
    /// are listed first, and new episodes go into a new chunk after them.
    pub fn resume(dir: &Path) -> anyhow::Result<Self> {
        let mut manifest = Manifest::read(dir)?;
        if adopt_unlisted(dir, &mut manifest)? {
            manifest.update_totals();
            manifest.write(dir)?;
        }
        Ok(Self { dir: dir.to_owned(), manifest, open: Vec::new(), open_bytes: 0 })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Appends a finished episode and makes it durable before returning.
    pub fn append(&mut self, episode: Episode) -> anyhow::Result<()> {
        anyhow::ensure!(!episode.is_empty(), "an episode needs at least one step");
        anyhow::ensure!(
            episode.actions.len() == episode.len() * self.manifest.action_dim(),
            "episode actions have {} elements, expected {} steps × {}",
            episode.actions.len(),
            episode.len(),
            self.manifest.action_dim()
        );
        if self.open_bytes >= CHUNK_BYTES || self.open.len() >= CHUNK_EPISODES {
            self.open.clear();
            self.open_bytes = 0;
        }
        self.open_bytes += episode.byte_len();
        self.open.push(episode);
        let entry = ChunkEntry {
            file: chunk_file(if self.open.len() == 1 {
                self.manifest.chunks.len()
            } else {
                self.manifest.chunks.len() - 1
            }),
            episodes: self.open.len(),
            steps: self.open.iter().map(Episode::len).sum(),
            successes: self.open.iter().filter(|e| e.succeeded()).count(),
        };
        write_atomically(&self.dir.join(&entry.file), &encode_chunk(&self.open, &self.manifest)?)?;
        if self.open.len() == 1 {
            self.manifest.chunks.push(entry);
        } else {
            *self.manifest.chunks.last_mut().expect("the open chunk is listed") = entry;
        }
        self.manifest.update_totals();
        self.manifest.write(&self.dir)
    }
}

/// Lists the episodes an interrupted append wrote but did not list: those after the listed ones in
/// the last chunk, or a whole next chunk file. Returns whether the manifest changed.
fn adopt_unlisted(dir: &Path, manifest: &mut Manifest) -> anyhow::Result<bool> {
    if let Some(last) = manifest.chunks.last() {
        let chunk = Chunk::map(dir, &last.file)?;
        if chunk.episodes.len() > last.episodes {
            if let Some(problem) = check::layout(manifest, last, &chunk).first() {
                anyhow::bail!("cannot resume {}: {problem}", dir.display());
            }
            *manifest.chunks.last_mut().expect("checked above") = chunk.entry();
            return Ok(true);
        }
    }
    let next = chunk_file(manifest.chunks.len());
    if !dir.join(&next).exists() {
        return Ok(false);
    }
    let chunk = Chunk::map(dir, &next)?;
    let entry = chunk.entry();
    if let Some(problem) = check::layout(manifest, &entry, &chunk).first() {
        anyhow::bail!("cannot resume {}: {next} is not in the manifest and does not fit it ({problem}); move it away", dir.display());
    }
    manifest.chunks.push(entry);
    Ok(true)
}

/// The safetensors bytes of a chunk holding `episodes`.
fn encode_chunk(episodes: &[Episode], manifest: &Manifest) -> anyhow::Result<Vec<u8>> {
    let steps: usize = episodes.iter().map(Episode::len).sum();
    let rows = steps + episodes.len();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (key, spec) in &manifest.observations {
        let mut bytes = Vec::new();
        for episode in episodes {
            let column = episode
                .observations
                .get(key)
                .with_context(|| format!("episode lacks observation {key:?}"))?;
            let expected = (episode.len() + 1) * spec.row_len();
            let (got, dtype) = match column {
                Column::F32(v) => (v.len(), fowm_proto::DType::Float32),
                Column::U8(v) => (v.len(), fowm_proto::DType::Uint8),
            };
            anyhow::ensure!(
                got == expected && dtype == spec.dtype,
                "observation {key:?} has {got} {dtype} elements, expected {expected} {}",
                spec.dtype
            );
            bytes.extend(column.to_le_bytes());
        }
        let mut shape = vec![rows];
        shape.extend(&spec.shape);
        tensors.push((format::obs_tensor(key), format::dtype_of(spec.dtype), shape, bytes));
    }
    let floats = |f: fn(&Episode) -> &[f32]| {
        episodes.iter().flat_map(f).flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()
    };
    let flags =
        |f: fn(&Episode) -> &[u8]| episodes.iter().flat_map(f).copied().collect::<Vec<u8>>();
    tensors.push((
        format::ACTION.into(),
        Dtype::F32,
        vec![steps, manifest.action_dim()],
        floats(|e| &e.actions),
    ));
    tensors.push((format::REWARD.into(), Dtype::F32, vec![steps], floats(|e| &e.rewards)));
    tensors.push((format::TERMINATED.into(), Dtype::U8, vec![steps], flags(|e| &e.terminated)));
    tensors.push((format::TRUNCATED.into(), Dtype::U8, vec![steps], flags(|e| &e.truncated)));
    if manifest.has_success {
        tensors.push((format::SUCCESS.into(), Dtype::U8, vec![steps], flags(|e| &e.success)));
    }
    let lengths: Vec<u8> = episodes.iter().flat_map(|e| (e.len() as i64).to_le_bytes()).collect();
    tensors.push((format::EPISODE_LENGTH.into(), Dtype::I64, vec![episodes.len()], lengths));
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            Ok((name.clone(), TensorView::new(*dtype, shape.clone(), bytes)?))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()
        .context("cannot lay out the chunk's tensors")?;
    safetensors::serialize(views, None).context("cannot serialise the chunk")
}
