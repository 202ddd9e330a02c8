//! Replays of signed server operations refused: a signed `make` or `label` carries the client's
//! clock in microseconds as its request number; the server refuses one further than
//! [`FRESHNESS_S`] from its own clock, or not above that signer's last (env operations are
//! guarded per env by their workers instead). An agent service checks every signed request so.

use fowm_proto::signing::FRESHNESS_S;
use fowm_proto::{Error, ErrorCode, PublicKey};
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

/// Signers remembered at once; past this, those whose last request has gone stale are
/// forgotten (their old numbers are refused as stale anyway), then new signers get `busy`.
pub const MAX_SIGNERS: usize = 65_536;

/// The last number of each signer seen within the window.
#[derive(Default)]
pub struct Freshness {
    last: Mutex<HashMap<PublicKey, u64>>,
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
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(&seen) = last.get(signer) {
            if request <= seen {
                return Err(Error::bad_request(format!(
                    "request number {request} is not above this signer's last ({seen}): a \
                     replayed request"
                )));
            }
        }
        if last.len() >= MAX_SIGNERS && !last.contains_key(signer) {
            last.retain(|_, seen| seen.saturating_add(window) >= now);
            if last.len() >= MAX_SIGNERS {
                return Err(Error::new(
                    ErrorCode::Busy,
                    "too many signers made requests lately; retry shortly",
                ));
            }
        }
        last.insert(*signer, request);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_signers_numbers_must_rise_within_the_window() {
        let (fresh, signer) = (Freshness::default(), PublicKey([1; 32]));
        let now = 1_000_000_000_000_000;
        fresh.check_at(&signer, now, now).unwrap();
        let replay = fresh.check_at(&signer, now, now + 5).unwrap_err();
        assert!(replay.message.contains("not above this signer's last"), "{}", replay.message);
        fresh.check_at(&signer, now + 1, now + 5).unwrap();
        fresh.check_at(&PublicKey([2; 32]), now, now).unwrap();
        let window = FRESHNESS_S * 1_000_000;
        for stale in [now - window - 1, now + window + 1] {
            let err = fresh.check_at(&PublicKey([3; 32]), stale, now).unwrap_err();
            assert!(err.message.contains("from this server's clock"), "{}", err.message);
        }
    }

    #[test]
    fn stale_signers_are_forgotten_to_make_room_and_then_new_ones_wait() {
        let fresh = Freshness::default();
        let now = 1_000_000_000_000_000;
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
        assert_eq!(fresh.last.lock().unwrap().len(), 1);
    }
}
