//! The env instances a server hosts: one worker thread per instance, each isolated from the others.
//!
//! A request for an instance becomes a [`Job`] on that instance's queue; its worker decodes the body,
//! runs the env and hands the encoded reply (or error) to the job's reply function. A panic inside an
//! env is caught: that request gets an `internal` error, the instance is marked crashed (every later
//! request but `close` gets the same error), and every other instance carries on.
//!
//! The host also keeps each instance's counters, enforces the instance limit, fans a batch out to
//! its instances' workers (their renders then meet in one render batch), and reaps instances that
//! are idle too long or whose client went away.

use fowm_envs::{ArrayData, Env, EnvOptions, EnvSpec, Error, ErrorCode};
use fowm_proto::{
    decode, encode, encode_batch_reply, Array, BatchItem, BatchOp, BatchRequest, Empty, EnvOp,
    EnvStatus, ExpertReply, RenderReply, RenderRequest, ResetRequest, StepRequest,
};
use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Where a job's result goes: the encoded reply body, or the error to reply with.
pub type ReplyFn = Box<dyn FnOnce(Result<Vec<u8>, Error>) + Send>;

/// One request for one env instance.
pub struct Job {
    pub op: EnvOp,
    pub body: Vec<u8>,
    pub reply: ReplyFn,
}

/// How many instances a host keeps, and for how long.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HostLimits {
    /// `make` beyond this many live instances is refused with `too_many_envs`.
    pub max_envs: usize,
    /// Instances without a request for this long are closed; `None`: never.
    pub idle_timeout: Option<Duration>,
}

impl Default for HostLimits {
    fn default() -> Self {
        Self { max_envs: 256, idle_timeout: Some(Duration::from_secs(3600)) }
    }
}

/// What an instance's worker counts; shared with the host for `status`.
struct Counters {
    resets: AtomicU64,
    steps: AtomicU64,
    errors: AtomicU64,
    /// Milliseconds since the host started, at the instance's last request.
    last_used_ms: AtomicU64,
    crashed: AtomicBool,
}

struct Worker {
    task: String,
    owner: Option<String>,
    jobs: mpsc::Sender<Job>,
    thread: JoinHandle<()>,
    counters: Arc<Counters>,
}

/// Counters of the whole host, closed instances included.
#[derive(Default)]
struct Totals {
    steps: AtomicU64,
    reaped: AtomicU64,
}

/// The table of hosted env instances.
pub struct Host {
    workers: Mutex<HashMap<u64, Worker>>,
    next_id: AtomicU64,
    limits: HostLimits,
    started: Instant,
    totals: Arc<Totals>,
}

impl Default for Host {
    fn default() -> Self {
        Self::new(HostLimits::default())
    }
}

