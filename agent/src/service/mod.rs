//! `fowm-agent serve`: the agent as a zenoh service. A program that owns the robot loop asks for
//! actions (`act`), reports transitions (`observe`), reads progress (`status`) and asks for a
//! checkpoint (`save`), in fowm-proto messages on `{ns}/agent/{name}/{op}`.
//!
//! Acting and learning run side by side: the service thread acts with its own copy of the model;
//! with `learn`, a learner thread turns each finished episode into as many updates (balanced with
//! the offline data, as in training) and copies the new weights into the acting model after each
//! update. `act` waits at most for that copy, never for an update.
//!
//! What callers send is checked by value ([`checks`]): observations, actions and rewards must be
//! finite and inside the task's bounds, episodes end within the task's length. `observe` and
//! `save` need the learner's key (`--learner-key-file`); `act` and `status` are open to whom the
//! network lets in. Requests wait in one bounded queue per caller, served in turn ([`queue`]);
//! callers idle longer than the idle timeout are forgotten. Updates whose loss or gradient is not
//! finite are not applied (and counted), a model with a non-finite weight is never published to
//! acting nor saved.

pub mod checks;
pub mod queue;

use self::checks::TaskBounds;
use self::queue::FairQueue;
use crate::actor::Actor;
use crate::checkpoint::{self, Counters};
use crate::learner::{Learner, UpdateMetrics};
use crate::replay::{Buffers, Layout, StoredEpisode};
use anyhow::Context;
use fowm_client::freshness::Freshness;
use fowm_client::SigningKey;
use fowm_data::{Dataset, Episode};
use fowm_lab::config::Config;
use fowm_lab::run::RunInfo;
use fowm_proto::{
    decode, encode, ActReply, ActRequest, AgentOp, AgentStatus, Array, Caller, Error, ErrorCode,
    FieldSpec, Identity, InfoValue, Keys, ObserveReply, ObserveRequest, SaveReply, StepOutcome,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How many clients may hold episodes and planner state at once.
pub use fowm_proto::MAX_AGENT_CALLERS as MAX_CALLERS;

/// What `fowm-agent serve` runs.
pub struct ServeOptions {
    /// The agent's name in the namespace (a plain key chunk).
    pub name: String,
    pub namespace: String,
    pub session: fowm_client::SessionOptions,
    /// The agent to serve: a run folder, or a checkpoint in one (`save` writes a new checkpoint
    /// beside it and keeps it).
    pub checkpoint: PathBuf,
    /// The offline data to balance online batches with (default: the run's own dataset).
    pub dataset: Option<PathBuf>,
    /// Learn from observed transitions.
    pub learn: bool,
    pub device: tch::Device,
    /// Who may `observe` and `save` (none: the service takes neither).
    pub learner_key: Option<Identity>,
    /// The key that seals replies to signed requests; none: a new one for this run.
    pub identity: Option<fowm_client::SigningKey>,
    /// Callers silent this long are forgotten (their episode in progress with them).
    pub caller_idle_timeout: Duration,
}

/// One caller's episode in progress and its planner state.
struct CallerState {
    actor: Actor,
    episode: Option<Episode>,
    last_request: Instant,
    /// The zenoh session its `act` requests name ([`ActRequest::owner`]).
    owner: Option<String>,
}

/// What the service thread and the learner thread share.
struct Shared {
    /// The model `act` uses.
    acting: Mutex<Learner>,
    /// The acting model's weights that are not finite (a checkpoint that held them): it then
    /// refuses to act.
    acting_non_finite: Mutex<Vec<String>>,
    /// Updates not applied (a non-finite loss or gradient) or not published (a non-finite weight).
    skipped_updates: AtomicU64,
    progress: Mutex<Progress>,
}

#[derive(Default)]
struct Progress {
    steps: u64,
    episodes: u64,
    pending_updates: u64,
    successes: VecDeque<bool>,
    losses: BTreeMap<String, f64>,
}

/// Work for the learner thread.
enum LearnerJob {
    Episode(StoredEpisode),
    Save(mpsc::Sender<Result<SaveReply, Error>>),
}

/// A running agent service; [`AgentService::shutdown`] saves a checkpoint and stops it.
pub struct AgentService {
    name: String,
    task: String,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    learner_jobs: Option<mpsc::Sender<LearnerJob>>,
    /// The checkpoint it serves (kept: saves go beside it).
    served: PathBuf,
    _queryable: zenoh::query::Queryable<()>,
    _token: zenoh::liveliness::LivelinessToken,
    _session: zenoh::Session,
}

impl AgentService {
    /// Loads the agent, opens the session, declares the queryable and the liveliness token.
    pub fn start(options: &ServeOptions) -> anyhow::Result<Self> {
        anyhow::ensure!(
            fowm_proto::keys::is_plain_chunk(&options.name),
            "agent name {:?} must be a plain key chunk",
            options.name
        );
        let keys = Keys::new(&options.namespace)?;
        let served = checkpoint::resolve(&options.checkpoint)?;
        let (info, config, acting) = checkpoint::load_agent(&served, options.device)
            .with_context(|| format!("cannot load {}", served.display()))?;
        let run_dir = served
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."))
            .to_path_buf();
        let acting_non_finite = Mutex::new(acting.model.non_finite_weights());
        let shared = Arc::new(Shared {
            acting: Mutex::new(acting),
            acting_non_finite,
            skipped_updates: AtomicU64::new(0),
            progress: Mutex::default(),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        let learner_jobs = if options.learn {
            // The learner's own copy: model, target and optimisers, as the run left them.
            let mut learning = crate::Learner::for_run(&info, &config, options.device)?;
            let counters = checkpoint::load(&served, &mut learning)?;
            let config_here = config.clone();
            let buffers = buffers_for(&info, &config_here, options.dataset.as_ref())?;
            let (send, receive) = mpsc::channel();
            let learner = LearnerThread {
                learner: learning,
                buffers,
                config: config_here,
                counters,
                shared: shared.clone(),
                run_dir: run_dir.clone(),
                rng: ChaCha8Rng::seed_from_u64(info.seed ^ 0x5EED),
                device: options.device,
            };
            let stop = stop.clone();
            threads.push(std::thread::spawn(move || learner.run(&receive, &stop)));
            Some(send)
        } else {
            None
        };
        let mut session = options.session.clone();
        session.settings.extend(fowm_client::listener_settings());
        // It only answers requests: zenoh refuses bigger messages before they are held.
        let received = fowm_client::REQUESTS_ONLY_RX_BYTES.to_string();
        session.settings.push(("transport/link/rx/max_message_size".into(), received));
        let session = session.open()?;
        let name_check = Duration::from_secs(1);
        if let Some(holder) =
            fowm_client::name_holder(&session, &keys.agent_alive_of(&options.name), name_check)?
        {
            anyhow::bail!(
                "an agent named {:?} already serves namespace {:?} (zenoh session {holder}): give \
                 this one another --name, or stop that one",
                options.name,
                options.namespace
            );
        }
        let queue = Arc::new(FairQueue::<Request>::default());
        let identity = options.identity.clone().unwrap_or_else(SigningKey::generate);
        let (incoming, seal, fresh) = (queue.clone(), identity.clone(), Freshness::default());
        let queryable = session
            .declare_queryable(keys.agent_all(&options.name))
            .callback(move |query| enqueue(&incoming, query, &fresh, &seal))
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare the agent's queryable: {e}"))?;
        let token = session
            .liveliness()
            .declare_token(keys.agent_alive(&options.name, &session.zid().to_string()))
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare the agent's liveliness token: {e}"))?;
        let task = info.task.clone();
        let bounds = TaskBounds::for_run(&info, &config);
        let mut service = Service {
            name: options.name.clone(),
            keys,
            info,
            config,
            bounds,
            learner_key: options.learner_key,
            identity: identity.clone(),
            caller_idle_timeout: options.caller_idle_timeout,
            callers: HashMap::new(),
            last_gone_check: None,
            session: session.clone(),
            shared: shared.clone(),
            learner_jobs: learner_jobs.clone(),
            served: served.clone(),
            rng: ChaCha8Rng::seed_from_u64(0xAC7),
        };
        {
            let stop = stop.clone();
            threads.push(std::thread::spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    if let Some(request) = queue.pop(Duration::from_millis(100)) {
                        service.answer(request);
                    }
                }
            }));
        }
        Ok(Self {
            name: options.name.clone(),
            task: task.clone(),
            stop,
            threads,
            learner_jobs,
            served,
            _queryable: queryable,
            _token: token,
            _session: session,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The task the agent was trained on.
    pub fn task(&self) -> &str {
        &self.task
    }

    /// Saves the learner's checkpoint (when learning: a new file beside the served one) and
    /// stops both threads; returns the agent's newest checkpoint (the served one when it does
    /// not learn).
    pub fn shutdown(mut self) -> anyhow::Result<PathBuf> {
        let saved = match &self.learner_jobs {
            Some(jobs) => request_save(jobs).map(|r| PathBuf::from(r.path)),
            None => Ok(self.served.clone()),
        };
        self.stop.store(true, Ordering::SeqCst);
        self.learner_jobs = None;
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        saved.map_err(|e| anyhow::anyhow!("{e}"))
    }
}

impl Drop for AgentService {
    /// Stops the service and learner threads (without saving: [`AgentService::shutdown`] saves).
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// A query waiting for the service thread: the signature its reply is sealed for (a signed
/// request's), and the identity its attachment proves (checked once, on arrival).
struct Request {
    query: zenoh::query::Query,
    signature: Option<fowm_proto::Signature>,
    caller: Result<Option<Identity>, Error>,
}

/// Who sent `query`: its caller's key, or its signer once the signature, the body's size and
/// (against replays) the request number's freshness are checked.
fn identity_of(
    query: &zenoh::query::Query,
    caller: &Caller,
    fresh: &Freshness,
) -> Result<Identity, Error> {
    let size = query.payload().map_or(0, |p| p.len());
    if size > fowm_proto::MAX_REQUEST_BYTES {
        return Err(Error::new(
            ErrorCode::TooLarge,
            format!("the request body is over {} bytes", fowm_proto::MAX_REQUEST_BYTES),
        ));
    }
    let body = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let identity = fowm_client::signing::identity_of(caller, query.key_expr().as_str(), &body)?;
    if let Identity::Signer(signer) = &identity {
        fresh.check(signer, caller.request)?;
    }
    Ok(identity)
}

/// Queues `query` for its caller (a request whose attachment is missing or bad waits with the
/// anonymous ones, and is answered with that error); a caller with too many requests waiting is
/// answered `busy` at once.
fn enqueue(
    queue: &FairQueue<Request>,
    query: zenoh::query::Query,
    fresh: &Freshness,
    seal: &SigningKey,
) {
    let caller = fowm_client::caller_of(&query);
    let signature = caller.as_ref().ok().and_then(|c| c.as_ref()?.signature);
    let caller = caller.and_then(|c| c.map(|c| identity_of(&query, &c, fresh)).transpose());
    let identity = caller.as_ref().ok().copied().flatten();
    if let Err(request) = queue.push(identity, Request { query, signature, caller }) {
        let busy = Error::new(
            ErrorCode::Busy,
            format!(
                "{} requests of this caller are waiting already (at most {} of all callers)",
                queue::PER_CALLER,
                queue::TOTAL
            ),
        );
        let seal = request.signature.as_ref().map(|s| (seal, s));
        fowm_client::send_reply(&request.query, seal, Err(busy));
    }
}

/// The offline buffer (the dataset) and an empty online buffer, storing rewards as the config's
/// normaliser says.
fn buffers_for(
    info: &RunInfo,
    config: &Config,
    dataset: Option<&PathBuf>,
) -> anyhow::Result<Buffers> {
    let layout = Layout::of_fields(&info.observations, info.action_dim as usize);
    let path = dataset.cloned().or_else(|| info.dataset.clone());
    let dataset = path.map(|path| Dataset::open(&path)).transpose()?;
    Buffers::for_run(dataset.as_ref(), layout, config)
}

fn request_save(jobs: &mpsc::Sender<LearnerJob>) -> Result<SaveReply, Error> {
    let (reply, result) = mpsc::channel();
    jobs.send(LearnerJob::Save(reply)).map_err(|_| Error::internal("the learner has stopped"))?;
    result.recv().map_err(|_| Error::internal("the learner stopped while saving"))?
}

/// `save` of an agent that does not learn: its weights are the served checkpoint's, unchanged.
fn unchanged(shared: &Shared, served: &std::path::Path) -> SaveReply {
    let acting = shared.acting.lock().unwrap_or_else(|p| p.into_inner());
    SaveReply { path: served.display().to_string(), updates: acting.updates as u64 }
}

/// The service thread: answers queries one at a time.
struct Service {
    name: String,
    keys: Keys,
    info: RunInfo,
    config: Config,
    bounds: TaskBounds,
    learner_key: Option<Identity>,
    identity: SigningKey,
    caller_idle_timeout: Duration,
    callers: HashMap<Identity, CallerState>,
    /// When the callers' clients were last looked up ([`Service::forget_gone_callers`]).
    last_gone_check: Option<Instant>,
    /// The service's session, for those lookups.
    session: zenoh::Session,
    shared: Arc<Shared>,
    learner_jobs: Option<mpsc::Sender<LearnerJob>>,
    /// The checkpoint it serves.
    served: PathBuf,
    rng: ChaCha8Rng,
}

impl Service {
    fn answer(&mut self, request: Request) {
        let Request { query, signature, caller } = request;
        let result = caller.and_then(|caller| self.handle(&query, caller));
        fowm_client::send_reply(&query, signature.as_ref().map(|s| (&self.identity, s)), result);
    }

    fn handle(
        &mut self,
        query: &zenoh::query::Query,
        caller: Option<Identity>,
    ) -> Result<Vec<u8>, Error> {
        let op = self.keys.agent_route(&self.name, query.key_expr().as_str())?;
        // Sizes first: nothing is copied before it is known to fit.
        if query.payload().map_or(0, |p| p.len()) > fowm_proto::MAX_REQUEST_BYTES {
            return Err(Error::new(
                ErrorCode::TooLarge,
                format!("the request body is over {} bytes", fowm_proto::MAX_REQUEST_BYTES),
            ));
        }
        let body = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
        match op {
            AgentOp::Status => {
                decode::<fowm_proto::Empty>(&body, "status request")?;
                Ok(encode(&self.status()))
            }
            AgentOp::Act => {
                let request: ActRequest = decode(&body, "act request")?;
                Ok(encode(&self.act(needs_caller(caller)?, &request)?))
            }
            AgentOp::Observe => {
                let key = self.needs_learner(caller, "observe")?;
                if self.learner_jobs.is_none() {
                    return Err(Error::bad_request(
                        "this agent does not learn (it was started without --learn): it takes \
                         no observe",
                    ));
                }
                let request: ObserveRequest = decode(&body, "observe request")?;
                Ok(encode(&self.observe(key, &request)?))
            }
            AgentOp::Save => {
                self.needs_learner(caller, "save")?;
                decode::<fowm_proto::Empty>(&body, "save request")?;
                let reply = match &self.learner_jobs {
                    Some(jobs) => request_save(jobs)?,
                    None => unchanged(&self.shared, &self.served),
                };
                Ok(encode(&reply))
            }
        }
    }

    /// The caller if it is the learner: `observe` and `save` need it.
    fn needs_learner(&self, caller: Option<Identity>, op: &str) -> Result<Identity, Error> {
        let key = needs_caller(caller)?;
        match &self.learner_key {
            Some(learner) if learner.matches(&key) => Ok(key),
            Some(_) => Err(Error::bad_request(format!(
                "{op} needs the learner's key (the one in this agent's --learner-key-file)"
            ))),
            None => Err(Error::bad_request(format!(
                "this agent takes no {op}: it was started without --learner-key-file"
            ))),
        }
    }

    /// Checks an observation against the run's fields and the task's bounds; the error names
    /// the difference.
    fn check_obs(&self, obs: &fowm_proto::Observation, what: &str) -> Result<(), Error> {
        let fields = Episode::field_specs(obs);
        if fields != self.info.observations {
            return Err(Error::bad_request(format!(
                "{what} is {}; this agent observes {} ({} with obs={}, image_size {}, action \
                 repeat {}): make the env from its status (the Python client's \
                 AgentClient.make_env)",
                FieldSpec::describe(&fields),
                FieldSpec::describe(&self.info.observations),
                self.info.task,
                self.info.obs_mode,
                self.config.img_size,
                self.config.action_repeat,
            )));
        }
        self.bounds.check_observation(obs, what)
    }

    /// The caller's state (its client's session `owner`, where its request names one), made for
    /// a new caller once callers idle past the timeout, or whose client is gone, are forgotten;
    /// `busy` when [`MAX_CALLERS`] callers are active.
    fn caller(&mut self, key: Identity, owner: Option<&str>) -> Result<&mut CallerState, Error> {
        let now = Instant::now();
        if !self.callers.contains_key(&key) {
            let timeout = self.caller_idle_timeout;
            self.callers.retain(|_, c| now.duration_since(c.last_request) < timeout);
            if self.callers.len() >= MAX_CALLERS {
                self.forget_gone_callers(now, owner);
            }
            if self.callers.len() >= MAX_CALLERS {
                return Err(Error::new(
                    ErrorCode::Busy,
                    format!(
                        "the agent serves {MAX_CALLERS} active clients already (a client silent \
                         for {} s is forgotten)",
                        timeout.as_secs_f64()
                    ),
                ));
            }
        }
        let (method, config) = (self.info.method, &self.config);
        let state = self.callers.entry(key).or_insert_with(|| CallerState {
            actor: Actor::new(method, config),
            episode: None,
            last_request: now,
            owner: None,
        });
        state.last_request = now;
        if let Some(owner) = owner {
            state.owner = Some(owner.to_owned());
        }
        Ok(state)
    }

    /// Forgets the callers whose client (the session their `act` named) no longer holds its
    /// liveliness token, as fowm-server reaps the envs of gone clients. At most once a second;
    /// nothing when the lookup fails or does not show the asking client's own token (`asking`:
    /// then it saw too little to tell).
    fn forget_gone_callers(&mut self, now: Instant, asking: Option<&str>) {
        let recent = self.last_gone_check.is_some_and(|t| now.duration_since(t).as_secs() < 1);
        let Some(asking) = asking.filter(|_| !recent) else { return };
        let timeout = Duration::from_secs(1);
        let replies = self.session.liveliness().get(self.keys.client_any()).timeout(timeout).wait();
        let alive: Option<std::collections::HashSet<String>> = replies.ok().map(|replies| {
            replies
                .iter()
                .filter_map(|reply| reply.into_result().ok())
                .filter_map(|sample| {
                    self.keys.client_of_key(sample.key_expr().as_str()).map(str::to_owned)
                })
                .collect()
        });
        // Counted from the lookup's end, so lookups never follow each other back to back.
        self.last_gone_check = Some(Instant::now());
        // A lookup that ran into its timeout may have seen only some tokens.
        let complete = now.elapsed() < timeout;
        let Some(alive) = alive.filter(|alive| complete && alive.contains(asking)) else { return };
        let before = self.callers.len();
        self.callers.retain(|_, c| c.owner.as_ref().is_none_or(|o| alive.contains(o)));
        tracing::info!(
            forgotten = before - self.callers.len(),
            "forgot the callers of gone clients"
        );
    }

    fn act(&mut self, key: Identity, request: &ActRequest) -> Result<ActReply, Error> {
        self.check_obs(&request.obs, "the observation")?;
        let shared = self.shared.clone();
        let mut rng = ChaCha8Rng::from_rng(&mut self.rng);
        let owner = request.owner.as_deref().filter(|o| fowm_proto::keys::is_plain_chunk(o));
        let state = self.caller(key, owner)?;
        if request.t0 {
            state.actor.reset();
        }
        let started = std::time::Instant::now();
        {
            let poisoned = shared.acting_non_finite.lock().unwrap_or_else(|p| p.into_inner());
            if !poisoned.is_empty() {
                return Err(Error::internal(format!(
                    "the model holds non-finite weights ({}): it does not act",
                    poisoned.join(", ")
                )));
            }
        }
        let acting = shared.acting.lock().unwrap_or_else(|p| p.into_inner());
        let action = state
            .actor
            .act(&acting, &request.obs, !request.eval, &mut rng)
            .map_err(|e| Error::internal(format!("acting failed: {e:#}")))?;
        if action.iter().any(|a| !a.is_finite()) {
            return Err(Error::internal(format!(
                "the planner gave a non-finite action {action:?}"
            )));
        }
        tracing::debug!(ms = started.elapsed().as_secs_f64() * 1e3, "act");
        Ok(ActReply { action: Array::from_f32(action), updates: acting.updates as u64 })
    }

    fn observe(&mut self, key: Identity, request: &ObserveRequest) -> Result<ObserveReply, Error> {
        self.check_obs(&request.obs, "obs")?;
        self.check_obs(&request.next_obs, "next_obs")?;
        let action = request.action.to_f32_vec();
        self.bounds.check_action(&action)?;
        self.bounds.check_reward(request.reward)?;
        let max_steps = self.bounds.max_episode_steps as usize;
        let state = self.caller(key, None)?;
        let length = state.episode.as_ref().map_or(0, Episode::len);
        if length + 1 >= max_steps && !(request.terminated || request.truncated) {
            return Err(Error::bad_request(format!(
                "step {} of an episode of this task (at most {max_steps} steps) must end it: \
                 report it truncated",
                length + 1
            )));
        }
        let episode = match &mut state.episode {
            Some(episode) => episode,
            None => state.episode.insert(
                Episode::start(&request.obs).map_err(|e| Error::bad_request(format!("{e:#}")))?,
            ),
        };
        let outcome = StepOutcome {
            obs: request.next_obs.clone(),
            reward: request.reward,
            terminated: request.terminated,
            truncated: request.truncated,
            info: BTreeMap::from([("is_success".to_owned(), InfoValue::Bool(request.success))]),
            reset: None,
        };
        episode.push(&action, &outcome).map_err(|e| Error::bad_request(format!("{e:#}")))?;
        let finished =
            (request.terminated || request.truncated).then(|| state.episode.take()).flatten();
        let mut progress = self.shared.progress.lock().unwrap_or_else(|p| p.into_inner());
        progress.steps += 1;
        if let Some(episode) = finished {
            progress.episodes += 1;
            progress.successes.push_back(request.success);
            if progress.successes.len() > 20 {
                progress.successes.pop_front();
            }
            if let Some(jobs) = &self.learner_jobs {
                progress.pending_updates += episode.len() as u64;
                let _ = jobs.send(LearnerJob::Episode(StoredEpisode::from_episode(&episode)));
            }
        }
        Ok(ObserveReply { steps: progress.steps, episodes: progress.episodes })
    }

    fn status(&self) -> AgentStatus {
        let updates = self.shared.acting.lock().unwrap_or_else(|p| p.into_inner()).updates as u64;
        let progress = self.shared.progress.lock().unwrap_or_else(|p| p.into_inner());
        let n = progress.successes.len();
        AgentStatus {
            agent: self.name.clone(),
            task: self.info.task.clone(),
            method: self.info.method.to_string(),
            steps: progress.steps,
            episodes: progress.episodes,
            updates,
            learning: self.learner_jobs.is_some(),
            pending_updates: progress.pending_updates,
            success_rate: (n > 0)
                .then(|| progress.successes.iter().filter(|&&s| s).count() as f64 / n as f64),
            losses: progress.losses.clone(),
            skipped_updates: self.shared.skipped_updates.load(Ordering::Relaxed),
            callers: self.callers.len() as u64,
            env: self.info.env_options(&self.config),
            observations: self.info.observations.clone(),
            max_episode_steps: self.bounds.max_episode_steps,
        }
    }
}

fn needs_caller(caller: Option<Identity>) -> Result<Identity, Error> {
    caller.ok_or_else(|| {
        Error::bad_request("the request carries no caller attachment {key, timeout_ms}")
    })
}

/// The learner thread: updates on what was observed, publishes the weights after each update.
struct LearnerThread {
    learner: Learner,
    buffers: Buffers,
    config: Config,
    counters: Counters,
    shared: Arc<Shared>,
    run_dir: PathBuf,
    rng: ChaCha8Rng,
    device: tch::Device,
}

impl LearnerThread {
    fn run(mut self, jobs: &mpsc::Receiver<LearnerJob>, stop: &AtomicBool) {
        let mut owed = 0u64;
        while !stop.load(Ordering::SeqCst) {
            let job = if owed > 0 {
                jobs.try_recv().ok()
            } else {
                jobs.recv_timeout(Duration::from_millis(100)).ok()
            };
            match job {
                Some(LearnerJob::Episode(episode)) => {
                    owed += episode.len() as u64;
                    self.counters.online_steps += episode.len();
                    self.counters.episodes += 1;
                    if let Err(e) = self.buffers.push_online(episode) {
                        tracing::error!("an observed episode could not be stored: {e:#}");
                    }
                }
                Some(LearnerJob::Save(reply)) => {
                    let _ = reply.send(self.save());
                }
                None => {}
            }
            if owed > 0 && self.buffers.has_data() {
                let skipped = self.learner.skipped_updates;
                match self.update() {
                    Ok(_) if self.learner.skipped_updates > skipped => {
                        tracing::warn!("an update with a non-finite loss or gradient was skipped");
                        self.shared.skipped_updates.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(metrics) => self.publish(&metrics),
                    Err(e) => tracing::error!("an update failed: {e:#}"),
                }
                owed -= 1;
                let mut progress = self.shared.progress.lock().unwrap_or_else(|p| p.into_inner());
                progress.pending_updates = progress.pending_updates.saturating_sub(1);
            }
        }
    }

    fn update(&mut self) -> anyhow::Result<UpdateMetrics> {
        crate::train::update_on_buffers(
            &mut self.learner,
            &mut self.buffers,
            &self.config,
            true,
            self.device,
            &mut self.rng,
        )
    }

    /// Copies the new weights into the acting model and records the losses; a model with a
    /// non-finite weight is not published.
    fn publish(&self, metrics: &UpdateMetrics) {
        let poisoned = self.learner.model.non_finite_weights();
        if !poisoned.is_empty() {
            tracing::error!(weights = poisoned.join(", "), "not published: non-finite weights");
            self.shared.skipped_updates.fetch_add(1, Ordering::Relaxed);
            return;
        }
        {
            let mut acting = self.shared.acting.lock().unwrap_or_else(|p| p.into_inner());
            self.learner.model.copy_weights_into(&mut acting.model);
            acting.updates = self.learner.updates;
        }
        let mut progress = self.shared.progress.lock().unwrap_or_else(|p| p.into_inner());
        progress.losses = metrics.named().into_iter().map(|(k, v)| (k.to_owned(), v)).collect();
    }

    /// Writes the learner's checkpoint beside the served one, named by its update count.
    fn save(&self) -> Result<SaveReply, Error> {
        let path = self.run_dir.join(checkpoint::served_name(self.learner.updates));
        checkpoint::save_as(&path, &self.learner, self.counters)
            .map_err(|e| Error::internal(format!("{e:#}")))?;
        Ok(SaveReply { path: path.display().to_string(), updates: self.learner.updates as u64 })
    }
}
