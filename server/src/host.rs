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

use crate::gate::RenderGate;
pub use crate::limits::HostLimits;
use crate::limits::{env_memory, observation_bytes, over_budget};
use fowm_envs::{ArrayData, Env, EnvOptions, EnvSpec, Error, ErrorCode, ObsMode};
use fowm_proto::{
    decode, encode, encode_batch_reply, Array, BatchItem, BatchOp, BatchRequest, ClientKey, Empty,
    EnvId, EnvOp, EnvStatus, ExpertReply, RenderReply, RenderRequest, ResetRequest, StepRequest,
};
use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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
}

struct Worker {
    task: String,
    owner: Option<String>,
    key: ClientKey,
    jobs: mpsc::SyncSender<Job>,
    thread: JoinHandle<()>,
    counters: Arc<Counters>,
    /// The memory [`env_memory`] estimates for it, and its observation's size.
    memory: u64,
    observation_bytes: u64,
    /// When its owner's liveliness token was last seen (made counts as seen).
    owner_seen: Instant,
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
    /// Jobs queued or running, per client key.
    queued: HashMap<ClientKey, usize>,
    /// Request bytes held by queued jobs.
    queued_bytes: usize,
}

impl Table {
    /// The instances of `key`: how many, and their memory.
    fn load_of(&self, key: &ClientKey) -> (usize, u64) {
        let mine = self.workers.values().filter(|w| w.key.matches(key));
        mine.fold((0, 0), |(n, memory), w| (n + 1, memory + w.memory))
    }

    fn memory(&self) -> u64 {
        self.workers.values().map(|w| w.memory).sum()
    }
}

/// A job's share of the queue limits, given back when the job is answered or dropped.
struct Ticket {
    table: Arc<Mutex<Table>>,
    key: ClientKey,
    bytes: usize,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut table = lock(&self.table);
        table.queued_bytes -= self.bytes;
        if let Some(n) = table.queued.get_mut(&self.key) {
            *n -= 1;
            if *n == 0 {
                table.queued.remove(&self.key);
            }
        }
    }
}

