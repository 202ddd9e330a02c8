//! The env instances a server hosts: one worker thread per instance, each isolated from the others.
//!
//! An instance's id is a random 128-bit handle bound to the client key that made it: a request
//! with another key gets `unknown_env`, exactly as for an id that does not exist. A request for an
//! instance becomes a [`Job`] on that instance's bounded queue; its worker decodes the body, runs
//! the env and hands the encoded reply (or error) to the job's reply function. A panic inside an
//! env is caught: that request gets an `internal` error, the instance is marked crashed (every
//! later request but `close` gets the same error), and every other instance carries on. A request
//! repeated with the number of the instance's last one (its reply was lost on the way) gets the
//! same reply again without the env running twice.
//!
//! The host also enforces the limits ([`HostLimits`]: instances, memory, queued work, globally and
//! per client), fans a batch out to its instances' workers, gives renders out fairly between
//! clients ([`RenderGate`]), and reaps instances that are idle too long or whose client is gone.
//!
//! This module holds the shared state (the [`Host`], its table of workers, the job type); its
//! parts are `admission` (make, the limits' checks, queueing a job), `batch` (a batch's fan-out
//! and gathering), `worker` (an instance's thread: decode, run, reply, replay a repeated
//! request) and `reaping` (idle and orphaned instances).

mod admission;
mod batch;
mod reaping;
#[cfg(test)]
mod tests;
mod worker;

use crate::gate::RenderGate;
pub use crate::limits::HostLimits;
use crate::limits::{env_memory, observation_bytes, over_budget};
use fowm_envs::{ArrayData, Env, EnvOptions, EnvSpec, Error, ErrorCode, ObsMode};
use fowm_proto::{
    decode, encode, encode_batch_reply, Array, BatchItem, BatchOp, BatchRequest, Empty, EnvId,
    EnvOp, EnvStatus, ExpertReply, Identity, RenderReply, RenderRequest, ResetRequest, StepRequest,
};
use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Whose quotas (envs, memory, queued work, render turns) a request counts against: the account
/// its key is sent as ([`fowm_proto::Addressed::account`]), else the identity it proves.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Share {
    Account(Arc<str>),
    Identity(Identity),
}

/// Who sends a request: the identity its envs belong to, and whose quotas it uses.
#[derive(Clone, Debug)]
pub struct Requester {
    pub identity: Identity,
    pub share: Share,
}

impl Requester {
    /// `identity`, counted against `account`'s quotas where the request is sent as one.
    pub fn new(identity: Identity, account: Option<&str>) -> Self {
        let share = account.map_or(Share::Identity(identity), |a| Share::Account(a.into()));
        Self { identity, share }
    }
}

impl Share {
    /// Who holds it, as an error message names them.
    fn holder(&self) -> String {
        match self {
            Share::Account(account) => format!("account {account:?}"),
            Share::Identity(_) => "this client".to_owned(),
        }
    }
}

impl From<Identity> for Requester {
    fn from(identity: Identity) -> Self {
        Self::new(identity, None)
    }
}

/// Where a job's result goes: the encoded reply body, or the error to reply with.
pub type ReplyFn = Box<dyn FnOnce(Result<Vec<u8>, Error>) + Send>;

/// One request for one env instance.
pub struct Job {
    pub op: EnvOp,
    pub body: Vec<u8>,
    pub reply: ReplyFn,
    /// When the client stops waiting: a job still queued then is answered `timeout`, not run.
    pub deadline: Option<Instant>,
    /// The client's number for the request ([`fowm_proto::Caller::request`], 0 for none): a job
    /// with the number of the instance's last run job gets that job's result again, not run.
    pub request: u64,
}

/// What an instance's worker counts; shared with the host for `status`.
#[derive(Default)]
struct Counters {
    resets: AtomicU64,
    steps: AtomicU64,
    errors: AtomicU64,
    /// Milliseconds since the host started, at the instance's last request.
    last_used_ms: AtomicU64,
    crashed: AtomicBool,
    /// Set by close, reaping and shutdown: queued jobs are answered, not run.
    closing: AtomicBool,
    /// Who asked to close the instance: answered once the env is closed.
    closer: Mutex<Option<ReplyFn>>,
    /// The highest number of a signed request refused before it reached the worker (`busy`):
    /// used all the same, so that it cannot be sent again later.
    refused_number: AtomicU64,
}

struct Worker {
    task: String,
    owner: Option<String>,
    key: Identity,
    /// Whose quotas it counts against.
    share: Share,
    jobs: mpsc::SyncSender<Job>,
    thread: JoinHandle<()>,
    counters: Arc<Counters>,
    /// The memory [`env_memory`] estimates for it, and its observation's size.
    memory: u64,
    observation_bytes: u64,
    /// When its owner's liveliness token was last seen, in the host clock's milliseconds (made
    /// counts as seen: the grace counts from here).
    owner_seen_ms: u64,
    /// Whether its owner's token has been seen since it was made.
    owner_ever_seen: bool,
}

/// Counters of the whole host, closed instances included.
#[derive(Default)]
struct Totals {
    steps: AtomicU64,
    reaped: AtomicU64,
}

/// The instances, and the work queued for them.
#[derive(Default)]
struct Table {
    workers: HashMap<EnvId, Worker>,
    /// Jobs queued or running, per share.
    queued: HashMap<Share, usize>,
    /// Request bytes held by queued jobs.
    queued_bytes: usize,
}

