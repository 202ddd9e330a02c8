//! The env instances a server hosts: one worker thread per instance, each isolated from the others.
//!
//! A request for an instance becomes a [`Job`] on that instance's queue; its worker decodes the body,
//! runs the env and hands the encoded reply (or error) to the job's reply function. A panic inside an
//! env is caught: that request gets an `internal` error, the instance is marked crashed (every later
//! request but `close` gets the same error), and every other instance carries on.

use fowm_envs::{ArrayData, Env, EnvOptions, EnvSpec, Error, ErrorCode};
use fowm_proto::{decode, encode, Array, EnvOp, Empty, ExpertReply, ResetRequest, StepRequest};
use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Mutex};
use std::thread::JoinHandle;

/// Where a job's result goes: the encoded reply body, or the error to reply with.
pub type ReplyFn = Box<dyn FnOnce(Result<Vec<u8>, Error>) + Send>;

/// One request for one env instance.
pub struct Job {
    pub op: EnvOp,
    pub body: Vec<u8>,
    pub reply: ReplyFn,
}

struct Worker {
    task: String,
    jobs: mpsc::Sender<Job>,
    thread: JoinHandle<()>,
}

/// The table of hosted env instances.
#[derive(Default)]
pub struct Host {
    workers: Mutex<HashMap<u64, Worker>>,
    next_id: AtomicU64,
}

impl Host {
    pub fn new() -> Self {
        Self::default()
    }

    /// Makes an instance of `task` with `options` and starts its worker; returns its id and spec.
    pub fn make(&self, task: &str, options: &EnvOptions) -> Result<(u64, EnvSpec), Error> {
        let env = catch_unwind(|| fowm_envs::make_with(task, options))
            .map_err(|p| Error::internal(format!("making {task:?} panicked: {}", panic_message(&p))))??;
        let spec = env.spec().clone();
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        let (jobs, queue) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name(format!("env-{id}"))
            .spawn(move || serve_instance(id, env, queue))
            .map_err(|e| Error::internal(format!("cannot start a worker thread: {e}")))?;
        self.lock().insert(id, Worker { task: task.to_owned(), jobs, thread });
        tracing::info!(env_id = id, task, "made env");
        Ok((id, spec))
    }

    /// Queues `job` for instance `id`; an unknown id is answered at once with `unknown_env`.
    pub fn dispatch(&self, id: u64, job: Job) {
        let mut workers = self.lock();
        let jobs = match job.op {
            // A close takes the instance out of the table; its worker ends after replying.
            EnvOp::Close => workers.remove(&id).map(|w| w.jobs),
            _ => workers.get(&id).map(|w| w.jobs.clone()),
        };
        drop(workers);
        match jobs {
            Some(jobs) => {
                if let Err(mpsc::SendError(job)) = jobs.send(job) {
                    (job.reply)(Err(Error::internal(format!("env {id}'s worker has stopped"))));
                }
            }
            None => (job.reply)(Err(Error::new(ErrorCode::UnknownEnv, format!("no env with id {id} on this server")))),
        }
    }

    /// Number of hosted instances.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Ids and tasks of the hosted instances, by id.
    pub fn instances(&self) -> Vec<(u64, String)> {
        let mut list: Vec<_> = self.lock().iter().map(|(&id, w)| (id, w.task.clone())).collect();
        list.sort();
        list
    }

    /// Stops every worker after the jobs already queued, and waits for them.
    pub fn shutdown(&self) {
        let workers: Vec<Worker> = self.lock().drain().map(|(_, w)| w).collect();
        for worker in workers {
            drop(worker.jobs);
            let _ = worker.thread.join();
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Worker>> {
        self.workers.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The worker loop of one instance.
fn serve_instance(id: u64, mut env: Box<dyn Env>, queue: mpsc::Receiver<Job>) {
    let mut crashed: Option<String> = None;
    for job in queue {
        let op = job.op;
        let result = match (&crashed, op) {
            (Some(why), EnvOp::Reset | EnvOp::Step | EnvOp::Spec) => {
                Err(Error::internal(format!("env {id} crashed earlier ({why}); close it and make a new one")))
            }
            _ => match catch_unwind(AssertUnwindSafe(|| handle(env.as_mut(), op, &job.body))) {
                Ok(result) => result,
                Err(panic) => {
                    let why = panic_message(&panic);
                    tracing::error!(env_id = id, op = op.as_str(), "env panicked: {why}");
                    crashed = Some(why.clone());
                    Err(Error::internal(format!("env {id} panicked during {}: {why}", op.as_str())))
                }
            },
        };
        if let Err(e) = &result {
            tracing::debug!(env_id = id, op = op.as_str(), "error reply: {e}");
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
        return Err(Error::invalid_action(format!("action must be 1-D, got shape {:?}", action.shape())));
    }
    match action.data() {
        ArrayData::Float32(v) => Ok(v.clone()),
        ArrayData::Float64(v) => Ok(v.iter().map(|&x| x as f32).collect()),
        ArrayData::Uint8(_) => Err(Error::invalid_action("action must be float32 or float64, got uint8")),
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
        let host = Host::new();
        let (a, spec) = host.make("xarm/reach", &EnvOptions::default()).unwrap();
        let (b, _) = host.make("xarm/reach", &EnvOptions::default()).unwrap();
        assert_ne!(a, b);
        assert_eq!(spec.task, "xarm/reach");
        run(&host, a, EnvOp::Reset, encode(&ResetRequest { seed: Some(1) })).unwrap();
        // Errors on one instance leave the other untouched.
        let err = run(&host, b, EnvOp::Step, encode(&StepRequest { action: Array::from_f32(vec![0.0; 3]) })).unwrap_err();
        assert_eq!(err.code, ErrorCode::EpisodeOver);
        let err = run(&host, a, EnvOp::Step, b"\xc1garbage".to_vec()).unwrap_err();
        assert_eq!(err.code, ErrorCode::BadRequest);
        let reply = run(&host, a, EnvOp::Step, encode(&StepRequest { action: Array::from_f32(vec![0.1, 0.0, 0.0]) })).unwrap();
        let step: StepOutcome = decode(&reply, "step").unwrap();
        assert!(step.reward < 0.0);
        run(&host, a, EnvOp::Close, vec![]).unwrap();
        assert_eq!(run(&host, a, EnvOp::Spec, vec![]).unwrap_err().code, ErrorCode::UnknownEnv);
        assert_eq!(host.instances().len(), 1);
        host.shutdown();
        assert!(host.is_empty());
    }

    #[test]
    fn unknown_tasks_and_bad_action_dtypes_are_named() {
        let host = Host::new();
        let err = host.make("xarm/dance", &EnvOptions::default()).unwrap_err();
        assert_eq!(err.code, ErrorCode::UnknownTask);
        assert!(err.message.contains("xarm/reach"), "{}", err.message);
        let (id, _) = host.make("xarm/reach", &EnvOptions::default()).unwrap();
        run(&host, id, EnvOp::Reset, vec![]).unwrap();
        let u8_action = Array::from_u8(vec![3], vec![0, 0, 0]).unwrap();
        let err = run(&host, id, EnvOp::Step, encode(&StepRequest { action: u8_action })).unwrap_err();
        assert_eq!(err.code, ErrorCode::InvalidAction);
        assert!(err.message.contains("uint8"), "{}", err.message);
    }
}
