//! fowm-agent: offline-to-online learning of TD-MPC world models (FOWM, TD-MPC, IQL).
//!
//! - [`config`]: every hyperparameter, the paper's defaults, presets and overrides;
//! - [`nets`], [`model`]: the networks and TOLD, the world model; [`fused`]: one-pass Mish and Adam;
//! - [`planner`]: MPPI with the ensemble-uncertainty penalty;
//! - [`learner`]: the FOWM, TD-MPC and IQL updates; [`adam`]: their optimiser;
//! - [`replay`]: prioritised sequence replay and balanced offline/online batches;
//! - [`trainer`]: offline then online training, evaluation, run folders and checkpoints;
//! - [`dataset`], [`collect`]: the offline dataset format and collecting datasets;
//! - [`plot`]: PNG charts (return histograms, learning curves);
//! - [`bench`]: `fowm-agent bench`; [`runtime`]: the libtorch runtime and allocator settings.

pub mod adam;
pub mod bench;
pub mod collect;
pub mod config;
pub mod dataset;
pub mod fused;
pub mod learner;
pub mod model;
pub mod nets;
pub mod planner;
pub mod plot;
pub mod replay;
pub mod runtime;
pub mod trainer;
