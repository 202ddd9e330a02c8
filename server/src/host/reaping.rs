//! Reaping: closing instances idle too long, or whose client has been gone past the grace.

use super::*;

impl Host {
    /// Closes the instances idle longer than the idle timeout; returns their ids.
    pub fn reap_idle(&self) -> Vec<EnvId> {
        let Some(timeout) = self.limits.idle_timeout else { return Vec::new() };
        let now = self.now_ms();
        let limit = timeout.as_millis() as u64;
        self.reap(
            |w| now.saturating_sub(w.counters.last_used_ms.load(Ordering::Relaxed)) > limit,
            "idle",
        )
    }

    /// Notes which clients are alive (`alive`: the ids of the client liveliness tokens seen just
    /// now) and closes the instances whose owner has been gone for longer than the grace period
    /// (gone away, never existed, or cut off by an outage that outlasted the grace); returns
    /// their ids.
    pub fn reap_absent_owners(&self, alive: &HashSet<String>) -> Vec<EnvId> {
        let now = self.now_ms();
        {
            let mut table = lock(&self.table);
            for worker in table.workers.values_mut() {
                if worker.owner.as_ref().is_some_and(|o| alive.contains(o)) {
                    worker.owner_seen_ms = now;
                    worker.owner_ever_seen = true;
                }
            }
        }
        let grace = self.limits.reap_grace.as_millis() as u64;
        self.reap(
            |w| w.owner.is_some() && now.saturating_sub(w.owner_seen_ms) > grace,
            "its client went away",
        )
    }

    /// Starts every owner's grace again from now: the server itself was cut off from the network
    /// (its router gone) and is back, so an owner it could not see meanwhile gets the whole grace
    /// to be seen again.
    pub fn restart_grace(&self) {
        let now = self.now_ms();
        for worker in lock(&self.table).workers.values_mut() {
            worker.owner_seen_ms = worker.owner_seen_ms.max(now);
        }
    }

    fn reap(&self, doomed: impl Fn(&Worker) -> bool, why: &str) -> Vec<EnvId> {
        let mut table = lock(&self.table);
        let ids: Vec<EnvId> =
            table.workers.iter().filter(|(_, w)| doomed(w)).map(|(&id, _)| id).collect();
        let reaped: Vec<Worker> = ids.iter().filter_map(|id| table.workers.remove(id)).collect();
        drop(table);
        for (id, worker) in ids.iter().zip(reaped) {
            tracing::info!(env_id = %id, task = worker.task, "closing env: {why}");
            worker.counters.closing.store(true, Ordering::Relaxed);
        }
        self.totals.reaped.fetch_add(ids.len() as u64, Ordering::Relaxed);
        ids
    }
}
