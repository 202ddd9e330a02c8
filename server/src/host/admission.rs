//! Admission: making an instance within the limits, and queueing a job for one.

use super::worker::{panic_message, serve_instance, Gate};
use super::*;

/// A job's share of the queue limits, given back when the job is answered or dropped.
struct Ticket {
    table: Arc<Mutex<Table>>,
    share: Share,
    bytes: usize,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut table = lock(&self.table);
        table.queued_bytes -= self.bytes;
        if let Some(n) = table.queued.get_mut(&self.share) {
            *n -= 1;
            if *n == 0 {
                table.queued.remove(&self.share);
            }
        }
    }
}

impl Host {
    /// Makes an instance of `task` with `options` for `requester` (with liveliness id `owner`)
    /// and starts its worker; returns its handle and spec. Refused with `too_many_envs` at the
    /// instance limits and `too_large` beyond the memory and message limits, the per-client ones
    /// counted over the requester's share.
    pub fn make(
        &self,
        task: &str,
        options: &EnvOptions,
        owner: Option<&str>,
        requester: impl Into<Requester>,
    ) -> Result<(EnvId, EnvSpec), Error> {
        let Requester { identity: key, share } = requester.into();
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
        self.check_room(&lock(&self.table), options, memory, &share)?;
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
            let (turn, strict) = (share.clone(), key.is_signed());
            std::thread::Builder::new()
                .name(format!("env-{}", &id.to_string()[..8]))
                .spawn(move || {
                    let gate = Gate { gate: &gate, turn, renders, strict };
                    serve_instance(id, env, queue, &counters, &totals, gate)
                })
                .map_err(|e| Error::internal(format!("cannot start a worker thread: {e}")))?
        };
        let mut table = lock(&self.table);
        if let Err(e) = self.check_room(&table, options, memory, &share) {
            counters.closing.store(true, Ordering::Relaxed);
            drop(jobs);
            return Err(e);
        }
        let owner = owner.map(str::to_owned);
        let worker = Worker {
            task: task.to_owned(),
            owner: owner.clone(),
            key,
            share,
            jobs,
            thread,
            counters,
            memory,
            observation_bytes,
            owner_seen_ms: self.now_ms(),
            owner_ever_seen: false,
        };
        table.workers.insert(id, worker);
        drop(table);
        tracing::info!(env_id = %id, task, owner, memory_mib = memory >> 20, "made env");
        Ok((id, spec))
    }

    /// Whether one more instance costing `memory` fits the global limits and `share`'s.
    fn check_room(
        &self,
        table: &Table,
        options: &EnvOptions,
        memory: u64,
        share: &Share,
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
        let (mine, my_memory) = table.load_of(share);
        if mine >= l.max_envs_per_client {
            return Err(Error::new(
                ErrorCode::TooManyEnvs,
                format!(
                    "{} already holds its limit of {} envs on this server \
                     (--max-envs-per-client); close some first",
                    share.holder(),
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
            return Err(over_budget(&share.holder(), options, memory, left, budget));
        }
        Ok(())
    }

    /// Queues `job` for instance `id` if `requester` made it; any other id is answered at once
    /// with `unknown_env`, a full queue or a full share with `busy` (the share the instance was
    /// made with: a request naming another account does not move its work elsewhere).
    pub fn dispatch(&self, requester: &Requester, id: EnvId, job: Job) {
        let caller = &requester.identity;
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
        let share = table.workers[&id].share.clone();
        let queued = table.queued.get(&share).copied().unwrap_or(0);
        // A signed request refused here has used its number all the same.
        let counters = table.workers[&id].counters.clone();
        let used = |request: u64| {
            if caller.is_signed() {
                counters.refused_number.fetch_max(request, Ordering::Relaxed);
            }
        };
        if queued >= self.limits.queued_per_client {
            drop(table);
            used(job.request);
            return (job.reply)(Err(busy(format!(
                "{} already has {queued} requests queued on this server; wait for their replies",
                share.holder()
            ))));
        }
        if table.queued_bytes + job.body.len() > self.limits.queued_bytes {
            drop(table);
            used(job.request);
            return (job.reply)(Err(busy("the server's queues are full; retry shortly".into())));
        }
        *table.queued.entry(share.clone()).or_default() += 1;
        table.queued_bytes += job.body.len();
        let worker = &table.workers[&id];
        worker.counters.last_used_ms.store(self.now_ms(), Ordering::Relaxed);
        let jobs = worker.jobs.clone();
        drop(table);
        let ticket = Ticket { table: self.table.clone(), share, bytes: job.body.len() };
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
            Err(mpsc::TrySendError::Full(job)) => {
                used(job.request);
                (job.reply)(Err(busy(format!(
                    "env {id} already has {} requests queued; wait for their replies",
                    self.limits.queue_per_env
                ))))
            }
            Err(mpsc::TrySendError::Disconnected(job)) => (job.reply)(Err(unknown_env(id))),
        }
    }
}
