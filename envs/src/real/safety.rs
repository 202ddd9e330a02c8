//! The adapter's safety limits, below the wire: the safety cube every commanded position is clamped
//! into, the largest move per step, the speed cap, and the watchdog that stops the arm when commands
//! stop arriving. No client request reaches the controller without passing through these.

use fowm_proto::Error;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where and how fast the tool centre point may move, in the robot's base frame (metres, m/s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyLimits {
    /// Centre of the safety cube.
    pub centre: [f64; 3],
    /// Half side of the safety cube (0.15: the paper's 30 cm cube).
    pub half_size: f64,
    /// The largest move of one env step for an action component of 1.
    pub max_step: f64,
    /// The speed of every commanded move (m/s), capped at [`SafetyLimits::MAX_SPEED`].
    pub speed: f64,
    /// Acceleration of commanded moves (m/s²).
    pub acceleration: f64,
    /// The watchdog stops the arm after this long without a command during an episode.
    pub watchdog_ms: u64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        Self {
            centre: [0.45, 0.02, 0.05],
            half_size: 0.15,
            max_step: 0.02,
            speed: 0.1,
            acceleration: 1.0,
            watchdog_ms: 500,
        }
    }
}

impl SafetyLimits {
    /// No deployment may command moves faster than this (m/s).
    pub const MAX_SPEED: f64 = 0.25;
    /// Nor a cube larger than this half side (m).
    pub const MAX_HALF_SIZE: f64 = 0.3;
    /// Nor a step longer than this (m).
    pub const MAX_STEP: f64 = 0.05;

    /// Checks every limit's range; the error names the field.
    pub fn validate(&self) -> Result<(), Error> {
        let check = |name: &str, value: f64, low: f64, high: f64| {
            if value.is_finite() && value > low && value <= high {
                Ok(())
            } else {
                Err(Error::bad_request(format!(
                    "safety.{name} = {value} must be in ({low}, {high}]"
                )))
            }
        };
        if self.centre.iter().any(|c| !c.is_finite()) {
            return Err(Error::bad_request(format!(
                "safety.centre = {:?} must be finite",
                self.centre
            )));
        }
        check("half_size", self.half_size, 0.0, Self::MAX_HALF_SIZE)?;
        check("max_step", self.max_step, 0.0, Self::MAX_STEP)?;
        check("speed", self.speed, 0.0, Self::MAX_SPEED)?;
        check("acceleration", self.acceleration, 0.0, 10.0)?;
        check("watchdog_ms", self.watchdog_ms as f64, 0.0, 60_000.0)
    }

    /// The cube's lowest corner.
    pub fn low(&self) -> [f64; 3] {
        self.centre.map(|c| c - self.half_size)
    }

    /// The cube's highest corner.
    pub fn high(&self) -> [f64; 3] {
        self.centre.map(|c| c + self.half_size)
    }

    /// `position` clamped into the safety cube (a NaN component becomes the cube's centre).
    pub fn clamp(&self, position: [f64; 3]) -> [f64; 3] {
        let (low, high) = (self.low(), self.high());
        std::array::from_fn(|i| {
            if position[i].is_nan() {
                self.centre[i]
            } else {
                position[i].clamp(low[i], high[i])
            }
        })
    }

    /// Whether `position` lies inside the cube (within `tolerance`).
    pub fn contains(&self, position: [f64; 3], tolerance: f64) -> bool {
        let (low, high) = (self.low(), self.high());
        (0..3).all(|i| position[i] >= low[i] - tolerance && position[i] <= high[i] + tolerance)
    }

    /// The next target: `from` moved by `action` (each component in [−1, 1], clipped) times
    /// `max_step`, clamped into the cube. `from` itself is clamped first, so a target never
    /// leaves the cube whatever the current pose or the action.
    pub fn next_target(&self, from: [f64; 3], action: [f64; 3]) -> [f64; 3] {
        let from = self.clamp(from);
        let moved = std::array::from_fn(|i| {
            let a = if action[i].is_finite() { action[i].clamp(-1.0, 1.0) } else { 0.0 };
            from[i] + a * self.max_step
        });
        self.clamp(moved)
    }

    /// The commanded speed, never above the cap.
    pub fn speed(&self) -> f64 {
        self.speed.min(Self::MAX_SPEED)
    }
}

