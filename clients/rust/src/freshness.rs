//! Replays of signed requests refused where no env guards them: a signed `make` or `label` (and
//! every signed agent request) carries the client's clock in microseconds as its request number;
//! the service refuses one further than [`FRESHNESS_S`] from its own clock, one from before the
//! service started (sent to an earlier run), and one that signer already used. A signer's numbers
//! may arrive out of order by up to [`WINDOW`] (a client's threads share its counter), as IPsec's
//! anti-replay window allows. Env operations are guarded per env by their workers instead.

use fowm_proto::signing::FRESHNESS_S;
use fowm_proto::{Error, ErrorCode, PublicKey};
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

/// Signers remembered at once; past this, those whose last request has gone stale are
/// forgotten (their old numbers are refused as stale anyway), then new signers get `busy`.
pub const MAX_SIGNERS: usize = 65_536;

/// How far below a signer's highest number a request may still come, once.
pub const WINDOW: u64 = 64;

/// Each signer's highest number seen, and which of the [`WINDOW`] numbers below it came.
struct Seen {
    highest: u64,
    /// Bit k: number `highest - 1 - k` came.
    below: u64,
}

impl Seen {
    /// Takes `number` once; false for a number seen before or older than the window.
    fn take(&mut self, number: u64) -> bool {
        if number > self.highest {
            let shift = number - self.highest;
            let moved = if shift >= WINDOW { 0 } else { self.below << shift };
            self.below = moved | 1u64.checked_shl((shift - 1) as u32).unwrap_or(0);
            self.highest = number;
            return true;
        }
        let back = self.highest - number;
        if back == 0 || back > WINDOW || self.below & (1 << (back - 1)) != 0 {
            return false;
        }
        self.below |= 1 << (back - 1);
        true
    }
}

/// The signers seen within the window of time, and when the service started.
pub struct Freshness {
    seen: Mutex<HashMap<PublicKey, Seen>>,
    started_us: u64,
}

impl Default for Freshness {
    fn default() -> Self {
        Self { seen: Mutex::default(), started_us: now_us() }
    }
}

/// Microseconds since the Unix epoch.
pub fn now_us() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

impl Freshness {
    /// Accepts `request` from `signer` once (at the clock's `now_us`), or says why not.
    pub fn check(&self, signer: &PublicKey, request: u64) -> Result<(), Error> {
        self.check_at(signer, request, now_us())
    }

    fn check_at(&self, signer: &PublicKey, request: u64, now: u64) -> Result<(), Error> {
        let window = FRESHNESS_S * 1_000_000;
        if request.abs_diff(now) > window {
            return Err(Error::bad_request(format!(
                "the signed request's number (its client's clock) is {} s from this server's \
                 clock, more than {FRESHNESS_S} s: a replayed request, or a clock that is off",
                request.abs_diff(now) / 1_000_000
            )));
        }
        if request < self.started_us {
            return Err(Error::bad_request(
                "the signed request's number (its client's clock) is from before this service \
                 started: a request to an earlier run replayed, or a clock behind this one's",
            ));
        }
        let mut seen = self.seen.lock().unwrap_or_else(|p| p.into_inner());
        if !seen.contains_key(signer) && seen.len() >= MAX_SIGNERS {
            seen.retain(|_, s| s.highest.saturating_add(window) >= now);
            if seen.len() >= MAX_SIGNERS {
                return Err(Error::new(
                    ErrorCode::Busy,
                    "too many signers made requests lately; retry shortly",
                ));
            }
        }
        let entry = seen.entry(*signer).or_insert(Seen { highest: 0, below: 0 });
        match entry.take(request) {
            true => Ok(()),
            false => Err(Error::bad_request(format!(
                "request number {request} was used already, or is more than {WINDOW} below this \
                 signer's highest ({}): a replayed request",
                entry.highest
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fresh_at(started_us: u64) -> Freshness {
        Freshness { seen: Mutex::default(), started_us }
    }

    #[test]
    fn a_signers_numbers_come_once_within_the_window() {
        let now = 1_000_000_000_000_000;
        let (fresh, signer) = (fresh_at(now - 10), PublicKey([1; 32]));
        fresh.check_at(&signer, now, now).unwrap();
        let replay = fresh.check_at(&signer, now, now + 5).unwrap_err();
        assert!(replay.message.contains("used already"), "{}", replay.message);
        // Out of order within the window: taken once each.
        fresh.check_at(&signer, now + 10, now + 10).unwrap();
        fresh.check_at(&signer, now + 3, now + 10).unwrap();
        assert!(fresh.check_at(&signer, now + 3, now + 10).is_err(), "the late one only once");
        fresh.check_at(&signer, now + 100, now + 100).unwrap();
        assert!(fresh.check_at(&signer, now + 20, now + 100).is_err(), "below the window");
        fresh.check_at(&PublicKey([2; 32]), now, now).unwrap();
        let window = FRESHNESS_S * 1_000_000;
        for stale in [now - window - 1, now + window + 1] {
            let err = fresh.check_at(&PublicKey([3; 32]), stale, now).unwrap_err();
            assert!(err.message.contains("from this server's clock"), "{}", err.message);
        }
        let earlier_run = fresh.check_at(&PublicKey([4; 32]), now - 20, now).unwrap_err();
        assert!(earlier_run.message.contains("before this service started"), "{earlier_run}");
    }

    #[test]
    fn the_window_slides_bit_for_bit() {
        let mut seen = Seen { highest: 0, below: 0 };
        assert!(seen.take(100));
        for n in [99, 36, 164, 163, 228] {
            assert!(seen.take(n), "{n}");
        }
        for n in [99, 36, 164, 163, 100] {
            assert!(!seen.take(n), "{n} again or too old");
        }
    }

    #[test]
    fn stale_signers_are_forgotten_to_make_room_and_then_new_ones_wait() {
        let now = 1_000_000_000_000_000;
        let fresh = fresh_at(0);
        let window = FRESHNESS_S * 1_000_000;
        let signer = |i: usize| {
            let mut key = [0u8; 32];
            key[..8].copy_from_slice(&(i as u64).to_le_bytes());
            PublicKey(key)
        };
        for i in 0..MAX_SIGNERS {
            fresh.check_at(&signer(i), now, now).unwrap();
        }
        let full = fresh.check_at(&signer(MAX_SIGNERS), now, now).unwrap_err();
        assert_eq!(full.code, ErrorCode::Busy);
        let later = now + window + 1;
        fresh.check_at(&signer(MAX_SIGNERS), later, later).unwrap();
        assert_eq!(fresh.seen.lock().unwrap().len(), 1);
    }
}
