//! fowm-data: offline datasets (docs/datasets.md) and the tools around them, without libtorch, so
//! collecting and checking data builds no torch. `fowm-agent` builds on it; never the reverse.
//!
//! Modules, each above the ones it uses:
//! - `format`: the manifest ([`Manifest`], [`FieldSpec`]) and the tensor names;
//! - `episode`: one recorded [`Episode`] in memory;
//! - `chunk`: one memory-mapped chunk file (private, under the reader, writer and checker);
//! - [`check`]: every problem of a dataset, with file and index;
//! - `reader`: [`Dataset`], opened by memory-mapping its chunks;
//! - `writer`: [`DatasetWriter`], appending episodes crash-safely;
//! - [`stats`]: counts, success rate and the return distribution;
//! - [`source`]: where envs run (in-process or a fowm server) and making them;
//! - [`collect`]: K envs running a policy in parallel into a dataset;
//! - [`cli`]: the `collect` and `dataset` commands, shared by `fowm-data` and `fowm-agent`.

pub mod check;
mod chunk;
pub mod cli;
pub mod collect;
mod episode;
pub mod format;
mod reader;
pub mod source;
pub mod stats;
mod writer;

pub use episode::{Column, Episode};
pub use format::{ChunkEntry, FieldSpec, Manifest};
pub use reader::{Dataset, EpisodeView, ObsSlice};
pub use writer::DatasetWriter;
