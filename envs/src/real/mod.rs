//! The real xArm 7 adapter (seed B.1, REFERENCE.md §2 and §4): the controller [`driver`], cameras,
//! reward providers, the safety limits below the wire, the `real/xarm7-*` tasks, and the
//! controller [`twin`] (feature `twin`) that lets all of it run without hardware.

pub mod camera;
pub mod config;
pub mod driver;
pub mod env;
pub mod protocol;
pub mod reward;
pub mod safety;
pub mod sidecar;
#[cfg(feature = "twin")]
pub mod twin;

pub use config::{configure, RobotConfig};
pub use driver::{DriverError, ReportStream, XarmDriver};
pub use env::RealXarmEnv;
pub use safety::{SafetyLimits, Watchdog};