impl Table {
    /// The instances counted against `share`: how many, and their memory.
    fn load_of(&self, share: &Share) -> (usize, u64) {
        let mine = self.workers.values().filter(|w| w.share == *share);
        mine.fold((0, 0), |(n, memory), w| (n + 1, memory + w.memory))
    }

    fn memory(&self) -> u64 {
        self.workers.values().map(|w| w.memory).sum()
    }
}

/// The time reaping goes by: milliseconds since some start.
pub trait Clock: Send + Sync {
    fn now_ms(&self) -> u64;
}

/// Wall time since the clock was made.
struct WallClock(Instant);

impl Clock for WallClock {
    fn now_ms(&self) -> u64 {
        self.0.elapsed().as_millis() as u64
    }
}

/// A clock that moves only when told to (for tests of what must not happen before a time).
#[derive(Default)]
pub struct ManualClock(AtomicU64);

impl ManualClock {
    pub fn advance(&self, by: Duration) {
        self.0.fetch_add(by.as_millis() as u64, Ordering::Relaxed);
    }
}

impl Clock for ManualClock {
    fn now_ms(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// The table of hosted env instances.
pub struct Host {
    table: Arc<Mutex<Table>>,
    limits: HostLimits,
    /// The time idle instances and absent owners are reaped by.
    clock: Arc<dyn Clock>,
    totals: Arc<Totals>,
    gate: Arc<RenderGate>,
}

impl Default for Host {
    fn default() -> Self {
        Self::new(HostLimits::default())
    }
}

fn lock(table: &Mutex<Table>) -> MutexGuard<'_, Table> {
    table.lock().unwrap_or_else(|p| p.into_inner())
}

impl Host {
    pub fn new(limits: HostLimits) -> Self {
        Self::with_clock(limits, Arc::new(WallClock(Instant::now())))
    }

    /// A host whose reaping goes by `clock` (wall time in [`Host::new`]).
    pub fn with_clock(limits: HostLimits, clock: Arc<dyn Clock>) -> Self {
        Self {
            table: Arc::default(),
            limits,
            clock,
            totals: Arc::default(),
            gate: Arc::new(RenderGate::new(limits.render_slots)),
        }
    }

    pub fn limits(&self) -> HostLimits {
        self.limits
    }

    /// Env steps taken on this host so far.
    pub fn total_steps(&self) -> u64 {
        self.totals.steps.load(Ordering::Relaxed)
    }

    /// Instances the host closed by itself (idle, or their owner went away).
    pub fn total_reaped(&self) -> u64 {
        self.totals.reaped.load(Ordering::Relaxed)
    }

    /// Number of hosted instances.
    pub fn len(&self) -> usize {
        lock(&self.table).workers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The counters of `caller`'s instances (of every instance with `all`), by id.
    pub fn status(&self, caller: Option<&Identity>, all: bool) -> Vec<EnvStatus> {
        let now = self.now_ms();
        let table = lock(&self.table);
        let visible = |w: &Worker| all || caller.is_some_and(|key| w.key.matches(key));
        let mut list: Vec<EnvStatus> = table
            .workers
            .iter()
            .filter(|(_, w)| visible(w))
            .map(|(&env_id, w)| {
                let c = &w.counters;
                EnvStatus {
                    env_id,
                    task: w.task.clone(),
                    owner: w.owner.clone(),
                    resets: c.resets.load(Ordering::Relaxed),
                    steps: c.steps.load(Ordering::Relaxed),
                    errors: c.errors.load(Ordering::Relaxed),
                    idle_s: now.saturating_sub(c.last_used_ms.load(Ordering::Relaxed)) as f64 / 1e3,
                    owner_seen_s: w
                        .owner_ever_seen
                        .then(|| now.saturating_sub(w.owner_seen_ms) as f64 / 1e3),
                    crashed: c.crashed.load(Ordering::Relaxed),
                }
            })
            .collect();
        list.sort_by_key(|e| e.env_id);
        list
    }

    /// Closes every instance: queued jobs are answered (`unknown_env`: the env is closing), each
    /// worker ends after its current job; waits for them until `deadline`, then leaves the rest.
    /// Returns how many workers were still running at the deadline.
    pub fn shutdown(&self, deadline: Duration) -> usize {
        let workers: Vec<Worker> = lock(&self.table).workers.drain().map(|(_, w)| w).collect();
        let threads: Vec<JoinHandle<()>> = workers
            .into_iter()
            .map(|w| {
                w.counters.closing.store(true, Ordering::Relaxed);
                w.thread
            })
            .collect();
        let until = Instant::now() + deadline;
        while threads.iter().any(|t| !t.is_finished()) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        let (done, stuck): (Vec<_>, Vec<_>) = threads.into_iter().partition(|t| t.is_finished());
        for thread in done {
            let _ = thread.join();
        }
        if !stuck.is_empty() {
            tracing::warn!(workers = stuck.len(), "shutdown deadline passed: leaving them");
        }
        stuck.len()
    }

    fn now_ms(&self) -> u64 {
        self.clock.now_ms()
    }
}

fn unknown_env(id: EnvId) -> Error {
    Error::new(ErrorCode::UnknownEnv, format!("no env with id {id} of yours on this server"))
}

fn busy(message: String) -> Error {
    Error::new(ErrorCode::Busy, message)
}