/// Stops the arm when an episode's commands stop arriving: a thread checks the time since the
/// last [`Watchdog::feed`] and, past the timeout while armed, calls the stop action once.
pub struct Watchdog {
    shared: Arc<WatchdogShared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

struct WatchdogShared {
    timeout: Duration,
    start: Instant,
    /// Milliseconds since `start` of the last feed.
    last_feed_ms: AtomicU64,
    armed: AtomicBool,
    closed: AtomicBool,
    trips: AtomicU64,
    stop: Mutex<Box<dyn FnMut() + Send>>,
}

impl Watchdog {
    /// A watchdog calling `stop` after `timeout` without a feed while armed.
    pub fn new(timeout: Duration, stop: impl FnMut() + Send + 'static) -> Self {
        let shared = Arc::new(WatchdogShared {
            timeout,
            start: Instant::now(),
            last_feed_ms: AtomicU64::new(0),
            armed: AtomicBool::new(false),
            closed: AtomicBool::new(false),
            trips: AtomicU64::new(0),
            stop: Mutex::new(Box::new(stop)),
        });
        let watcher = shared.clone();
        let thread =
            std::thread::Builder::new().name("watchdog".into()).spawn(move || watcher.watch()).ok();
        Self { shared, thread }
    }

    /// A command arrived: restart the countdown and arm the watchdog.
    pub fn feed(&self) {
        let now = self.shared.start.elapsed().as_millis() as u64;
        self.shared.last_feed_ms.store(now, Ordering::SeqCst);
        self.shared.armed.store(true, Ordering::SeqCst);
    }

    /// Disarms the watchdog (between episodes, or while the adapter itself moves the arm).
    pub fn disarm(&self) {
        self.shared.armed.store(false, Ordering::SeqCst);
    }

    /// How many times the watchdog has stopped the arm.
    pub fn trips(&self) -> u64 {
        self.shared.trips.load(Ordering::SeqCst)
    }
}

impl WatchdogShared {
    fn watch(&self) {
        let tick = (self.timeout / 10).clamp(Duration::from_millis(1), Duration::from_millis(20));
        while !self.closed.load(Ordering::SeqCst) {
            std::thread::sleep(tick);
            if !self.armed.load(Ordering::SeqCst) {
                continue;
            }
            let now = self.start.elapsed().as_millis() as u64;
            let idle = now.saturating_sub(self.last_feed_ms.load(Ordering::SeqCst));
            if idle >= self.timeout.as_millis() as u64 && self.armed.swap(false, Ordering::SeqCst) {
                self.trips.fetch_add(1, Ordering::SeqCst);
                (self.stop.lock().unwrap_or_else(|p| p.into_inner()))();
            }
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.shared.closed.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_stay_in_the_cube_whatever_the_start_and_action() {
        let limits = SafetyLimits::default();
        let far = [5.0, -3.0, f64::NAN];
        let target = limits.next_target(far, [1.0, -1.0, f64::INFINITY]);
        assert!(limits.contains(target, 0.0), "{target:?}");
        assert_eq!(target[2], limits.centre[2]);
        let inside = limits.centre;
        let moved = limits.next_target(inside, [0.5, 3.0, -1.0]);
        assert!((moved[0] - (inside[0] + 0.01)).abs() < 1e-12);
        assert!((moved[1] - (inside[1] + 0.02)).abs() < 1e-12, "clipped to one step");
    }

    #[test]
    fn limits_outside_their_ranges_are_named() {
        let too_fast = SafetyLimits { speed: 2.0, ..SafetyLimits::default() };
        assert!(too_fast.validate().unwrap_err().message.contains("safety.speed"));
        let huge = SafetyLimits { half_size: 1.0, ..SafetyLimits::default() };
        assert!(huge.validate().unwrap_err().message.contains("safety.half_size"));
        SafetyLimits::default().validate().unwrap();
    }

    #[test]
    fn the_watchdog_stops_once_after_the_timeout_and_not_while_fed() {
        let stops = Arc::new(AtomicU64::new(0));
        let counted = stops.clone();
        let dog = Watchdog::new(Duration::from_millis(50), move || {
            counted.fetch_add(1, Ordering::SeqCst);
        });
        std::thread::sleep(Duration::from_millis(120));
        assert_eq!(stops.load(Ordering::SeqCst), 0, "unarmed: no stop");
        for _ in 0..10 {
            dog.feed();
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(stops.load(Ordering::SeqCst), 0, "fed every 10 ms: no stop");
        std::thread::sleep(Duration::from_millis(200));
        assert_eq!(stops.load(Ordering::SeqCst), 1, "one stop after the timeout");
        assert_eq!(dog.trips(), 1);
    }
}
