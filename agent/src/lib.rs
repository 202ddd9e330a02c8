//! fowm-agent: offline-to-online learning of TD-MPC world models (FOWM, TD-MPC, IQL).
//!
//! - [`dataset`]: the offline dataset format, its writer, reader, checks and statistics;
//! - [`collect`]: collecting datasets with a policy in parallel envs, in-process or remote;
//! - [`plot`]: PNG charts (return histograms, learning curves);
//! - [`runtime`]: what libtorch this build runs on.
//!
//! The world model, planner, learners, buffers and trainer land with the agent-core issue.

pub mod collect;
pub mod dataset;
pub mod plot;
pub mod runtime;
pub mod config;
pub mod model;
pub mod nets;
pub mod adam;
pub mod replay;
pub mod planner;
pub mod learner;
pub mod trainer;
pub mod bench;
