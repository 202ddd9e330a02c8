//! The server against an attacker on the same zenoh network: a second process on loopback with no
//! special rights tries to drive another client's envs, forge the server's replies, squat its name
//! and exhaust its memory and queues.

use fowm_client::{Client, SessionOptions};
use fowm_envs::{Env, EnvOptions, ObsMode};
use fowm_proto::{
    decode, encode, Array, BatchItem, BatchReply, BatchRequest, Caller, ClientKey, EnvOp, Error,
    ErrorCode, Keys, MakeReply, MakeRequest, Observation, ResetRequest, ServerOp, ServerStatus,
    StepOutcome, StepRequest,
};
use fowm_tests::{on_a_free_port, peak_rss_mib, unique_namespace, ServerProcess};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The first reply to `body` on `key`, sent as the caller with `key`.
fn raw_reply(
    session: &zenoh::Session,
    key: &str,
    body: Vec<u8>,
    caller: ClientKey,
) -> Result<Vec<u8>, Error> {
    let replies = session
        .get(key)
        .payload(body)
        .attachment(encode(&Caller::new(caller, 10_000)))
        .timeout(Duration::from_secs(10))
        .wait()
        .unwrap();
    let reply = replies.recv().expect("a reply");
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().to_vec()),
        Err(err) => Err(decode(&err.payload().to_bytes(), "error reply").expect("decodes")),
    }
}

#[test]
fn another_key_can_neither_see_nor_touch_a_clients_envs() {
    let server = ServerProcess::start();
    let victim = server.client();
    let mut env = victim.make(Some(&server.name), "xarm/reach").unwrap();
    let first = env.reset(Some(3)).unwrap();

    let attacker = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let keys = Keys::new(&server.namespace).unwrap();
    let key = ClientKey::random();
    let id = env.env_id();
    let step = encode(&StepRequest::new(Array::from_f32(vec![1.0; 3])));
    let ops: [(EnvOp, Vec<u8>); 6] = [
        (EnvOp::Step, step),
        (EnvOp::Reset, encode(&ResetRequest { seed: Some(9) })),
        (EnvOp::Render, encode(&fowm_proto::RenderRequest { size: 32 })),
        (EnvOp::Spec, encode(&fowm_proto::Empty {})),
        (EnvOp::Expert, encode(&fowm_proto::Empty {})),
        (EnvOp::Close, encode(&fowm_proto::Empty {})),
    ];
    for (op, body) in ops {
        let err = raw_reply(&attacker, &keys.env_op(&server.name, id, op), body, key).unwrap_err();
        assert_eq!(err.code, ErrorCode::UnknownEnv, "{op:?}: {err}");
        assert!(err.message.contains("of yours"), "{err}");
    }
    // A blind batch naming the victim's id resets nothing.
    let batch = BatchRequest { items: vec![BatchItem::reset(id, Some(1))] };
    let reply =
        raw_reply(&attacker, &keys.server_op(&server.name, ServerOp::Batch), encode(&batch), key)
            .unwrap();
    let reply: BatchReply = decode(&reply, "batch reply").unwrap();
    assert_eq!(reply.results[0].error.as_ref().unwrap().code, ErrorCode::UnknownEnv);
    // Status tells the attacker how many envs there are, not which.
    let status = raw_reply(
        &attacker,
        &keys.server_op(&server.name, ServerOp::Status),
        encode(&fowm_proto::Empty {}),
        key,
    )
    .unwrap();
    let status: ServerStatus = decode(&status, "status").unwrap();
    assert_eq!(status.hosted, 1);
    assert!(status.envs.is_empty(), "{status:?}");

    // The victim's episode went on untouched: it steps exactly as an in-process env from the
    // same seed.
    let mut local = fowm_envs::make("xarm/reach").unwrap();
    assert_eq!(local.reset(Some(3)).unwrap().obs, first.obs);
    let (ours, theirs) =
        (env.step(&[0.2, 0.0, 0.0]).unwrap(), local.step(&[0.2, 0.0, 0.0]).unwrap());
    assert_eq!(ours.obs, theirs.obs);
    assert_eq!(victim.status(&server.name).unwrap().envs[0].resets, 1);
}

