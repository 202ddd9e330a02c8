//! A fair gate for renders: at most `slots` run at once, and when one ends the next slot goes to
//! the share after the last one served (round robin over clients' shares, first come first served
//! within one), so that one client's many or large renders cannot starve another's.

use std::collections::{BTreeMap, VecDeque};
use std::ops::Bound::{Excluded, Unbounded};
use std::sync::{Condvar, Mutex};

/// Who waits for a slot: one share (an account, or a client's identity) each.
pub type Turn = crate::host::Share;

#[derive(Default)]
struct State {
    running: usize,
    /// Tickets waiting, per client.
    waiting: BTreeMap<Turn, VecDeque<u64>>,
    /// Tickets allowed to run that have not started yet.
    granted: Vec<u64>,
    last_served: Option<Turn>,
    next_ticket: u64,
}

pub struct RenderGate {
    slots: usize,
    state: Mutex<State>,
    changed: Condvar,
}

/// A running render's slot; dropping it passes the slot on.
pub struct Slot<'a> {
    gate: &'a RenderGate,
}

impl RenderGate {
    pub fn new(slots: usize) -> Self {
        Self { slots: slots.max(1), state: Mutex::default(), changed: Condvar::new() }
    }

    /// Waits for a slot in `client`'s turn.
    pub fn enter(&self, client: Turn) -> Slot<'_> {
        let mut state = self.lock();
        let ticket = state.next_ticket;
        state.next_ticket += 1;
        state.waiting.entry(client).or_default().push_back(ticket);
        self.grant(&mut state);
        while !state.granted.contains(&ticket) {
            state = self.changed.wait(state).unwrap_or_else(|p| p.into_inner());
        }
        state.granted.retain(|&t| t != ticket);
        Slot { gate: self }
    }

    /// Hands free slots to waiting tickets, one client after another.
    fn grant(&self, state: &mut State) {
        let mut granted_any = false;
        while state.running < self.slots {
            let later = match &state.last_served {
                Some(c) => state.waiting.range((Excluded(c), Unbounded)).next(),
                None => None,
            };
            let next =
                later.map(|(c, _)| c.clone()).or_else(|| state.waiting.keys().next().cloned());
            let Some(client) = next else { break };
            let queue = state.waiting.get_mut(&client).expect("a waiting client");
            let ticket = queue.pop_front().expect("non-empty");
            if queue.is_empty() {
                state.waiting.remove(&client);
            }
            state.granted.push(ticket);
            state.running += 1;
            state.last_served = Some(client);
            granted_any = true;
        }
        if granted_any {
            self.changed.notify_all();
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        let mut state = self.gate.lock();
        state.running -= 1;
        self.gate.grant(&mut state);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::host::Share;
    use fowm_proto::{ClientKey, Identity};
    use std::sync::{mpsc, Arc};
    use std::time::Duration;

    #[test]
    fn a_second_client_is_served_before_the_first_clients_backlog() {
        let gate = Arc::new(RenderGate::new(1));
        let share = || Share::Identity(Identity::Key(ClientKey::random()));
        let mut keys = [share(), share()];
        keys.sort();
        let [one, two] = keys;
        let (order_tx, order) = mpsc::channel();
        let first = gate.enter(one.clone());
        let mut threads = Vec::new();
        // Client 1 queues five renders, then client 2 one.
        let labels = ["a1", "a2", "a3", "a4", "a5", "b1"];
        for (i, label) in labels.into_iter().enumerate() {
            let client = if i < 5 { one.clone() } else { two.clone() };
            let (gate, order_tx) = (gate.clone(), order_tx.clone());
            threads.push(std::thread::spawn(move || {
                let _slot = gate.enter(client);
                order_tx.send(label).unwrap();
                std::thread::sleep(Duration::from_millis(5));
            }));
            std::thread::sleep(Duration::from_millis(20));
        }
        drop(first);
        for t in threads {
            t.join().unwrap();
        }
        let order: Vec<&str> = order.try_iter().collect();
        assert_eq!(order[..2], ["b1", "a1"], "{order:?}");
        assert_eq!(order.len(), 6);
    }
}
