//! Offline datasets: a folder of safetensors chunks and a JSON manifest (docs/datasets.md).
//!
//! - [`format`]: the manifest, the tensor names and the atomic file writes;
//! - [`Episode`]: one recorded episode in memory;
//! - [`DatasetWriter`]: appends episodes crash-safely (chunk, then manifest, each replaced atomically)
//!   and on resume adopts an episode a crash left unlisted;
//! - [`Dataset`]: opens a dataset by memory-mapping its chunks;
//! - [`check`]: every problem of a dataset, with file and index;
//! - [`stats`]: counts, success rate and the return distribution.

pub mod check;
mod episode;
pub mod format;
mod reader;
pub mod stats;
mod writer;

pub use episode::{Column, Episode};
pub use format::{ChunkEntry, FieldSpec, Manifest};
pub use reader::{Dataset, EpisodeView, ObsSlice};
pub use writer::DatasetWriter;