/// A rogue that answers every request on the server's keys with `reply`, and returns its session.
fn rogue_queryable(endpoint: &str, key: String, reply: Vec<u8>) -> zenoh::Session {
    let session = SessionOptions::connect_to(endpoint).open().unwrap();
    let queryable = session
        .declare_queryable(key)
        .complete(true)
        .callback(move |query| {
            let _ = query.reply(query.key_expr().clone(), reply.clone()).wait();
        })
        .wait()
        .unwrap();
    std::mem::forget(queryable); // lives as long as the session
    session
}

#[test]
fn forged_replies_from_a_rogue_queryable_are_ignored() {
    let server = ServerProcess::start();
    let forged = StepOutcome {
        obs: Observation::default(),
        reward: 1e9,
        terminated: false,
        truncated: false,
        info: Default::default(),
        reset: None,
    };
    let _rogue =
        rogue_queryable(&server.endpoint, format!("{}/srv/**", server.namespace), encode(&forged));
    let client = server.client();
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    env.reset(Some(0)).unwrap();
    for _ in 0..20 {
        let outcome = env.step(&[0.0; 3]).unwrap();
        assert!(outcome.reward.abs() < 10.0, "accepted a forged reward {}", outcome.reward);
        assert!(!outcome.obs.0.is_empty());
    }
    // A fresh client's status is the server's, not the rogue's (whose bytes are no status).
    let status = server.client().status(&server.name).unwrap();
    assert_eq!(status.server, server.name);
}

#[test]
fn rogue_tokens_neither_capture_nor_break_make_without_a_server_name() {
    let server = ServerProcess::start();
    let keys = Keys::new(&server.namespace).unwrap();
    let rogue = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let zid = rogue.zid().to_string();
    // Named to sort first, and silent: make with no server name passes over it.
    let _silent = rogue.liveliness().declare_token(keys.alive("!rogue", &zid)).wait();
    let client = server.client();
    for _ in 0..3 {
        let env = client.make(None, "xarm/reach").unwrap();
        assert_eq!(env.server(), server.name);
    }
    // A token claiming the server's own name from another session: the name is contested, and
    // the client says so instead of sending it work.
    let _posing = rogue.liveliness().declare_token(keys.alive(&server.name, &zid)).wait();
    let fresh = server.client();
    let err = fresh.make(Some(&server.name), "xarm/reach").err().unwrap();
    assert_eq!(err.code, ErrorCode::Unavailable, "{err}");
    assert!(err.message.contains("posing"), "{err}");
}

#[test]
fn a_server_that_never_answers_times_out_and_is_listed_as_silent() {
    let server = ServerProcess::start();
    let keys = Keys::new(&server.namespace).unwrap();
    // "mute": a token and a queryable that holds every query without answering.
    let mute = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let zid = mute.zid().to_string();
    let _token = mute.liveliness().declare_token(keys.alive("mute", &zid)).wait();
    let held = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let keep = held.clone();
    let _queryable = mute
        .declare_queryable(format!("{}/srv/mute/**", server.namespace))
        .complete(true)
        .callback(move |query| keep.lock().unwrap().push(query))
        .wait()
        .unwrap();
    let client = server.client().with_timeout(Duration::from_millis(800));
    let err = client.status("mute").unwrap_err();
    assert_eq!(err.code, ErrorCode::Timeout, "{err}");
    let (listed, silent) = client.list().unwrap();
    assert_eq!(listed.len(), 1, "the real server is listed");
    assert_eq!(silent.len(), 1, "{silent:?}");
    assert_eq!((silent[0].0.as_str(), silent[0].1.code), ("mute", ErrorCode::Timeout));
}

