//! Opening a dataset: the manifest is read, every chunk is memory-mapped and its layout checked;
//! episode data is borrowed from the maps, never copied as a whole.

use super::check::{self, Problem};
use super::format::{self, ChunkEntry, Manifest};
use anyhow::Context;
use fowm_proto::DType;
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// An open dataset.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    chunks: Vec<Chunk>,
}

/// One memory-mapped chunk file: where each tensor's bytes are, and where its episodes start.
pub(super) struct Chunk {
    pub file: String,
    map: Mmap,
    tensors: BTreeMap<String, TensorPlace>,
    /// Per episode: its step range in the chunk (observation rows are offset by the episode index).
    pub episodes: Vec<Range<usize>>,
}

/// A tensor's dtype, shape and byte range within its chunk file.
pub(super) struct TensorPlace {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    bytes: Range<usize>,
}

impl Chunk {
    /// Maps `dir/file`, parses its safetensors header and reads its episode lengths; fails with the
    /// file's name on any error (missing, truncated, not safetensors, bad lengths).
    pub(super) fn map(dir: &Path, file: &str) -> anyhow::Result<Self> {
        let path = dir.join(file);
        let handle =
            File::open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        // SAFETY: the dataset's files are replaced by rename, never written in place, so the
        // mapped bytes do not change under us.
        let map = unsafe { Mmap::map(&handle) }
            .with_context(|| format!("cannot map {}", path.display()))?;
        let parsed = SafeTensors::deserialize(&map)
            .map_err(|e| anyhow::anyhow!("{file} is not a valid safetensors file: {e}"))?;
        let base = map.as_ptr() as usize;
        let tensors = parsed
            .iter()
            .map(|(name, view)| {
                let start = view.data().as_ptr() as usize - base;
                let place = TensorPlace {
                    dtype: view.dtype(),
                    shape: view.shape().to_vec(),
                    bytes: start..start + view.data().len(),
                };
                (name.to_owned(), place)
            })
            .collect();
        drop(parsed);
        let mut chunk = Chunk { file: file.to_owned(), map, tensors, episodes: Vec::new() };
        let lengths: Vec<i64> = match chunk.tensor(format::EPISODE_LENGTH) {
            Some(place) if place.dtype == Dtype::I64 && place.shape.len() == 1 => chunk
                .data(format::EPISODE_LENGTH)
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            Some(place) => anyhow::bail!(
                "{file}: {} must be a 1-D int64 tensor, got {:?} {:?}",
                format::EPISODE_LENGTH,
                place.dtype,
                place.shape
            ),
            None => anyhow::bail!("{file}: tensor {:?} is missing", format::EPISODE_LENGTH),
        };
        let mut start = 0usize;
        for (i, &length) in lengths.iter().enumerate() {
            anyhow::ensure!(
                length > 0,
                "{file}: {}[{i}] = {length}, episodes need at least one step",
                format::EPISODE_LENGTH
            );
            chunk.episodes.push(start..start + length as usize);
            start += length as usize;
        }
        Ok(chunk)
    }

    pub(super) fn tensor(&self, name: &str) -> Option<&TensorPlace> {
        self.tensors.get(name)
    }

    /// The bytes of tensor `name` (empty if it is missing; layouts are checked before data is read).
    pub(super) fn data(&self, name: &str) -> &[u8] {
        self.tensors.get(name).map_or(&[], |place| &self.map[place.bytes.clone()])
    }

    pub(super) fn steps(&self) -> usize {
        self.episodes.last().map_or(0, |r| r.end)
    }

    /// The manifest entry that lists every episode the chunk holds.
    pub(super) fn entry(&self) -> ChunkEntry {
        let success = self.tensor(format::SUCCESS).map(|_| self.data(format::SUCCESS));
        ChunkEntry {
            file: self.file.clone(),
            episodes: self.episodes.len(),
            steps: self.steps(),
            successes: success.map_or(0, |flags| {
                self.episodes.iter().filter(|r| flags.get(r.end - 1) == Some(&1)).count()
            }),
        }
    }

    /// Forgets the episodes after the first `listed`: a crash between rewriting the chunk and the
    /// manifest leaves episodes the manifest does not list yet, and the manifest decides.
    pub(super) fn keep_first(&mut self, listed: usize) {
        self.episodes.truncate(listed);
    }
}

