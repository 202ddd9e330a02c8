//! fowm-lab: what a run is and what experiments do with runs, without libtorch (the agent links
//! it; it never links the agent, and it starts `fowm-agent train` as processes).
//!
//! - [`config`]: every hyperparameter, the paper's defaults, presets and overrides;
//! - [`method`]: which algorithm learns, and its preset;
//! - [`run`]: a run folder's description (RUN/run.toml, RUN/config.toml, RUN/provenance.toml);
//! - [`sweep`]: experiment files run as many `train` processes, here or on Slurm ([`slurm`]);
//! - [`report`]: runs aggregated over seeds ([`stats`]) into figures and a table.

pub mod config;
pub mod method;
pub mod report;
pub mod run;
pub mod slurm;
pub mod stats;
pub mod sweep;

pub use config::Config;
pub use method::Method;
pub use run::RunInfo;
