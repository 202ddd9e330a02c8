//! The agent service's request queue: one bounded queue per caller, served in turn, so that a
//! caller who floods the service waits behind itself, not in front of everyone else.

use fowm_proto::Identity;
use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// Requests one caller may have waiting.
pub const PER_CALLER: usize = 8;
/// Requests all callers together may have waiting.
pub const TOTAL: usize = 256;

/// Requests by caller (`None`: requests without a caller attachment, which share one queue).
pub struct FairQueue<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
}

struct State<T> {
    queues: HashMap<Option<Identity>, VecDeque<T>>,
    /// Callers with requests waiting, in the order they are served.
    turns: VecDeque<Option<Identity>>,
    waiting: usize,
}

impl<T> Default for FairQueue<T> {
    fn default() -> Self {
        let state = State { queues: HashMap::new(), turns: VecDeque::new(), waiting: 0 };
        Self { state: Mutex::new(state), ready: Condvar::new() }
    }
}

impl<T> FairQueue<T> {
    /// Queues `item` for `caller`; gives it back when that caller already has [`PER_CALLER`]
    /// requests waiting, or all callers [`TOTAL`].
    pub fn push(&self, caller: Option<Identity>, item: T) -> Result<(), T> {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let waiting = state.queues.get(&caller).map_or(0, VecDeque::len);
        if waiting >= PER_CALLER || state.waiting >= TOTAL {
            return Err(item);
        }
        if waiting == 0 {
            state.turns.push_back(caller);
        }
        state.queues.entry(caller).or_default().push_back(item);
        state.waiting += 1;
        self.ready.notify_one();
        Ok(())
    }

    /// The next request: the oldest of the caller whose turn it is (each caller with requests
    /// waiting gets one in turn); none if nothing came within `timeout`.
    pub fn pop(&self, timeout: Duration) -> Option<T> {
        let state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let (mut state, _) = self
            .ready
            .wait_timeout_while(state, timeout, |s| s.waiting == 0)
            .unwrap_or_else(|p| p.into_inner());
        let caller = state.turns.pop_front()?;
        let queue = state.queues.get_mut(&caller).expect("a caller in turn has a queue");
        let item = queue.pop_front().expect("a caller in turn has a request");
        if queue.is_empty() {
            state.queues.remove(&caller);
        } else {
            state.turns.push_back(caller);
        }
        state.waiting -= 1;
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fowm_proto::ClientKey;

    #[test]
    fn a_flooding_caller_waits_behind_itself_and_is_bounded() {
        let queue = FairQueue::default();
        let (flooder, victim) =
            (Some(Identity::Key(ClientKey::random())), Some(Identity::Key(ClientKey::random())));
        for i in 0..PER_CALLER {
            queue.push(flooder, ("flood", i)).unwrap();
        }
        assert_eq!(queue.push(flooder, ("flood", 99)), Err(("flood", 99)), "bounded per caller");
        queue.push(victim, ("victim", 0)).unwrap();
        queue.push(None, ("anonymous", 0)).unwrap();
        let order: Vec<_> = (0..4).map(|_| queue.pop(Duration::ZERO).unwrap()).collect();
        assert_eq!(order, [("flood", 0), ("victim", 0), ("anonymous", 0), ("flood", 1)]);
        let rest: Vec<_> = std::iter::from_fn(|| queue.pop(Duration::ZERO)).collect();
        assert_eq!(rest.len(), PER_CALLER - 2);
        assert!(queue.pop(Duration::from_millis(1)).is_none());
    }

    #[test]
    fn all_callers_together_are_bounded() {
        let queue = FairQueue::default();
        let accepted = (0..2 * TOTAL)
            .filter(|&i| queue.push(Some(Identity::Key(ClientKey::random())), i).is_ok())
            .count();
        assert_eq!(accepted, TOTAL);
    }
}
