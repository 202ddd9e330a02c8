//! fowm-agent: offline-to-online learning of TD-MPC world models (FOWM, TD-MPC, IQL).
//!
//! At this stage the crate holds only [`runtime`]: what libtorch this build runs on. The world model,
//! planner, learners, buffers and trainer land with the agent-core issue.

pub mod runtime;