impl Host {
    pub fn new(limits: HostLimits) -> Self {
        Self {
            workers: Mutex::default(),
            next_id: AtomicU64::new(0),
            limits,
            started: Instant::now(),
            totals: Arc::default(),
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

    /// Makes an instance of `task` with `options` for `owner` and starts its worker; returns its
    /// id and spec. Refused with `too_many_envs` at the instance limit.
    pub fn make(
        &self,
        task: &str,
        options: &EnvOptions,
        owner: Option<&str>,
    ) -> Result<(u64, EnvSpec), Error> {
        self.check_room()?;
        let env = catch_unwind(|| fowm_envs::make_with(task, options)).map_err(|p| {
            Error::internal(format!("making {task:?} panicked: {}", panic_message(&p)))
        })??;
        let spec = env.spec().clone();
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        let counters = Arc::new(Counters {
            resets: AtomicU64::new(0),
            steps: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            last_used_ms: AtomicU64::new(self.now_ms()),
            crashed: AtomicBool::new(false),
        });
        let (jobs, queue) = mpsc::channel();
        let thread = {
            let (counters, totals) = (counters.clone(), self.totals.clone());
            std::thread::Builder::new()
                .name(format!("env-{id}"))
                .spawn(move || serve_instance(id, env, queue, &counters, &totals))
                .map_err(|e| Error::internal(format!("cannot start a worker thread: {e}")))?
        };
        let mut workers = self.lock();
        // Checked again under the lock, where it is exact (the check above only spares making an
        // env that cannot be kept).
        if workers.len() >= self.limits.max_envs {
            drop(jobs);
            return Err(self.too_many());
        }
        let owner = owner.map(str::to_owned);
        workers.insert(
            id,
            Worker { task: task.to_owned(), owner: owner.clone(), jobs, thread, counters },
        );
        drop(workers);
        tracing::info!(env_id = id, task, owner, "made env");
        Ok((id, spec))
    }

    fn check_room(&self) -> Result<(), Error> {
        if self.len() >= self.limits.max_envs {
            return Err(self.too_many());
        }
        Ok(())
    }

    fn too_many(&self) -> Error {
        Error::new(
            ErrorCode::TooManyEnvs,
            format!(
                "this server already hosts its limit of {} envs (--max-envs); close some first",
                self.limits.max_envs
            ),
        )
    }

    /// Queues `job` for instance `id`; an unknown id is answered at once with `unknown_env`.
    pub fn dispatch(&self, id: u64, job: Job) {
        let mut workers = self.lock();
        let jobs = match job.op {
            // A close takes the instance out of the table; its worker ends after replying.
            EnvOp::Close => workers.remove(&id).map(|w| w.jobs),
            _ => workers.get(&id).map(|w| {
                w.counters.last_used_ms.store(self.now_ms(), Ordering::Relaxed);
                w.jobs.clone()
            }),
        };
        drop(workers);
        match jobs {
            Some(jobs) => {
                if let Err(mpsc::SendError(job)) = jobs.send(job) {
                    (job.reply)(Err(Error::internal(format!("env {id}'s worker has stopped"))));
                }
            }
            None => (job.reply)(Err(unknown_env(id))),
        }
    }

    /// Runs a batch: each item goes to its instance's worker at once, so that the instances step
    /// in parallel; `reply` gets the encoded `batch` reply when the last item is done.
    pub fn dispatch_batch(&self, body: &[u8], reply: ReplyFn) {
        let request: BatchRequest = match decode(body, "batch request") {
            Ok(request) => request,
            Err(e) => return reply(Err(e)),
        };
        if let Err(e) = check_batch(&request.items) {
            return reply(Err(e));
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
                    (EnvOp::Step, encode(&StepRequest { action }))
                }
            };
            let gather = gather.clone();
            self.dispatch(
                item.env_id,
                Job { op, body, reply: Box::new(move |result| gather.put(index, result)) },
            );
        }
    }

