//! One memory-mapped chunk file: its tensors' places and its episodes' step ranges; the lowest
//! layer under the reader, the writer and the checker.

use crate::format::{self, ChunkEntry};
use anyhow::Context;
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::ops::Range;
use std::path::Path;

/// One memory-mapped chunk file: where each tensor's bytes are, and where its episodes start.
pub(crate) struct Chunk {
    pub file: String,
    map: Mmap,
    tensors: BTreeMap<String, TensorPlace>,
    /// Per episode: its step range in the chunk (observation rows are offset by the episode index).
    pub episodes: Vec<Range<usize>>,
}

/// A tensor's dtype, shape and byte range within its chunk file.
pub(crate) struct TensorPlace {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    bytes: Range<usize>,
}

impl Chunk {
    /// Maps `dir/file`, parses its safetensors header and reads its episode lengths; fails with the
    /// file's name on any error (missing, truncated, not safetensors, bad lengths).
    pub(crate) fn map(dir: &Path, file: &str) -> anyhow::Result<Self> {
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

    pub(crate) fn tensor(&self, name: &str) -> Option<&TensorPlace> {
        self.tensors.get(name)
    }

    /// The bytes of tensor `name` (empty if it is missing; layouts are checked before data is read).
    pub(crate) fn data(&self, name: &str) -> &[u8] {
        self.tensors.get(name).map_or(&[], |place| &self.map[place.bytes.clone()])
    }

    pub(crate) fn steps(&self) -> usize {
        self.episodes.last().map_or(0, |r| r.end)
    }

    /// The manifest entry that lists every episode the chunk holds.
    pub(crate) fn entry(&self) -> ChunkEntry {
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
    pub(crate) fn keep_first(&mut self, listed: usize) {
        self.episodes.truncate(listed);
    }
}

/// Little-endian f32 bytes as floats: borrowed when aligned (safetensors aligns them), else copied.
pub(crate) fn f32s(bytes: &[u8]) -> Cow<'_, [f32]> {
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
