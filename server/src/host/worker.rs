//! An instance's worker thread: it takes jobs off the instance's queue, decodes each, runs the
//! env (a panic is caught and marks the instance crashed), replies, and replays the reply of a
//! repeated request. A signed owner's requests must come with rising numbers: an older number
//! is a replayed (or reordered) request, and refused.

use super::*;

/// What a worker needs to take a render slot.
pub(super) struct Gate<'a> {
    pub(super) gate: &'a RenderGate,
    pub(super) turn: Share,
    /// Whether resets and steps render (rgb observations); renders always do.
    pub(super) renders: bool,
    /// Whether the owner signs (its request numbers must rise).
    pub(super) strict: bool,
}

impl Gate<'_> {
    fn enter(&self, op: EnvOp) -> Option<crate::gate::Slot<'_>> {
        let renders = match op {
            EnvOp::Render => true,
            EnvOp::Reset | EnvOp::Step => self.renders,
            _ => false,
        };
        renders.then(|| self.gate.enter(self.turn.clone()))
    }
}

/// The worker loop of one instance: runs its jobs in order until every sender is gone (closed,
/// reaped or shut down), then closes the env and answers the closer.
pub(super) fn serve_instance(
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
    // The highest number run, for a signed owner (whose numbers must rise).
    let (strict, mut highest) = (gate.strict, 0u64);
    // The highest number of a job dropped past its deadline.
    let mut dropped = 0u64;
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
        let used = highest.max(dropped).max(counters.refused_number.load(Ordering::Relaxed));
        if strict && job.request <= used {
            (job.reply)(Err(Error::bad_request(format!(
                "request number {} is not above env {id}'s last ({used}): a replayed or \
                 reordered request",
                job.request
            ))));
            continue;
        }
        if job.deadline.is_some_and(|d| Instant::now() > d) {
            // Not run, but its number is used: it cannot be sent again later.
            dropped = dropped.max(job.request);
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
            highest = highest.max(job.request);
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

pub(super) fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_owned())
}