/// The table of hosted env instances.
pub struct Host {
    table: Arc<Mutex<Table>>,
    limits: HostLimits,
    started: Instant,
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
        Self {
            table: Arc::default(),
            limits,
            started: Instant::now(),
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

    /// Makes an instance of `task` with `options` for the client with `key` (and liveliness id
    /// `owner`) and starts its worker; returns its handle and spec. Refused with `too_many_envs`
    /// at the instance limits and `too_large` beyond the memory and message limits.
    pub fn make(
        &self,
        task: &str,
        options: &EnvOptions,
        owner: Option<&str>,
        key: ClientKey,
    ) -> Result<(EnvId, EnvSpec), Error> {
        options.validate()?;
        let memory = env_memory(options);
        let observation_bytes = observation_bytes(options);
        if observation_bytes > self.limits.max_message_bytes as u64 {
            return Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "an observation of {} MiB would not fit in this server's {} MiB messages: \
                     use smaller images or stacks",
                    observation_bytes >> 20,
                    self.limits.max_message_bytes >> 20
                ),
            ));
        }
        // Checked before making (to spare making an env that cannot be kept) and again under the
        // lock at insertion, where it is exact.
        self.check_room(&lock(&self.table), options, memory, &key)?;
        let env = catch_unwind(|| fowm_envs::make_with(task, options)).map_err(|p| {
            Error::internal(format!("making {task:?} panicked: {}", panic_message(&p)))
        })??;
        let spec = env.spec().clone();
        let id = EnvId::random();
        let counters = Arc::new(Counters::default());
        counters.last_used_ms.store(self.now_ms(), Ordering::Relaxed);
        let (jobs, queue) = mpsc::sync_channel(self.limits.queue_per_env);
        let renders = options.obs != ObsMode::State;
        let thread = {
            let (counters, totals, gate) =
                (counters.clone(), self.totals.clone(), self.gate.clone());
            std::thread::Builder::new()
                .name(format!("env-{}", &id.to_string()[..8]))
                .spawn(move || {
                    let gate = Gate { gate: &gate, turn: key, renders };
                    serve_instance(id, env, queue, &counters, &totals, gate)
                })
                .map_err(|e| Error::internal(format!("cannot start a worker thread: {e}")))?
        };
        let mut table = lock(&self.table);
        if let Err(e) = self.check_room(&table, options, memory, &key) {
            counters.closing.store(true, Ordering::Relaxed);
            drop(jobs);
            return Err(e);
        }
        let owner = owner.map(str::to_owned);
        let worker = Worker {
            task: task.to_owned(),
            owner: owner.clone(),
            key,
            jobs,
            thread,
            counters,
            memory,
            observation_bytes,
            owner_seen: Instant::now(),
        };
        table.workers.insert(id, worker);
        drop(table);
        tracing::info!(env_id = %id, task, owner, memory_mib = memory >> 20, "made env");
        Ok((id, spec))
    }

    /// Whether one more instance costing `memory` fits the global and the client's limits.
    fn check_room(
        &self,
        table: &Table,
        options: &EnvOptions,
        memory: u64,
        key: &ClientKey,
    ) -> Result<(), Error> {
        let l = &self.limits;
        if table.workers.len() >= l.max_envs {
            return Err(Error::new(
                ErrorCode::TooManyEnvs,
                format!(
                    "this server already hosts its limit of {} envs (--max-envs); close some \
                     first",
                    l.max_envs
                ),
            ));
        }
        let (mine, my_memory) = table.load_of(key);
        if mine >= l.max_envs_per_client {
            return Err(Error::new(
                ErrorCode::TooManyEnvs,
                format!(
                    "this client already holds its limit of {} envs on this server \
                     (--max-envs-per-client); close some first",
                    l.max_envs_per_client
                ),
            ));
        }
        let used = table.memory();
        if used + memory > l.memory_budget {
            let left = l.memory_budget.saturating_sub(used);
            return Err(over_budget("the server", options, memory, left, l.memory_budget));
        }
        if my_memory + memory > l.client_memory_budget {
            let (left, budget) =
                (l.client_memory_budget.saturating_sub(my_memory), l.client_memory_budget);
            return Err(over_budget("this client", options, memory, left, budget));
        }
        Ok(())
    }

    /// Queues `job` for instance `id` if `caller` made it; any other id is answered at once with
    /// `unknown_env`, a full queue or the client's full share with `busy`.
    pub fn dispatch(&self, caller: &ClientKey, id: EnvId, job: Job) {
        let mut table = lock(&self.table);
        let mine = table.workers.get(&id).is_some_and(|w| w.key.matches(caller));
        if !mine {
            drop(table);
            return (job.reply)(Err(unknown_env(id)));
        }
        if job.op == EnvOp::Close {
            if let Err(e) = decode::<Empty>(&job.body, "close request") {
                drop(table);
                return (job.reply)(Err(e));
            }
            // Out of the table now: queued jobs are answered, the closer once the env is closed.
            let worker = table.workers.remove(&id).expect("checked");
            drop(table);
            *worker.counters.closer.lock().unwrap_or_else(|p| p.into_inner()) = Some(job.reply);
            worker.counters.closing.store(true, Ordering::Relaxed);
            return;
        }
        let queued = table.queued.get(caller).copied().unwrap_or(0);
        if queued >= self.limits.queued_per_client {
            drop(table);
            return (job.reply)(Err(busy(format!(
                "this client already has {queued} requests queued on this server; wait for \
                 their replies"
            ))));
        }
        if table.queued_bytes + job.body.len() > self.limits.queued_bytes {
            drop(table);
            return (job.reply)(Err(busy("the server's queues are full; retry shortly".into())));
        }
        *table.queued.entry(*caller).or_default() += 1;
        table.queued_bytes += job.body.len();
        let worker = &table.workers[&id];
        worker.counters.last_used_ms.store(self.now_ms(), Ordering::Relaxed);
        let jobs = worker.jobs.clone();
        drop(table);
        let ticket = Ticket { table: self.table.clone(), key: *caller, bytes: job.body.len() };
        let reply = job.reply;
        let job = Job {
            reply: Box::new(move |result| {
                drop(ticket);
                reply(result)
            }),
            ..job
        };
        match jobs.try_send(job) {
            Ok(()) => {}
            Err(mpsc::TrySendError::Full(job)) => (job.reply)(Err(busy(format!(
                "env {id} already has {} requests queued; wait for their replies",
                self.limits.queue_per_env
            )))),
            Err(mpsc::TrySendError::Disconnected(job)) => (job.reply)(Err(unknown_env(id))),
        }
    }

    /// Runs a batch: each item goes to its instance's worker at once, so that the instances step
    /// in parallel; `reply` gets the encoded `batch` reply when the last item is done. A batch
    /// whose reply would exceed the message limit is refused whole with `too_large`.
    pub fn dispatch_batch(
        &self,
        caller: &ClientKey,
        body: &[u8],
        reply: ReplyFn,
        deadline: Option<Instant>,
        number: u64,
    ) {
        let request: BatchRequest = match decode(body, "batch request") {
            Ok(request) => request,
            Err(e) => return reply(Err(e)),
        };
        if let Err(e) = check_batch(&request.items) {
            return reply(Err(e));
        }
        let reply_bytes: u64 = {
            let table = lock(&self.table);
            let bytes = |id| table.workers.get(id).map_or(0, |w| w.observation_bytes);
            request.items.iter().map(|item| bytes(&item.env_id)).sum()
        };
        if reply_bytes > self.limits.max_message_bytes as u64 {
            return reply(Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "the reply to this batch would hold about {} MiB of observations, more than \
                     this server's {} MiB messages: split it",
                    reply_bytes >> 20,
                    self.limits.max_message_bytes >> 20
                ),
            )));
        }
        let n = request.items.len();
        if n == 0 {
            return reply(Ok(encode_batch_reply(&[])));
        }
        let gather = Arc::new(Gather {
            results: Mutex::new(vec![None; n]),
            left: AtomicU64::new(n as u64),
            reply: Mutex::new(Some(reply)),
        });
        for (index, item) in request.items.into_iter().enumerate() {
            let (op, body) = match item.op {
                BatchOp::Reset => (EnvOp::Reset, encode(&ResetRequest { seed: item.seed })),
                BatchOp::Step => {
                    let action = item.action.expect("check_batch saw an action");
                    (EnvOp::Step, encode(&StepRequest { action, autoreset: item.autoreset }))
                }
            };
            let gather = gather.clone();
            let reply = Box::new(move |result| gather.put(index, result));
            let job = Job { op, body, reply, deadline, request: number };
            self.dispatch(caller, item.env_id, job);
        }
    }

    /// Number of hosted instances.
    pub fn len(&self) -> usize {
        lock(&self.table).workers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The counters of `caller`'s instances (of every instance with `all`), by id.
    pub fn status(&self, caller: Option<&ClientKey>, all: bool) -> Vec<EnvStatus> {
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
                    crashed: c.crashed.load(Ordering::Relaxed),
                }
            })
            .collect();
        list.sort_by_key(|e| e.env_id);
        list
    }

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
        let now = Instant::now();
        {
            let mut table = lock(&self.table);
            for worker in table.workers.values_mut() {
                if worker.owner.as_ref().is_some_and(|o| alive.contains(o)) {
                    worker.owner_seen = now;
                }
            }
        }
        let grace = self.limits.reap_grace;
        self.reap(
            |w| w.owner.is_some() && now.duration_since(w.owner_seen) > grace,
            "its client went away",
        )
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
        self.started.elapsed().as_millis() as u64
    }
}

