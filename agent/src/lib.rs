//! fowm-agent: offline-to-online learning of TD-MPC world models (FOWM, TD-MPC, IQL), on top of
//! fowm-data's datasets and env sources, and of fowm-lab's run descriptions (the [`Config`], the
//! [`Method`], the run folder's files).
//!
//! The method's components (public modules):
//! - [`model`]: TOLD, the world model (encoder, latent dynamics, reward, Q ensemble, V, π);
//! - [`planner`]: MPPI with the ensemble-uncertainty penalty;
//! - [`learner`]: the FOWM, TD-MPC and IQL updates and their losses;
//! - [`replay`]: prioritised sequence replay and balanced offline/online batches;
//! - [`rewards`]: the rewards' normalisers, applied as they are stored for replay.
//!
//! Running them (private modules; their types are exported below):
//! - `train`: the composition root and the training loop; `logger`: its CSV files and curve;
//! - `checkpoint`: weights, optimisers and counters;
//! - `actor`: acting by planning or by the policy; `evaluate`: evaluation episodes; `video`:
//!   their videos (GIF);
//! - `policies`: trained agents as collection policies;
//! - `nets`, `adam`: layers and the optimiser; `fused`: the one place where tensors meet
//!   fowm-kernels' one-pass CPU kernels (Mish, ReLU, a layer's bias, norm and activation, pixel
//!   layouts, Adam), falling back to libtorch's ops; [`fused_step`]: the planner's latent step
//!   (d, R and the Q heads) in few passes;
//! - `runtime`: the libtorch runtime and the device choice; `bench`: `fowm-agent bench`;
//! - `precision`: the bfloat16 A/B (`fowm-agent compare-precision`).

mod actor;
mod adam;
mod bench;
pub mod bench_service;
pub mod checkpoint;
mod evaluate;
mod fused;
pub mod fused_step;
pub mod learner;
mod logger;
pub mod model;
mod nets;
pub mod planner;
mod policies;
mod precision;
pub mod replay;
pub mod rewards;
mod runtime;
pub mod service;
pub mod tensorboard;
mod train;
mod video;

pub use actor::Actor;
pub use adam::Adam;
pub use bench::{
    measure_run_parts, BenchPlan, Reference, RunBudget, RunEstimate, RunParts, CASES as BENCH_CASES,
};
pub use checkpoint::{load_agent, Counters};
pub use evaluate::{evaluate, round_seeds, EpisodeRecord, EvalPlan, Evaluation, FIXED_SEEDS};
pub use fowm_lab::{Config, Method, RunInfo};
pub use learner::{Learner, UpdateMetrics};
pub use logger::{write_episodes, At, Phase, Summary};
pub use policies::Checkpoints;
pub use precision::{compare as compare_precision, PrecisionReport};
pub use runtime::{
    keep_freed_memory, probe as probe_runtime, DeviceChoice, RuntimeInfo, ThreadArgs,
};
pub use train::{train, InitOptions, TrainOptions, Trainer, VideoSchedule};
pub use video::{Video, DEFAULT_SIZE as VIDEO_SIZE};

/// The benchmark (`fowm-agent bench`): one update and one planned action against the reference.
pub fn bench(
    device: tch::Device,
    plan: &BenchPlan,
    reference: Option<&Reference>,
) -> anyhow::Result<()> {
    bench::run(device, plan, reference)
}

/// The one-pass kernels, for benchmarks against libtorch's own ops.
pub mod kernels {
    pub use crate::fused::{bias_norm_act, mish, relu_owned, scaled_pixels_channels_last};
    /// Mish composed of libtorch ops (what the one-pass kernel replaces).
    pub use crate::nets::mish as composed_mish;
    pub use crate::nets::Activation;
}
