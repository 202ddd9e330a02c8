//! Opening a dataset: the manifest is read, every chunk is memory-mapped and its layout checked;
//! episode data is borrowed from the maps, never copied as a whole.

use crate::check::{self, Problem};
use crate::chunk::{f32s, Chunk};
use crate::format::{self, Manifest};
use fowm_proto::DType;
use std::borrow::Cow;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// An open dataset.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    chunks: Vec<Chunk>,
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