    /// Number of hosted instances.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Each instance's counters, by id.
    pub fn status(&self) -> Vec<EnvStatus> {
        let now = self.now_ms();
        let mut list: Vec<EnvStatus> = self
            .lock()
            .iter()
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
    pub fn reap_idle(&self) -> Vec<u64> {
        let Some(timeout) = self.limits.idle_timeout else { return Vec::new() };
        let now = self.now_ms();
        let limit = timeout.as_millis() as u64;
        self.reap(
            |_, w| now.saturating_sub(w.counters.last_used_ms.load(Ordering::Relaxed)) > limit,
            "idle",
        )
    }

    /// Closes the instances `owner` made; returns their ids.
    pub fn reap_owner(&self, owner: &str) -> Vec<u64> {
        self.reap(|_, w| w.owner.as_deref() == Some(owner), "its client went away")
    }

    fn reap(&self, doomed: impl Fn(u64, &Worker) -> bool, why: &str) -> Vec<u64> {
        let mut workers = self.lock();
        let ids: Vec<u64> =
            workers.iter().filter(|(&id, w)| doomed(id, w)).map(|(&id, _)| id).collect();
        let reaped: Vec<Worker> = ids.iter().filter_map(|id| workers.remove(id)).collect();
        drop(workers);
        for (id, worker) in ids.iter().zip(reaped) {
            tracing::info!(env_id = id, task = worker.task, "closing env: {why}");
            let _ = worker.jobs.send(Job {
                op: EnvOp::Close,
                body: Vec::new(),
                reply: Box::new(|_| {}),
            });
        }
        self.totals.reaped.fetch_add(ids.len() as u64, Ordering::Relaxed);
        ids
    }

    /// Stops every worker after the jobs already queued, and waits for them.
    pub fn shutdown(&self) {
        let workers: Vec<Worker> = self.lock().drain().map(|(_, w)| w).collect();
        for worker in workers {
            drop(worker.jobs);
            let _ = worker.thread.join();
        }
    }

    fn now_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Worker>> {
        self.workers.lock().unwrap_or_else(|p| p.into_inner())
    }
}

fn unknown_env(id: u64) -> Error {
    Error::new(ErrorCode::UnknownEnv, format!("no env with id {id} on this server"))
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

/// The worker loop of one instance.
fn serve_instance(
    id: u64,
    mut env: Box<dyn Env>,
    queue: mpsc::Receiver<Job>,
    counters: &Counters,
    totals: &Totals,
) {
    let mut crashed: Option<String> = None;
    for job in queue {
        let op = job.op;
        let result = match (&crashed, op) {
            (Some(why), op) if op != EnvOp::Close => Err(Error::internal(format!(
                "env {id} crashed earlier ({why}); close it and make a new one"
            ))),
            _ => match catch_unwind(AssertUnwindSafe(|| handle(env.as_mut(), op, &job.body))) {
                Ok(result) => result,
                Err(panic) => {
                    let why = panic_message(&panic);
                    tracing::error!(env_id = id, op = op.as_str(), "env panicked: {why}");
                    crashed = Some(why.clone());
                    counters.crashed.store(true, Ordering::Relaxed);
                    Err(Error::internal(format!("env {id} panicked during {}: {why}", op.as_str())))
                }
            },
        };
        match (&result, op) {
            (Err(e), _) => {
                counters.errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(env_id = id, op = op.as_str(), "error reply: {e}");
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
        (job.reply)(result);
        if op == EnvOp::Close {
            break;
        }
    }
    tracing::info!(env_id = id, "closed env");
}

/// Decodes one request body, runs it on `env` and encodes the reply.
fn handle(env: &mut dyn Env, op: EnvOp, body: &[u8]) -> Result<Vec<u8>, Error> {
    match op {
        EnvOp::Reset => {
            let request: ResetRequest = decode(body, "reset request")?;
            Ok(encode(&env.reset(request.seed)?))
        }
        EnvOp::Step => {
            let request: StepRequest = decode(body, "step request")?;
            let action = action_values(&request)?;
            Ok(encode(&env.step(&action)?))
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
        EnvOp::Close => {
            decode::<Empty>(body, "close request")?;
            env.close()?;
            Ok(encode(&Empty {}))
        }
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

    fn job(op: EnvOp, body: Vec<u8>) -> (Job, Receiver<Result<Vec<u8>, Error>>) {
        let (tx, rx) = mpsc::channel();
        (Job { op, body, reply: Box::new(move |r| tx.send(r).unwrap()) }, rx)
    }

    fn run(host: &Host, id: u64, op: EnvOp, body: Vec<u8>) -> Result<Vec<u8>, Error> {
        let (job, rx) = job(op, body);
        host.dispatch(id, job);
        rx.recv().unwrap()
    }

    #[test]
    fn instances_step_independently_and_close() {
        let host = Host::default();
        let (a, spec) = host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        let (b, _) = host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        assert_ne!(a, b);
        assert_eq!(spec.task, "xarm/reach");
        run(&host, a, EnvOp::Reset, encode(&ResetRequest { seed: Some(1) })).unwrap();
        // Errors on one instance leave the other untouched.
        let err = run(
            &host,
            b,
            EnvOp::Step,
            encode(&StepRequest { action: Array::from_f32(vec![0.0; 3]) }),
        )
        .unwrap_err();
        assert_eq!(err.code, ErrorCode::EpisodeOver);
        let err = run(&host, a, EnvOp::Step, b"\xc1garbage".to_vec()).unwrap_err();
        assert_eq!(err.code, ErrorCode::BadRequest);
        let reply = run(
            &host,
            a,
            EnvOp::Step,
            encode(&StepRequest { action: Array::from_f32(vec![0.1, 0.0, 0.0]) }),
        )
        .unwrap();
        let step: StepOutcome = decode(&reply, "step").unwrap();
        assert!(step.reward < 0.0);
        run(&host, a, EnvOp::Close, vec![]).unwrap();
        assert_eq!(run(&host, a, EnvOp::Spec, vec![]).unwrap_err().code, ErrorCode::UnknownEnv);
        assert_eq!(host.status().iter().map(|e| e.env_id).collect::<Vec<_>>(), [b]);
        host.shutdown();
        assert!(host.is_empty());
    }

    #[test]
    fn unknown_tasks_and_bad_action_dtypes_are_named() {
        let host = Host::default();
        let err = host.make("xarm/dance", &EnvOptions::default(), None).unwrap_err();
        assert_eq!(err.code, ErrorCode::UnknownTask);
        assert!(err.message.contains("xarm/reach"), "{}", err.message);
        let (id, _) = host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        run(&host, id, EnvOp::Reset, vec![]).unwrap();
        let u8_action = Array::from_u8(vec![3], vec![0, 0, 0]).unwrap();
        let err =
            run(&host, id, EnvOp::Step, encode(&StepRequest { action: u8_action })).unwrap_err();
        assert_eq!(err.code, ErrorCode::InvalidAction);
        assert!(err.message.contains("uint8"), "{}", err.message);
    }

    fn batch(host: &Host, items: Vec<BatchItem>) -> Result<fowm_proto::BatchReply, Error> {
        let (tx, rx) = mpsc::channel();
        host.dispatch_batch(
            &encode(&BatchRequest { items }),
            Box::new(move |r| tx.send(r).unwrap()),
        );
        rx.recv().unwrap().and_then(|bytes| decode(&bytes, "batch reply"))
    }

    #[test]
    fn the_instance_limit_is_enforced_and_closing_makes_room() {
        let host = Host::new(HostLimits { max_envs: 2, idle_timeout: None });
        let (a, _) = host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        let err = host.make("xarm/reach", &EnvOptions::default(), None).unwrap_err();
        assert_eq!(err.code, ErrorCode::TooManyEnvs);
        assert!(err.message.contains("limit of 2"), "{}", err.message);
        run(&host, a, EnvOp::Close, vec![]).unwrap();
        host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
    }

    #[test]
    fn batches_match_single_requests_and_report_errors_per_item() {
        let host = Host::default();
        let ids: Vec<u64> = (0..3)
            .map(|_| host.make("xarm/reach", &EnvOptions::default(), None).unwrap().0)
            .collect();
        let (single, _) = host.make("xarm/reach", &EnvOptions::default(), None).unwrap();
        let reply =
            batch(&host, ids.iter().map(|&id| BatchItem::reset(id, Some(5))).collect()).unwrap();
        let first: fowm_proto::ResetOutcome = decode(
            &run(&host, single, EnvOp::Reset, encode(&ResetRequest { seed: Some(5) })).unwrap(),
            "reset",
        )
        .unwrap();
        for result in &reply.results {
            assert_eq!(result.ok.as_ref().unwrap().obs, first.obs);
        }
        let action = Array::from_f32(vec![0.3, -0.2, 0.1]);
        let mut items: Vec<BatchItem> =
            ids.iter().map(|&id| BatchItem::step(id, action.clone())).collect();
        items.push(BatchItem::step(999, action.clone()));
        let reply = batch(&host, items).unwrap();
        let expected: StepOutcome = decode(
            &run(&host, single, EnvOp::Step, encode(&StepRequest { action })).unwrap(),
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
        assert!(batch(&host, vec![]).unwrap().results.is_empty());
        let twice = vec![BatchItem::reset(ids[0], None), BatchItem::reset(ids[0], None)];
        assert!(batch(&host, twice).unwrap_err().message.contains("twice"));
        let no_action = BatchItem { env_id: ids[0], op: BatchOp::Step, seed: None, action: None };
        assert!(batch(&host, vec![no_action]).unwrap_err().message.contains("needs an action"));
        let status = host.status();
        assert_eq!(status.iter().map(|e| e.steps).sum::<u64>(), 4);
        assert_eq!(host.total_steps(), 4);
    }

    #[test]
    fn idle_and_orphaned_instances_are_reaped() {
        let host =
            Host::new(HostLimits { max_envs: 8, idle_timeout: Some(Duration::from_millis(300)) });
        let (mine, _) = host.make("xarm/reach", &EnvOptions::default(), Some("me")).unwrap();
        let (theirs, _) = host.make("xarm/reach", &EnvOptions::default(), Some("them")).unwrap();
        assert_eq!(host.reap_owner("me"), vec![mine]);
        assert_eq!(run(&host, mine, EnvOp::Spec, vec![]).unwrap_err().code, ErrorCode::UnknownEnv);
        assert!(host.reap_idle().is_empty(), "just made");
        std::thread::sleep(Duration::from_millis(400));
        assert_eq!(host.reap_idle(), vec![theirs]);
        assert!(host.is_empty());
        assert_eq!(host.total_reaped(), 2);
    }
}