/// What a worker needs to take a render slot.
struct Gate<'a> {
    gate: &'a RenderGate,
    turn: ClientKey,
    /// Whether resets and steps render (rgb observations); renders always do.
    renders: bool,
}

impl Gate<'_> {
    fn enter(&self, op: EnvOp) -> Option<crate::gate::Slot<'_>> {
        let renders = match op {
            EnvOp::Render => true,
            EnvOp::Reset | EnvOp::Step => self.renders,
            _ => false,
        };
        renders.then(|| self.gate.enter(self.turn))
    }
}

fn unknown_env(id: EnvId) -> Error {
    Error::new(ErrorCode::UnknownEnv, format!("no env with id {id} of yours on this server"))
}

fn busy(message: String) -> Error {
    Error::new(ErrorCode::Busy, message)
}

/// A batch is at most `BatchRequest::MAX_ITEMS` items of distinct instances; a step carries an
/// action and a reset none.
fn check_batch(items: &[BatchItem]) -> Result<(), Error> {
    if items.len() > BatchRequest::MAX_ITEMS {
        return Err(Error::bad_request(format!(
            "a batch holds at most {} items, this one {}",
            BatchRequest::MAX_ITEMS,
            items.len()
        )));
    }
    let mut seen = HashSet::with_capacity(items.len());
    for (index, item) in items.iter().enumerate() {
        if !seen.insert(item.env_id) {
            return Err(Error::bad_request(format!(
                "batch item {index}: env {} appears twice",
                item.env_id
            )));
        }
        match (item.op, &item.action) {
            (BatchOp::Step, None) => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: a step needs an action"
                )))
            }
            (BatchOp::Reset, Some(_)) => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: a reset takes no action"
                )))
            }
            (BatchOp::Reset, None) if item.autoreset => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: autoreset is for steps"
                )))
            }
            _ => {}
        }
    }
    Ok(())
}

/// One batch item's encoded result, or its error.
type ItemResult = Result<Vec<u8>, Error>;

/// Collects a batch's results as its items finish, and replies once all have.
struct Gather {
    results: Mutex<Vec<Option<ItemResult>>>,
    left: AtomicU64,
    reply: Mutex<Option<ReplyFn>>,
}

impl Gather {
    fn put(&self, index: usize, result: ItemResult) {
        self.results.lock().unwrap_or_else(|p| p.into_inner())[index] = Some(result);
        if self.left.fetch_sub(1, Ordering::AcqRel) == 1 {
            let results: Vec<_> =
                std::mem::take(&mut *self.results.lock().unwrap_or_else(|p| p.into_inner()))
                    .into_iter()
                    .flatten()
                    .collect();
            if let Some(reply) = self.reply.lock().unwrap_or_else(|p| p.into_inner()).take() {
                reply(Ok(encode_batch_reply(&results)));
            }
        }
    }
}

