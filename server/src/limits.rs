//! What a server allows: instance counts, memory, queued work and message sizes, globally and per
//! client, and the memory an env's make options will cost.

use fowm_proto::{EnvOptions, Error, ErrorCode, ObsMode, MAX_REQUEST_BYTES};
use std::time::Duration;

const MIB: u64 = 1 << 20;

/// How much a host serves, and to whom.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HostLimits {
    /// `make` beyond this many live instances is refused with `too_many_envs`.
    pub max_envs: usize,
    /// The most live instances one client (one client key) may hold.
    pub max_envs_per_client: usize,
    /// The memory all instances may take together, as [`env_memory`] estimates it.
    pub memory_budget: u64,
    /// The memory one client's instances may take together.
    pub client_memory_budget: u64,
    /// Jobs waiting in one instance's queue; more are answered `busy`.
    pub queue_per_env: usize,
    /// Jobs one client may have queued or running over all its instances.
    pub queued_per_client: usize,
    /// Request bytes all queues may hold together.
    pub queued_bytes: usize,
    /// The largest reply (and zenoh message) the server sends; an env whose observation would
    /// not fit is refused at make, a bigger batch reply is answered `too_large`.
    pub max_message_bytes: usize,
    /// zenoh sessions the server accepts at once.
    pub max_sessions: usize,
    /// Renders that run at once; clients take turns for them.
    pub render_slots: usize,
    /// Instances without a request for this long are closed; `None`: never.
    pub idle_timeout: Option<Duration>,
    /// How long a client may be gone (its liveliness token absent) before its envs are closed.
    pub reap_grace: Duration,
}

impl Default for HostLimits {
    fn default() -> Self {
        Self {
            max_envs: 256,
            max_envs_per_client: 64,
            memory_budget: 8 << 30,
            client_memory_budget: 2 << 30,
            queue_per_env: 8,
            queued_per_client: 64,
            queued_bytes: 64 << 20,
            max_message_bytes: 64 << 20,
            max_sessions: 128,
            render_slots: std::thread::available_parallelism().map_or(2, |n| n.get()),
            idle_timeout: Some(Duration::from_secs(3600)),
            reap_grace: Duration::from_secs(5),
        }
    }
}

impl HostLimits {
    /// Checks that the limits can serve at all; names the first that cannot.
    pub fn validate(&self) -> Result<(), Error> {
        let checks = [
            ("max_envs", self.max_envs >= 1),
            ("max_envs_per_client", self.max_envs_per_client >= 1),
            ("memory_budget", self.memory_budget >= BASE_ENV_BYTES),
            ("client_memory_budget", self.client_memory_budget >= BASE_ENV_BYTES),
            ("queue_per_env", self.queue_per_env >= 1),
            ("queued_per_client", self.queued_per_client >= 1),
            ("queued_bytes", self.queued_bytes >= MAX_REQUEST_BYTES),
            ("max_message_bytes", self.max_message_bytes >= 2 * MAX_REQUEST_BYTES),
            ("max_sessions", self.max_sessions >= 1),
            ("render_slots", self.render_slots >= 1),
        ];
        match checks.iter().find(|(_, ok)| !ok) {
            Some((name, _)) => Err(Error::bad_request(format!("server limit {name} is too small"))),
            None => Ok(()),
        }
    }
}

/// What every instance costs before its images: the MuJoCo model and data, the renderer and the
/// worker thread's stack (measured: 5-6 MiB for the xArm scenes).
pub const BASE_ENV_BYTES: u64 = 8 * MIB;

/// The bytes of one observation of an env made with `options`, as its replies carry it (uint8
/// rgb frames, stacked; the state vector is small and counted in a fixed allowance).
pub fn observation_bytes(options: &EnvOptions) -> u64 {
    let frame = 3 * u64::from(options.image_size).pow(2);
    let frames = match options.obs {
        ObsMode::State => 0,
        ObsMode::Rgb | ObsMode::All => u64::from(options.frame_stack.max(1)),
    };
    frame * frames + 64 * 1024
}

/// The memory an env made with `options` holds: the base, its frame stack, and two frames more
/// (the render buffer and the observation being encoded). 1024² frames with a 16-frame stack:
/// 62 MiB (54 MiB measured).
pub fn env_memory(options: &EnvOptions) -> u64 {
    let frame = 3 * u64::from(options.image_size).pow(2);
    let rendered = match options.obs {
        ObsMode::State => 0,
        ObsMode::Rgb | ObsMode::All => 2 * frame,
    };
    BASE_ENV_BYTES + observation_bytes(options) + rendered
}

/// `too_large` for a make whose options ask for more than `budget` allows.
pub fn over_budget(what: &str, options: &EnvOptions, needed: u64, left: u64, budget: u64) -> Error {
    Error::new(
        ErrorCode::TooLarge,
        format!(
            "an env with image_size {} and frame_stack {} needs about {} MiB; {what} has {} MiB \
             left of its {} MiB: use smaller images or stacks, or close envs",
            options.image_size,
            options.frame_stack,
            needed.div_ceil(MIB),
            left / MIB,
            budget / MIB
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn big_images_and_stacks_cost_what_was_measured() {
        let big = EnvOptions {
            obs: ObsMode::All,
            image_size: 1024,
            frame_stack: 16,
            ..EnvOptions::default()
        };
        let mib = env_memory(&big) / MIB;
        assert!((54..=70).contains(&mib), "{mib} MiB");
        let state = EnvOptions { obs: ObsMode::State, ..EnvOptions::default() };
        assert_eq!(env_memory(&state), BASE_ENV_BYTES + 64 * 1024);
        assert!(HostLimits::default().validate().is_ok());
        let bad = HostLimits { queue_per_env: 0, ..HostLimits::default() };
        assert!(bad.validate().unwrap_err().message.contains("queue_per_env"));
    }
}
