//! The D4RL tasks in MuJoCo (feature `sim`): the planar hopper of D4RL's `hopper-*-v2` datasets,
//! and D4RL's reference returns, by which a return becomes a normalised score.

pub mod hopper;
pub mod scores;

pub use hopper::HopperEnv;
pub use scores::{normalized_score, reference_returns, ReferenceReturns};

/// The D4RL task ids, in the order the registry lists them.
pub const TASKS: [&str; 1] = [hopper::TASK];