#[test]
fn a_handle_from_before_a_server_restart_reaches_no_env_of_the_new_one() {
    let namespace = unique_namespace();
    let (router, _router) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
        let args = ["--mode", "router", "--listen", endpoint];
        ServerProcess::try_spawn_with_env(endpoint, &namespace, "router", &args, &[])
    });
    let start = || {
        ServerProcess::spawn(
            &router,
            &namespace,
            "lab",
            &["--mode", "client", "--connect", &router],
        )
    };
    let mut first = start();
    let old_client = Client::open(&SessionOptions::connect_to(&router), &namespace).unwrap();
    let mut stale = old_client.make(Some("lab"), "xarm/reach").unwrap();
    stale.reset(Some(0)).unwrap();
    first.kill();
    // The killed server's name is free once the router has seen its session close (at once on
    // loopback; later under load, up to zenoh's lease): start the new one by that name when it is.
    let deadline = Instant::now() + Duration::from_secs(15);
    let _second = loop {
        let args = ["--mode", "client", "--connect", router.as_str()];
        match ServerProcess::try_spawn_with_env(&router, &namespace, "lab", &args, &[]) {
            Ok(server) => break server,
            Err(log) if log.contains("already serves") && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(200))
            }
            Err(log) => panic!("fowm-server exited before its ready line:\n{log}"),
        }
    };
    let new_client = Client::open(&SessionOptions::connect_to(&router), &namespace).unwrap();
    // The restarted server's token reaches a new client through the router a moment later (under
    // load, after the client's first look).
    let deadline = Instant::now() + Duration::from_secs(10);
    while !new_client.servers().unwrap().iter().any(|s| s == "lab") {
        assert!(Instant::now() < deadline, "the restarted server never announced itself");
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut fresh = new_client.make(Some("lab"), "xarm/reach").unwrap();
    fresh.reset(Some(0)).unwrap();
    let err = stale.step(&[0.0; 3]).unwrap_err();
    assert_eq!(err.code, ErrorCode::UnknownEnv, "{err}");
    assert_eq!(new_client.status("lab").unwrap().envs[0].steps, 0);
}

#[test]
fn an_oversized_body_is_refused_without_the_server_holding_it() {
    let server = ServerProcess::start();
    let client = server.client();
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    env.reset(Some(0)).unwrap();
    let before = peak_rss_mib(server.pid());
    let attacker = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let key = client.keys().env_op(&server.name, env.env_id(), EnvOp::Step);
    let body = vec![0x91u8; 256 << 20];
    // zenoh refuses a message over the server's limit in its transport; whatever the attacker
    // sees, the server neither holds the body nor stops serving.
    let _ = attacker
        .get(&key)
        .payload(body)
        .attachment(encode(&Caller::new(ClientKey::random(), 1000)))
        .timeout(Duration::from_secs(5))
        .wait()
        .map(|replies| replies.recv());
    drop(attacker);
    let grown = peak_rss_mib(server.pid()).saturating_sub(before);
    assert!(grown < 64, "a 256 MiB body grew the server by {grown} MiB");
    let client = server.client();
    let mut other = client.make(Some(&server.name), "xarm/reach").unwrap();
    other.reset(Some(0)).unwrap();
    other.step(&[0.0; 3]).unwrap();
}

#[test]
fn queued_bodies_are_bounded_and_the_rest_are_told_busy() {
    let server = ServerProcess::start();
    let keys = Keys::new(&server.namespace).unwrap();
    let session = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let key = ClientKey::random();
    // Slow steps: 50 physics steps and a 512² render each.
    let options =
        EnvOptions { obs: ObsMode::Rgb, image_size: 512, action_repeat: 50, ..Default::default() };
    let make = MakeRequest { task: "xarm/reach".into(), options, owner: None };
    let made =
        raw_reply(&session, &keys.server_op(&server.name, ServerOp::Make), encode(&make), key);
    let id = decode::<MakeReply>(&made.unwrap(), "make reply").unwrap().env_id;
    let step_key = keys.env_op(&server.name, id, EnvOp::Step);
    raw_reply(
        &session,
        &keys.env_op(&server.name, id, EnvOp::Reset),
        encode(&ResetRequest { seed: Some(0) }),
        key,
    )
    .unwrap();
    let before = peak_rss_mib(server.pid());
    // A few valid steps, then 300 bodies of almost 1 MiB each, all at once: a valid action
    // padded with an unknown field, refused only when its turn comes.
    let valid = encode(&StepRequest::new(Array::from_f32(vec![0.0; 3])));
    let padded = {
        let action = encode(&Array::from_f32(vec![0.0; 3]));
        let action: rmpv::Value = rmpv::decode::read_value(&mut &action[..]).unwrap();
        let padding = rmpv::Value::Binary(vec![0; 1000 * 1024]);
        let mut out = Vec::new();
        let value = rmpv::Value::Map(vec![("action".into(), action), ("pad".into(), padding)]);
        rmpv::encode::write_value(&mut out, &value).unwrap();
        out
    };
    let pending: Vec<_> = std::iter::repeat_n(valid, 4)
        .chain(std::iter::repeat_n(padded, 300))
        .map(|body| {
            session
                .get(&step_key)
                .payload(body)
                .attachment(encode(&Caller::new(key, 30_000)))
                .timeout(Duration::from_secs(30))
                .wait()
                .unwrap()
        })
        .collect();
    let mut codes = std::collections::BTreeMap::new();
    for replies in pending {
        let code = match replies.recv().expect("a reply").result() {
            Ok(_) => "ok".to_owned(),
            Err(e) => decode::<Error>(&e.payload().to_bytes(), "error").unwrap().code.to_string(),
        };
        *codes.entry(code).or_insert(0) += 1;
    }
    assert!(codes.get("busy").copied().unwrap_or(0) > 0, "{codes:?}");
    assert_eq!(codes.values().sum::<i32>(), 304, "every request got a reply: {codes:?}");
    let grown = peak_rss_mib(server.pid()).saturating_sub(before);
    assert!(grown < 200, "300 queued bodies grew the server by {grown} MiB");
}

