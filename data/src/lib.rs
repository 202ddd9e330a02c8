//! fowm-data: offline datasets (docs/datasets.md) and the tools around them, without libtorch, so
//! collecting and checking data builds no torch. `fowm-agent` builds on it; never the reverse.
//!
//! Modules, each above the ones it uses:
//! - `atomic`: crash-safe file replacement ([`write_atomically`]), used for every lasting file;
//! - `format`: the manifest ([`Manifest`], [`FieldSpec`]) and the tensor names;
//! - `episode`: one recorded [`Episode`] in memory;
//! - `chunk`: one memory-mapped chunk file (private, under the reader, writer and checker);
//! - [`check`]: every problem of a dataset, with file and index;
//! - `reader`: [`Dataset`], opened by memory-mapping its chunks;
//! - `writer`: [`DatasetWriter`], appending episodes crash-safely;
//! - [`stats`]: counts, success rate and the return distribution;
//! - [`chart`]: line charts and histograms (plotters; PNG or SVG);
//! - [`frames`]: camera frames as PNG images and GIF episodes;
//! - [`progress`]: progress bars on a terminal, plain lines otherwise;
//! - [`source`]: where envs run (in-process or a fowm server) and making them;
//! - [`collect`]: K envs running a policy in parallel into a dataset;
//! - [`cli`]: the `collect` and `dataset` commands, shared by `fowm-data` and `fowm-agent`.

mod atomic;
pub mod chart;
pub mod check;
mod chunk;
pub mod cli;
pub mod collect;
mod episode;
pub mod format;
pub mod frames;
pub mod progress;
mod reader;
pub mod source;
pub mod stats;
mod writer;

pub use atomic::{write_atomically, write_atomically_with};
pub use episode::{Column, Episode};
pub use format::{ChunkEntry, FieldSpec, Manifest};
pub use reader::{Dataset, EpisodeView, ObsSlice};
pub use writer::DatasetWriter;
