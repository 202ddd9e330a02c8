//! The simulated xArm 7 suite in MuJoCo (REFERENCE.md §1).

pub mod env;
pub mod expert;
pub mod object;
pub mod physics;
pub mod render;
pub mod robot;
pub mod scene;
pub mod tasks;

pub use env::{XarmEnv, EPISODE_STEPS};
pub use expert::ScriptedExpert;
pub use tasks::{Sim, Task};