impl Dataset {
    /// Opens the dataset in `dir`; any inconsistency between manifest and chunks is an error that
    /// names the file and tensor (`fowm-agent dataset check` lists them all).
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let manifest = Manifest::read(dir)?;
        let mut chunks = Vec::with_capacity(manifest.chunks.len());
        let mut problems: Vec<Problem> = Vec::new();
        for entry in &manifest.chunks {
            let mut chunk = Chunk::map(dir, &entry.file)?;
            problems.extend(check::layout(&manifest, entry, &chunk));
            chunk.keep_first(entry.episodes);
            chunks.push(chunk);
        }
        if let Some(first) = problems.first() {
            anyhow::bail!(
                "{}: {first}{}",
                dir.display(),
                match problems.len() {
                    1 => String::new(),
                    n => format!(" (and {} more problems: run `fowm-agent dataset check`)", n - 1),
                }
            );
        }
        Ok(Self { dir: dir.to_owned(), manifest, chunks })
    }

    /// Every episode, in order.
    pub fn episodes(&self) -> impl Iterator<Item = EpisodeView<'_>> {
        self.chunks.iter().flat_map(|chunk| {
            (0..chunk.episodes.len()).map(move |index| EpisodeView {
                chunk,
                steps: chunk.episodes[index].clone(),
                index,
            })
        })
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.chunks.iter().map(|c| c.episodes.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One episode's data, borrowed from its chunk's memory map.
pub struct EpisodeView<'a> {
    chunk: &'a Chunk,
    steps: Range<usize>,
    /// The episode's index within its chunk.
    index: usize,
}

/// The rows of one observation key.
pub enum ObsSlice<'a> {
    U8(&'a [u8]),
    F32(Cow<'a, [f32]>),
}

impl<'a> EpisodeView<'a> {
    /// Steps in the episode.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    fn rows(&self, name: &str, rows: Range<usize>) -> &'a [u8] {
        let data = self.chunk.data(name);
        let row_bytes =
            self.chunk.tensor(name).map_or(0, |place| data.len() / place.shape[0].max(1));
        &data[rows.start * row_bytes..rows.end * row_bytes]
    }

    /// The episode's `len() + 1` observations of `key`.
    pub fn obs(&self, key: &str, dtype: DType) -> ObsSlice<'a> {
        let first = self.steps.start + self.index;
        let bytes = self.rows(&format::obs_tensor(key), first..first + self.len() + 1);
        match dtype {
            DType::Uint8 => ObsSlice::U8(bytes),
            _ => ObsSlice::F32(f32s(bytes)),
        }
    }

    pub fn actions(&self) -> Cow<'a, [f32]> {
        f32s(self.rows(format::ACTION, self.steps.clone()))
    }

    pub fn rewards(&self) -> Cow<'a, [f32]> {
        f32s(self.rows(format::REWARD, self.steps.clone()))
    }

    pub fn terminated(&self) -> &'a [u8] {
        self.rows(format::TERMINATED, self.steps.clone())
    }

    pub fn truncated(&self) -> &'a [u8] {
        self.rows(format::TRUNCATED, self.steps.clone())
    }

    /// Per-step success, when the dataset records it.
    pub fn success(&self) -> Option<&'a [u8]> {
        self.chunk
            .tensor(format::SUCCESS)
            .is_some()
            .then(|| self.rows(format::SUCCESS, self.steps.clone()))
    }

    /// The sum of the rewards.
    pub fn episode_return(&self) -> f64 {
        self.rewards().iter().map(|&r| r as f64).sum()
    }

    /// Success at the last step (`None` when the dataset does not record success).
    pub fn succeeded(&self) -> Option<bool> {
        self.success().map(|s| s.last() == Some(&1))
    }
}

/// Little-endian f32 bytes as floats: borrowed when aligned (safetensors aligns them), else copied.
pub(super) fn f32s(bytes: &[u8]) -> Cow<'_, [f32]> {
    // SAFETY: every bit pattern is a valid f32; align_to only yields the aligned middle.
    let (head, floats, tail) = unsafe { bytes.align_to::<f32>() };
    if head.is_empty() && tail.is_empty() && cfg!(target_endian = "little") {
        Cow::Borrowed(floats)
    } else {
        Cow::Owned(
            bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
        )
    }
}