/// The worker loop of one instance: runs its jobs in order until every sender is gone (closed,
/// reaped or shut down), then closes the env and answers the closer.
fn serve_instance(
    id: EnvId,
    mut env: Box<dyn Env>,
    queue: mpsc::Receiver<Job>,
    counters: &Counters,
    totals: &Totals,
    gate: Gate,
) {
    let mut crashed: Option<String> = None;
    // The number of the last numbered job that ran, and its result.
    let mut last: Option<(u64, Result<Vec<u8>, Error>)> = None;
    loop {
        if counters.closing.load(Ordering::Relaxed) {
            // Answer what is still queued, without running it.
            for job in queue.try_iter() {
                (job.reply)(Err(unknown_env(id)));
            }
            break;
        }
        let job = match queue.recv_timeout(Duration::from_millis(50)) {
            Ok(job) => job,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let op = job.op;
        if let Some((_, result)) =
            last.as_ref().filter(|(n, _)| job.request != 0 && *n == job.request)
        {
            tracing::debug!(env_id = %id, op = op.as_str(), request = job.request, "repeated request");
            (job.reply)(result.clone());
            continue;
        }
        if job.deadline.is_some_and(|d| Instant::now() > d) {
            (job.reply)(Err(Error::new(
                ErrorCode::Timeout,
                format!("dropped {} for env {id}: its client stopped waiting", op.as_str()),
            )));
            continue;
        }
        let result = match &crashed {
            Some(why) => Err(Error::internal(format!(
                "env {id} crashed earlier ({why}); close it and make a new one"
            ))),
            None => {
                let _slot = gate.enter(op);
                match catch_unwind(AssertUnwindSafe(|| {
                    handle(env.as_mut(), op, &job.body, counters)
                })) {
                    Ok(result) => result,
                    Err(panic) => {
                        let why = panic_message(&panic);
                        tracing::error!(env_id = %id, op = op.as_str(), "env panicked: {why}");
                        crashed = Some(why.clone());
                        counters.crashed.store(true, Ordering::Relaxed);
                        Err(Error::internal(format!(
                            "env {id} panicked during {}: {why}",
                            op.as_str()
                        )))
                    }
                }
            }
        };
        match (&result, op) {
            (Err(e), _) => {
                counters.errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(env_id = %id, op = op.as_str(), "error reply: {e}");
            }
            (Ok(_), EnvOp::Step) => {
                counters.steps.fetch_add(1, Ordering::Relaxed);
                totals.steps.fetch_add(1, Ordering::Relaxed);
            }
            (Ok(_), EnvOp::Reset) => {
                counters.resets.fetch_add(1, Ordering::Relaxed);
            }
            _ => {}
        }
        if job.request != 0 {
            last = Some((job.request, result.clone()));
        }
        (job.reply)(result);
    }
    let closed = match catch_unwind(AssertUnwindSafe(|| env.close())) {
        Ok(result) => result.map(|()| encode(&Empty {})),
        Err(panic) => Err(Error::internal(format!("closing panicked: {}", panic_message(&panic)))),
    };
    if let Some(reply) = counters.closer.lock().unwrap_or_else(|p| p.into_inner()).take() {
        reply(closed);
    }
    tracing::info!(env_id = %id, "closed env");
}

/// Decodes one request body, runs it on `env` and encodes the reply (an autoreset's reset counts
/// in `counters`).
fn handle(
    env: &mut dyn Env,
    op: EnvOp,
    body: &[u8],
    counters: &Counters,
) -> Result<Vec<u8>, Error> {
    match op {
        EnvOp::Reset => {
            let request: ResetRequest = decode(body, "reset request")?;
            Ok(encode(&env.reset(request.seed)?))
        }
        EnvOp::Step => {
            let request: StepRequest = decode(body, "step request")?;
            let action = action_values(&request)?;
            let mut outcome = env.step(&action)?;
            if request.autoreset && (outcome.terminated || outcome.truncated) {
                outcome.reset = Some(env.reset(None)?);
                counters.resets.fetch_add(1, Ordering::Relaxed);
            }
            Ok(encode(&outcome))
        }
        EnvOp::Spec => {
            decode::<Empty>(body, "spec request")?;
            Ok(encode(env.spec()))
        }
        EnvOp::Render => {
            let request: RenderRequest = decode(body, "render request")?;
            let max = EnvOptions::MAX_IMAGE_SIZE;
            if !(1..=max).contains(&request.size) {
                return Err(Error::bad_request(format!(
                    "size = {} is out of range 1..={max}",
                    request.size
                )));
            }
            Ok(encode(&RenderReply { rgb: env.render(request.size)? }))
        }
        EnvOp::Expert => {
            decode::<Empty>(body, "expert request")?;
            Ok(encode(&ExpertReply { action: Array::from_f32(env.expert_action()?) }))
        }
        EnvOp::Estop => {
            decode::<Empty>(body, "estop request")?;
            env.emergency_stop()?;
            Ok(encode(&Empty {}))
        }
        EnvOp::Close => unreachable!("close is not a queued job"),
    }
}

/// The action of a step request as f32 values; it must be a 1-D float array.
fn action_values(request: &StepRequest) -> Result<Vec<f32>, Error> {
    let action = &request.action;
    if action.shape().len() != 1 {
        return Err(Error::invalid_action(format!(
            "action must be 1-D, got shape {:?}",
            action.shape()
        )));
    }
    match action.data() {
        ArrayData::Float32(v) => Ok(v.clone()),
        ArrayData::Float64(v) => Ok(v.iter().map(|&x| x as f32).collect()),
        ArrayData::Uint8(_) => {
            Err(Error::invalid_action("action must be float32 or float64, got uint8"))
        }
    }
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use fowm_proto::{Array, StepOutcome};
    use std::sync::mpsc::Receiver;

    type Reply = Receiver<Result<Vec<u8>, Error>>;

    fn job(op: EnvOp, body: Vec<u8>) -> (Job, Reply) {
        let (tx, rx) = mpsc::channel();
        let reply = Box::new(move |r| tx.send(r).unwrap());
        (Job { op, body, reply, deadline: None, request: 0 }, rx)
    }

    fn run(
        host: &Host,
        key: &ClientKey,
        id: EnvId,
        op: EnvOp,
        body: Vec<u8>,
    ) -> Result<Vec<u8>, Error> {
        let (job, rx) = job(op, body);
        host.dispatch(key, id, job);
        rx.recv().unwrap()
    }

    fn make(host: &Host, key: ClientKey) -> EnvId {
        host.make("xarm/reach", &EnvOptions::default(), None, key).unwrap().0
    }

    fn step_body(action: Vec<f32>) -> Vec<u8> {
        encode(&StepRequest::new(Array::from_f32(action)))
    }

    #[test]
    fn instances_step_independently_and_close() {
        let (host, key) = (Host::default(), ClientKey::random());
        let (a, spec) = host.make("xarm/reach", &EnvOptions::default(), None, key).unwrap();
        let b = make(&host, key);
        assert_ne!(a, b);
        assert_eq!(spec.task, "xarm/reach");
        run(&host, &key, a, EnvOp::Reset, encode(&ResetRequest { seed: Some(1) })).unwrap();
        // Errors on one instance leave the other untouched.
        let err = run(&host, &key, b, EnvOp::Step, step_body(vec![0.0; 3])).unwrap_err();
        assert_eq!(err.code, ErrorCode::EpisodeOver);
        let err = run(&host, &key, a, EnvOp::Step, b"\xc1garbage".to_vec()).unwrap_err();
        assert_eq!(err.code, ErrorCode::BadRequest);
        let reply = run(&host, &key, a, EnvOp::Step, step_body(vec![0.1, 0.0, 0.0])).unwrap();
        let step: StepOutcome = decode(&reply, "step").unwrap();
        assert!(step.reward < 0.0);
        run(&host, &key, a, EnvOp::Close, vec![]).unwrap();
        let err = run(&host, &key, a, EnvOp::Spec, vec![]).unwrap_err();
        assert_eq!(err.code, ErrorCode::UnknownEnv);
        assert_eq!(
            host.status(Some(&key), false).iter().map(|e| e.env_id).collect::<Vec<_>>(),
            [b]
        );
        assert_eq!(host.shutdown(Duration::from_secs(5)), 0);
        assert!(host.is_empty());
    }

    #[test]
    fn a_repeated_request_gets_the_first_reply_without_the_env_running_again() {
        let (host, key) = (Host::default(), ClientKey::random());
        let id = make(&host, key);
        let numbered = |op, body, number| {
            let (mut job, reply) = job(op, body);
            job.request = number;
            host.dispatch(&key, id, job);
            reply.recv().unwrap()
        };
        let steps = || host.status(Some(&key), false)[0].steps;
        numbered(EnvOp::Reset, encode(&ResetRequest { seed: Some(3) }), 7).unwrap();
        let action = || step_body(vec![0.5, 0.0, 0.0]);
        let first = numbered(EnvOp::Step, action(), 8).unwrap();
        // The reply to 8 was lost: 8 again is answered with it, and the arm does not move twice.
        assert_eq!(numbered(EnvOp::Step, action(), 8).unwrap(), first);
        assert_eq!(steps(), 1);
        let next = numbered(EnvOp::Step, action(), 9).unwrap();
        assert_ne!(next, first, "a new number runs");
        assert_eq!(steps(), 2);
        // An error reply is repeated too; unnumbered requests always run.
        let bad = numbered(EnvOp::Step, step_body(vec![f32::NAN; 3]), 10).unwrap_err();
        assert_eq!(numbered(EnvOp::Step, action(), 10).unwrap_err(), bad);
        numbered(EnvOp::Step, action(), 0).unwrap();
        numbered(EnvOp::Step, action(), 0).unwrap();
        assert_eq!(steps(), 4);
        // Only the last number is kept: an older one runs again.
        numbered(EnvOp::Step, action(), 9).unwrap();
        assert_eq!(steps(), 5);
    }

    #[test]
    fn an_env_answers_only_the_key_that_made_it() {
        let host = Host::default();
        let (victim, attacker) = (ClientKey::random(), ClientKey::random());
        let id = make(&host, victim);
        run(&host, &victim, id, EnvOp::Reset, encode(&ResetRequest { seed: Some(3) })).unwrap();
        for op in [
            EnvOp::Reset,
            EnvOp::Step,
            EnvOp::Spec,
            EnvOp::Render,
            EnvOp::Expert,
            EnvOp::Estop,
            EnvOp::Close,
        ] {
            let body = match op {
                EnvOp::Step => step_body(vec![1.0; 3]),
                _ => encode(&Empty {}),
            };
            let err = run(&host, &attacker, id, op, body).unwrap_err();
            assert_eq!(err.code, ErrorCode::UnknownEnv, "{op:?}");
        }
        // Batches check every item; status shows only the caller's envs.
        let reply = batch(&host, &attacker, vec![BatchItem::reset(id, None)]).unwrap();
        assert_eq!(reply.results[0].error.as_ref().unwrap().code, ErrorCode::UnknownEnv);
        assert!(host.status(Some(&attacker), false).is_empty());
        assert_eq!(host.status(Some(&victim), false).len(), 1);
        assert_eq!(host.status(None, true).len(), 1);
        // The victim's episode is untouched: still at its first step.
        let status = &host.status(Some(&victim), false)[0];
        assert_eq!((status.resets, status.steps), (1, 0));
        run(&host, &victim, id, EnvOp::Step, step_body(vec![0.0; 3])).unwrap();
    }

    #[test]
    fn unknown_tasks_and_bad_action_dtypes_are_named() {
        let (host, key) = (Host::default(), ClientKey::random());
        let err = host.make("xarm/dance", &EnvOptions::default(), None, key).unwrap_err();
        assert_eq!(err.code, ErrorCode::UnknownTask);
        assert!(err.message.contains("xarm/reach"), "{}", err.message);
        let id = make(&host, key);
        run(&host, &key, id, EnvOp::Reset, vec![]).unwrap();
        let u8_action = Array::from_u8(vec![3], vec![0, 0, 0]).unwrap();
        let err =
            run(&host, &key, id, EnvOp::Step, encode(&StepRequest::new(u8_action))).unwrap_err();
        assert_eq!(err.code, ErrorCode::InvalidAction);
        assert!(err.message.contains("uint8"), "{}", err.message);
    }

    fn batch(
        host: &Host,
        key: &ClientKey,
        items: Vec<BatchItem>,
    ) -> Result<fowm_proto::BatchReply, Error> {
        let (tx, rx) = mpsc::channel();
        let reply = Box::new(move |r| tx.send(r).unwrap());
        host.dispatch_batch(key, &encode(&BatchRequest { items }), reply, None, 0);
        rx.recv().unwrap().and_then(|bytes| decode(&bytes, "batch reply"))
    }

    #[test]
    fn instance_limits_are_enforced_and_closing_makes_room() {
        let limits = HostLimits { max_envs: 3, max_envs_per_client: 2, ..HostLimits::default() };
        let host = Host::new(limits);
        let (me, other) = (ClientKey::random(), ClientKey::random());
        let a = make(&host, me);
        make(&host, me);
        let err = host.make("xarm/reach", &EnvOptions::default(), None, me).unwrap_err();
        assert_eq!(err.code, ErrorCode::TooManyEnvs);
        assert!(err.message.contains("--max-envs-per-client"), "{}", err.message);
        make(&host, other);
        let err = host.make("xarm/reach", &EnvOptions::default(), None, other).unwrap_err();
        assert!(err.message.contains("limit of 3 envs"), "{}", err.message);
        run(&host, &me, a, EnvOp::Close, vec![]).unwrap();
        make(&host, other);
    }

    #[test]
    fn make_options_are_priced_against_the_memory_budgets() {
        let limits = HostLimits {
            memory_budget: 512 << 20,
            client_memory_budget: 200 << 20,
            max_message_bytes: 32 << 20,
            ..HostLimits::default()
        };
        let host = Host::new(limits);
        let key = ClientKey::random();
        let big = EnvOptions {
            obs: ObsMode::Rgb,
            image_size: 1024,
            frame_stack: 16,
            ..EnvOptions::default()
        };
        let err = host.make("xarm/reach", &big, None, key).unwrap_err();
        assert_eq!(err.code, ErrorCode::TooLarge);
        assert!(err.message.contains("32 MiB messages"), "{}", err.message);
        let medium = EnvOptions {
            obs: ObsMode::Rgb,
            image_size: 1024,
            frame_stack: 4,
            ..EnvOptions::default()
        };
        let made: Vec<_> = (0..8).map(|_| host.make("xarm/reach", &medium, None, key)).collect();
        let refused = made.iter().position(|m| m.is_err()).expect("the client's budget ends");
        let err = made[refused].as_ref().unwrap_err();
        assert_eq!(err.code, ErrorCode::TooLarge);
        assert!(
            err.message.contains("this client has") && err.message.contains("200 MiB"),
            "{}",
            err.message
        );
        assert!((2..=8).contains(&refused), "{refused}");
    }

    #[test]
    fn batches_match_single_requests_and_report_errors_per_item() {
        let (host, key) = (Host::default(), ClientKey::random());
        let ids: Vec<EnvId> = (0..3).map(|_| make(&host, key)).collect();
        let single = make(&host, key);
        let reply =
            batch(&host, &key, ids.iter().map(|&id| BatchItem::reset(id, Some(5))).collect())
                .unwrap();
        let first: fowm_proto::ResetOutcome = decode(
            &run(&host, &key, single, EnvOp::Reset, encode(&ResetRequest { seed: Some(5) }))
                .unwrap(),
            "reset",
        )
        .unwrap();
        for result in &reply.results {
            assert_eq!(result.ok.as_ref().unwrap().obs, first.obs);
        }
        let action = Array::from_f32(vec![0.3, -0.2, 0.1]);
        let mut items: Vec<BatchItem> =
            ids.iter().map(|&id| BatchItem::step(id, action.clone())).collect();
        items.push(BatchItem::step(EnvId::random(), action.clone()));
        let reply = batch(&host, &key, items).unwrap();
        let expected: StepOutcome = decode(
            &run(&host, &key, single, EnvOp::Step, encode(&StepRequest::new(action))).unwrap(),
            "step",
        )
        .unwrap();
        for result in &reply.results[..3] {
            let ok = result.ok.as_ref().unwrap();
            assert_eq!(
                (&ok.obs, ok.reward, &ok.info),
                (&expected.obs, expected.reward, &expected.info)
            );
        }
        assert_eq!(reply.results[3].error.as_ref().unwrap().code, ErrorCode::UnknownEnv);
        assert!(batch(&host, &key, vec![]).unwrap().results.is_empty());
        let twice = vec![BatchItem::reset(ids[0], None), BatchItem::reset(ids[0], None)];
        assert!(batch(&host, &key, twice).unwrap_err().message.contains("twice"));
        let no_action =
            BatchItem { action: None, ..BatchItem::step(ids[0], Array::from_f32(vec![0.0])) };
        assert!(batch(&host, &key, vec![no_action])
            .unwrap_err()
            .message
            .contains("needs an action"));
        let status = host.status(Some(&key), false);
        assert_eq!(status.iter().map(|e| e.steps).sum::<u64>(), 4);
        assert_eq!(host.total_steps(), 4);
    }

    #[test]
    fn autoreset_steps_reset_in_the_same_item_when_the_episode_ends() {
        let (host, key) = (Host::default(), ClientKey::random());
        let (id, twin) = (make(&host, key), make(&host, key));
        for env in [id, twin] {
            run(&host, &key, env, EnvOp::Reset, encode(&ResetRequest { seed: Some(3) })).unwrap();
        }
        let action = Array::from_f32(vec![0.2, 0.0, -0.1]);
        for t in 1..=50 {
            let item = BatchItem::step_autoreset(id, action.clone());
            let ok = batch(&host, &key, vec![item]).unwrap().results[0].ok.clone().unwrap();
            let plain: StepOutcome = decode(
                &run(&host, &key, twin, EnvOp::Step, encode(&StepRequest::new(action.clone())))
                    .unwrap(),
                "step",
            )
            .unwrap();
            assert_eq!((&ok.obs, ok.reward, ok.truncated), (&plain.obs, plain.reward, t == 50));
            assert_eq!(ok.reset.is_some(), t == 50, "a reset only after the ending step");
        }
        // The env is in a new episode: it steps on, and the reset counted.
        batch(&host, &key, vec![BatchItem::step(id, action.clone())]).unwrap().results[0]
            .ok
            .as_ref()
            .unwrap();
        assert_eq!(
            host.status(Some(&key), false).iter().find(|e| e.env_id == id).unwrap().resets,
            2
        );
        let reset_with_autoreset = BatchItem { autoreset: true, ..BatchItem::reset(id, None) };
        let err = batch(&host, &key, vec![reset_with_autoreset]).unwrap_err();
        assert!(err.message.contains("autoreset is for steps"), "{err}");
    }

    #[test]
    fn queues_are_bounded_and_cancelled_on_close() {
        let limits = HostLimits { queue_per_env: 2, queued_per_client: 5, ..HostLimits::default() };
        let host = Host::new(limits);
        let key = ClientKey::random();
        let id = host
            .make(
                "xarm/reach",
                &EnvOptions { obs: ObsMode::Rgb, ..EnvOptions::default() },
                None,
                key,
            )
            .unwrap()
            .0;
        // Slow work: large renders; the first runs, two wait, the rest are refused.
        let render = encode(&RenderRequest { size: 1024 });
        let replies: Vec<Reply> = (0..6)
            .map(|_| {
                let (job, rx) = job(EnvOp::Render, render.clone());
                host.dispatch(&key, id, job);
                rx
            })
            .collect();
        let (close, closed) = job(EnvOp::Close, vec![]);
        host.dispatch(&key, id, close);
        let results: Vec<Result<Vec<u8>, Error>> =
            replies.iter().map(|r| r.recv().unwrap()).collect();
        let codes: Vec<Option<ErrorCode>> =
            results.iter().map(|r| r.as_ref().err().map(|e| e.code)).collect();
        let busy = codes.iter().filter(|c| **c == Some(ErrorCode::Busy)).count();
        let cancelled = codes.iter().filter(|c| **c == Some(ErrorCode::UnknownEnv)).count();
        assert!(busy >= 2, "{codes:?}");
        assert!(cancelled >= 1, "queued work after close is answered, not run: {codes:?}");
        closed.recv().unwrap().unwrap();
        assert!(host.is_empty());
        // Every ticket was given back.
        let table = lock(&host.table);
        assert!(table.queued.is_empty() && table.queued_bytes == 0);
    }

    #[test]
    fn shutdown_answers_queued_work_and_leaves_a_stuck_worker_at_its_deadline() {
        let host = Host::new(HostLimits::default());
        let key = ClientKey::random();
        let id = make(&host, key);
        // A job whose reply blocks its worker until released: a stuck env.
        let (release, held) = mpsc::channel::<()>();
        let (began, running) = mpsc::channel();
        let stuck = Job {
            op: EnvOp::Reset,
            body: encode(&ResetRequest { seed: Some(0) }),
            reply: Box::new(move |_| {
                began.send(()).unwrap();
                let _ = held.recv();
            }),
            deadline: None,
            request: 0,
        };
        host.dispatch(&key, id, stuck);
        running.recv().unwrap();
        let (queued, queued_reply) = job(EnvOp::Step, step_body(vec![0.0; 3]));
        host.dispatch(&key, id, queued);
        // Without the deadline this would wait for the stuck worker forever.
        assert_eq!(host.shutdown(Duration::from_millis(100)), 1);
        release.send(()).unwrap();
        let answer = queued_reply.recv_timeout(Duration::from_secs(10)).unwrap();
        assert_eq!(answer.unwrap_err().code, ErrorCode::UnknownEnv);
    }

    #[test]
    fn work_past_its_clients_deadline_is_dropped() {
        let (host, key) = (Host::default(), ClientKey::random());
        let id = make(&host, key);
        let (mut late, rx) = job(EnvOp::Reset, encode(&ResetRequest { seed: None }));
        late.deadline = Some(Instant::now() - Duration::from_millis(1));
        host.dispatch(&key, id, late);
        assert_eq!(rx.recv().unwrap().unwrap_err().code, ErrorCode::Timeout);
        assert_eq!(host.status(Some(&key), false)[0].resets, 0);
    }

    #[test]
    fn idle_and_orphaned_instances_are_reaped_after_the_grace() {
        let limits = HostLimits {
            idle_timeout: Some(Duration::from_millis(600)),
            reap_grace: Duration::from_millis(200),
            ..HostLimits::default()
        };
        let host = Host::new(limits);
        let key = ClientKey::random();
        let make_for =
            |owner| host.make("xarm/reach", &EnvOptions::default(), Some(owner), key).unwrap().0;
        let (mine, ghost, theirs) = (make_for("me"), make_for("never-existed"), make_for("them"));
        let alive = |ids: &[&str]| ids.iter().map(|s| s.to_string()).collect::<HashSet<_>>();
        // Within the grace nothing is reaped, even for owners not seen.
        assert!(host.reap_absent_owners(&alive(&["them"])).is_empty());
        std::thread::sleep(Duration::from_millis(300));
        let mut reaped = host.reap_absent_owners(&alive(&["them"]));
        reaped.sort();
        let mut expected = vec![mine, ghost];
        expected.sort();
        assert_eq!(reaped, expected);
        assert_eq!(
            run(&host, &key, mine, EnvOp::Spec, vec![]).unwrap_err().code,
            ErrorCode::UnknownEnv
        );
        assert!(host.reap_idle().is_empty(), "used recently");
        std::thread::sleep(Duration::from_millis(700));
        assert_eq!(host.reap_idle(), vec![theirs]);
        assert!(host.is_empty());
        assert_eq!(host.total_reaped(), 3);
    }
}
