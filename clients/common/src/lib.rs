//! fowm-common: the plumbing every fowm binary shares, and nothing else (no zenoh, no libtorch,
//! no datasets), so the server, the agent, the data tools and the client library take it from
//! one place.
//!
//! - [`logging`]: the `tracing` subscriber of the fowm binaries and its `--log-format` flag;
//! - [`progress`]: progress bars on a terminal, plain lines otherwise;
//! - [`frames`]: camera frames as PNG images and GIF episodes;
//! - [`write_atomically`]: crash-safe file replacement, used for every lasting file.

mod atomic;
pub mod cli;
pub mod frames;
pub mod logging;
pub mod progress;

pub use atomic::{write_atomically, write_atomically_with};
