//! The host's unit tests.

use super::*;
use fowm_proto::{Array, ClientKey, StepOutcome};
use std::sync::mpsc::Receiver;

type Reply = Receiver<Result<Vec<u8>, Error>>;

fn job(op: EnvOp, body: Vec<u8>) -> (Job, Reply) {
    let (tx, rx) = mpsc::channel();
    let reply = Box::new(move |r| tx.send(r).unwrap());
    (Job { op, body, reply, deadline: None, request: 0 }, rx)
}

fn run(host: &Host, key: &Identity, id: EnvId, op: EnvOp, body: Vec<u8>) -> Result<Vec<u8>, Error> {
    let (job, rx) = job(op, body);
    host.dispatch(&(*key).into(), id, job);
    rx.recv().unwrap()
}

fn make(host: &Host, key: Identity) -> EnvId {
    host.make("xarm/reach", &EnvOptions::default(), None, key).unwrap().0
}

fn step_body(action: Vec<f32>) -> Vec<u8> {
    encode(&StepRequest::new(Array::from_f32(action)))
}

#[test]
fn instances_step_independently_and_close() {
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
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
    assert_eq!(host.status(Some(&key), false).iter().map(|e| e.env_id).collect::<Vec<_>>(), [b]);
    assert_eq!(host.shutdown(Duration::from_secs(5)), 0);
    assert!(host.is_empty());
}