#[test]
fn make_options_that_need_too_much_memory_or_too_large_replies_are_refused() {
    let server = ServerProcess::start_with(&["--client-memory-mib", "150"]);
    let client = server.client();
    // 1024² frames stacked 16 deep: 48 MiB of observation, about 62 MiB of env.
    let big =
        EnvOptions { obs: ObsMode::Rgb, image_size: 1024, frame_stack: 16, ..Default::default() };
    let a = client.make_with(Some(&server.name), "xarm/reach", &big).unwrap();
    let b = client.make_with(Some(&server.name), "xarm/reach", &big).unwrap();
    let err = client.make_with(Some(&server.name), "xarm/reach", &big).err().unwrap();
    assert_eq!(err.code, ErrorCode::TooLarge, "{err}");
    assert!(err.message.contains("150 MiB"), "{err}");
    // Another client has a budget of its own.
    let other = server.client();
    other.make_with(Some(&server.name), "xarm/reach", &big).unwrap();
    // Two such observations in one batch reply would pass the 64 MiB message limit: the batch is
    // refused before any work, not dropped on its way back.
    let items = [a.env_id(), b.env_id()].map(|env_id| BatchItem::reset(env_id, Some(0)));
    let err = client.batch(&server.name, items.to_vec()).unwrap_err();
    assert_eq!(err.code, ErrorCode::TooLarge, "{err}");
    assert!(err.message.contains("split it"), "{err}");
}

/// Opens `n` TCP connections to `endpoint` (tcp/HOST:PORT) that never say a word.
fn silent_connections(endpoint: &str, n: usize) -> Vec<std::net::TcpStream> {
    let address = endpoint.trim_start_matches("tcp/");
    (0..n).map(|_| std::net::TcpStream::connect(address).expect("a TCP connection")).collect()
}

#[test]
fn silent_connections_before_any_handshake_neither_lock_clients_out_nor_stay_open() {
    use std::io::Read;
    let server = ServerProcess::start();
    // Past zenoh's default of 100 pending handshakes, below the server's bound.
    let attack = silent_connections(&server.endpoint, fowm_proto::ACCEPT_PENDING - 56);
    let started = Instant::now();
    let client = server.client();
    assert_eq!(client.info(&server.name).unwrap().server, server.name, "a client gets through");
    // The server closes each silent connection after its accept timeout.
    let timeout = Duration::from_millis(fowm_proto::ACCEPT_TIMEOUT_MS);
    for mut stream in attack.into_iter().take(5) {
        stream.set_read_timeout(Some(4 * timeout)).unwrap();
        let read = stream.read(&mut [0u8; 64]);
        let closed = match &read {
            Ok(n) => *n == 0,
            Err(e) => {
                !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut)
            }
        };
        assert!(closed, "a silent connection stayed open: {read:?}");
    }
    assert!(started.elapsed() < 4 * timeout, "closed after the accept timeout");
}