#[test]
fn a_repeated_request_gets_the_first_reply_without_the_env_running_again() {
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
    let id = make(&host, key);
    let numbered = |op, body, number| {
        let (mut job, reply) = job(op, body);
        job.request = number;
        host.dispatch(&key.into(), id, job);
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
    let (victim, attacker) =
        (Identity::Key(ClientKey::random()), Identity::Key(ClientKey::random()));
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
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
    let err = host.make("xarm/dance", &EnvOptions::default(), None, key).unwrap_err();
    assert_eq!(err.code, ErrorCode::UnknownTask);
    assert!(err.message.contains("xarm/reach"), "{}", err.message);
    let id = make(&host, key);
    run(&host, &key, id, EnvOp::Reset, vec![]).unwrap();
    let u8_action = Array::from_u8(vec![3], vec![0, 0, 0]).unwrap();
    let err = run(&host, &key, id, EnvOp::Step, encode(&StepRequest::new(u8_action))).unwrap_err();
    assert_eq!(err.code, ErrorCode::InvalidAction);
    assert!(err.message.contains("uint8"), "{}", err.message);
}

fn batch(
    host: &Host,
    key: &Identity,
    items: Vec<BatchItem>,
) -> Result<fowm_proto::BatchReply, Error> {
    let (tx, rx) = mpsc::channel();
    let reply = Box::new(move |r| tx.send(r).unwrap());
    host.dispatch_batch(&(*key).into(), &encode(&BatchRequest { items }), reply, None, 0);
    rx.recv().unwrap().and_then(|bytes| decode(&bytes, "batch reply"))
}

#[test]
fn instance_limits_are_enforced_and_closing_makes_room() {
    let limits = HostLimits { max_envs: 3, max_envs_per_client: 2, ..HostLimits::default() };
    let host = Host::new(limits);
    let (me, other) = (Identity::Key(ClientKey::random()), Identity::Key(ClientKey::random()));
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
fn the_key_pairs_of_one_account_share_its_quotas() {
    let limits =
        HostLimits { max_envs_per_client: 2, queued_per_client: 3, ..HostLimits::default() };
    let host = Host::new(limits);
    let pairs: Vec<Identity> = (0..3).map(|_| Identity::Key(ClientKey::random())).collect();
    let as_alice = |identity: Identity| Requester::new(identity, Some("alice"));
    let first =
        host.make("xarm/reach", &EnvOptions::default(), None, as_alice(pairs[0])).unwrap().0;
    let second =
        host.make("xarm/reach", &EnvOptions::default(), None, as_alice(pairs[1])).unwrap().0;
    let err =
        host.make("xarm/reach", &EnvOptions::default(), None, as_alice(pairs[2])).unwrap_err();
    assert_eq!(err.code, ErrorCode::TooManyEnvs);
    assert!(err.message.contains("account \"alice\""), "{}", err.message);
    // Another account, and the same key pair outside the account, have shares of their own.
    host.make("xarm/reach", &EnvOptions::default(), None, Requester::new(pairs[2], Some("bob")))
        .unwrap();
    host.make("xarm/reach", &EnvOptions::default(), None, pairs[2]).unwrap();
    // The env still belongs to the key pair that made it, not to the account.
    let (job_, reply) = job(EnvOp::Spec, vec![]);
    host.dispatch(&as_alice(pairs[1]), first, job_);
    assert_eq!(reply.recv().unwrap().unwrap_err().code, ErrorCode::UnknownEnv);
    // Queued work is counted over the account: slow renders fill alice's 3, whoever sends them.
    let render = encode(&RenderRequest { size: 1024 });
    let replies: Vec<Reply> = [(0, first), (1, second), (0, first), (1, second)]
        .into_iter()
        .map(|(pair, id)| {
            let (job_, reply) = job(EnvOp::Render, render.clone());
            host.dispatch(&as_alice(pairs[pair]), id, job_);
            reply
        })
        .collect();
    let refused = replies.into_iter().filter_map(|r| r.recv().unwrap().err()).collect::<Vec<_>>();
    assert!(refused.iter().all(|e| e.code == ErrorCode::Busy), "{refused:?}");
    assert!(!refused.is_empty(), "a fourth queued job of alice's went through");
    assert!(refused.iter().any(|e| e.message.contains("account \"alice\"")), "{refused:?}");
    host.shutdown(Duration::from_secs(5));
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
    let key = Identity::Key(ClientKey::random());
    let big = EnvOptions {
        obs: ObsMode::Rgb,
        image_size: 1024,
        frame_stack: 16,
        ..EnvOptions::default()
    };
    let err = host.make("xarm/reach", &big, None, key).unwrap_err();
    assert_eq!(err.code, ErrorCode::TooLarge);
    assert!(err.message.contains("32 MiB messages"), "{}", err.message);
    let medium =
        EnvOptions { obs: ObsMode::Rgb, image_size: 1024, frame_stack: 4, ..EnvOptions::default() };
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
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
    let ids: Vec<EnvId> = (0..3).map(|_| make(&host, key)).collect();
    let single = make(&host, key);
    let reply =
        batch(&host, &key, ids.iter().map(|&id| BatchItem::reset(id, Some(5))).collect()).unwrap();
    let first: fowm_proto::ResetOutcome = decode(
        &run(&host, &key, single, EnvOp::Reset, encode(&ResetRequest { seed: Some(5) })).unwrap(),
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
    assert!(batch(&host, &key, vec![no_action]).unwrap_err().message.contains("needs an action"));
    let status = host.status(Some(&key), false);
    assert_eq!(status.iter().map(|e| e.steps).sum::<u64>(), 4);
    assert_eq!(host.total_steps(), 4);
}

#[test]
fn autoreset_steps_reset_in_the_same_item_when_the_episode_ends() {
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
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
    assert_eq!(host.status(Some(&key), false).iter().find(|e| e.env_id == id).unwrap().resets, 2);
    let reset_with_autoreset = BatchItem { autoreset: true, ..BatchItem::reset(id, None) };
    let err = batch(&host, &key, vec![reset_with_autoreset]).unwrap_err();
    assert!(err.message.contains("autoreset is for steps"), "{err}");
}

#[test]
fn queues_are_bounded_and_cancelled_on_close() {
    let limits = HostLimits { queue_per_env: 2, queued_per_client: 5, ..HostLimits::default() };
    let host = Host::new(limits);
    let key = Identity::Key(ClientKey::random());
    let id = host
        .make("xarm/reach", &EnvOptions { obs: ObsMode::Rgb, ..EnvOptions::default() }, None, key)
        .unwrap()
        .0;
    // Slow work: large renders; the first runs, two wait, the rest are refused.
    let render = encode(&RenderRequest { size: 1024 });
    let replies: Vec<Reply> = (0..6)
        .map(|_| {
            let (job, rx) = job(EnvOp::Render, render.clone());
            host.dispatch(&key.into(), id, job);
            rx
        })
        .collect();
    let (close, closed) = job(EnvOp::Close, vec![]);
    host.dispatch(&key.into(), id, close);
    let results: Vec<Result<Vec<u8>, Error>> = replies.iter().map(|r| r.recv().unwrap()).collect();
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
    let key = Identity::Key(ClientKey::random());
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
    host.dispatch(&key.into(), id, stuck);
    running.recv().unwrap();
    let (queued, queued_reply) = job(EnvOp::Step, step_body(vec![0.0; 3]));
    host.dispatch(&key.into(), id, queued);
    // Without the deadline this would wait for the stuck worker forever.
    assert_eq!(host.shutdown(Duration::from_millis(100)), 1);
    release.send(()).unwrap();
    let answer = queued_reply.recv_timeout(Duration::from_secs(10)).unwrap();
    assert_eq!(answer.unwrap_err().code, ErrorCode::UnknownEnv);
}

#[test]
fn work_past_its_clients_deadline_is_dropped() {
    let (host, key) = (Host::default(), Identity::Key(ClientKey::random()));
    let id = make(&host, key);
    let (mut late, rx) = job(EnvOp::Reset, encode(&ResetRequest { seed: None }));
    late.deadline = Some(Instant::now() - Duration::from_millis(1));
    host.dispatch(&key.into(), id, late);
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
    let clock = Arc::new(ManualClock::default());
    let host = Host::with_clock(limits, clock.clone());
    let key = Identity::Key(ClientKey::random());
    let make_for =
        |owner| host.make("xarm/reach", &EnvOptions::default(), Some(owner), key).unwrap().0;
    let (mine, ghost, theirs) = (make_for("me"), make_for("never-existed"), make_for("them"));
    let alive = |ids: &[&str]| ids.iter().map(|s| s.to_string()).collect::<HashSet<_>>();
    // Within the grace nothing is reaped, even for owners not seen.
    assert!(host.reap_absent_owners(&alive(&["them"])).is_empty());
    clock.advance(Duration::from_millis(200));
    assert!(host.reap_absent_owners(&alive(&["them"])).is_empty(), "at the grace, not past it");
    clock.advance(Duration::from_millis(100));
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
    clock.advance(Duration::from_millis(300));
    assert!(host.reap_idle().is_empty(), "at the idle timeout, not past it");
    clock.advance(Duration::from_millis(400));
    assert_eq!(host.reap_idle(), vec![theirs]);
    assert!(host.is_empty());
    assert_eq!(host.total_reaped(), 3);
}

#[test]
fn an_owner_seen_again_within_the_grace_keeps_its_env_and_restarts_the_grace() {
    let limits = HostLimits { reap_grace: Duration::from_millis(200), ..HostLimits::default() };
    let clock = Arc::new(ManualClock::default());
    let host = Host::with_clock(limits, clock.clone());
    let key = Identity::Key(ClientKey::random());
    let mine = host.make("xarm/reach", &EnvOptions::default(), Some("me"), key).unwrap().0;
    let seen_s = || host.status(Some(&key), false)[0].owner_seen_s;
    let (me, nobody) = (HashSet::from(["me".to_owned()]), HashSet::new());
    assert_eq!(seen_s(), None, "not seen yet");
    assert!(host.reap_absent_owners(&me).is_empty());
    assert_eq!(seen_s(), Some(0.0));
    // A blink: gone for 150 ms, then back.
    clock.advance(Duration::from_millis(150));
    assert!(host.reap_absent_owners(&nobody).is_empty());
    assert_eq!(seen_s(), Some(0.15));
    assert!(host.reap_absent_owners(&me).is_empty());
    assert_eq!(seen_s(), Some(0.0));
    // Gone again: the grace counts from the last sighting, not from the first absence.
    clock.advance(Duration::from_millis(150));
    assert!(host.reap_absent_owners(&nobody).is_empty(), "300 ms after the blink began");
    clock.advance(Duration::from_millis(100));
    assert_eq!(host.reap_absent_owners(&nobody), vec![mine]);
}

#[test]
fn the_grace_starts_again_when_the_server_is_back_from_an_outage() {
    let limits = HostLimits { reap_grace: Duration::from_millis(200), ..HostLimits::default() };
    let clock = Arc::new(ManualClock::default());
    let host = Host::with_clock(limits, clock.clone());
    let key = Identity::Key(ClientKey::random());
    let mine = host.make("xarm/reach", &EnvOptions::default(), Some("me"), key).unwrap().0;
    assert!(host.reap_absent_owners(&HashSet::from(["me".to_owned()])).is_empty());
    // The server is cut off for 300 ms (it does not reap meanwhile), then back.
    clock.advance(Duration::from_millis(300));
    host.restart_grace();
    clock.advance(Duration::from_millis(150));
    assert!(host.reap_absent_owners(&HashSet::new()).is_empty(), "within the new grace");
    clock.advance(Duration::from_millis(100));
    assert_eq!(host.reap_absent_owners(&HashSet::new()), vec![mine]);
}
