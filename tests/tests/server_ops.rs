//! The server as a lab runs it: limits, reaping, status, batches, renders, discovery through a
//! router, user/password authentication and graceful shutdown, each against real processes.

use fowm_client::{Client, Mode, SessionOptions};
use fowm_envs::{Env, EnvOptions, ObsMode};
use fowm_proto::{
    decode, encode, Array, BatchItem, Caller, ClientKey, EnvId, ErrorCode, Keys, MakeReply,
    MakeRequest, ServerOp,
};
use fowm_tests::{
    eventually, on_a_free_port, router_and_servers, unique_namespace, workspace_binary,
    ServerProcess,
};
use std::process::Command;
use std::time::{Duration, Instant};
use zenoh::Wait;

#[test]
fn the_instance_limit_and_the_idle_timeout_hold_over_the_wire() {
    let server = ServerProcess::start_with(&["--max-envs", "2", "--idle-timeout", "1"]);
    let client = server.client();
    let mut a = client.make(None, "xarm/reach").unwrap();
    let _b = client.make(None, "xarm/reach").unwrap();
    let err = client.make(None, "xarm/reach").err().unwrap();
    assert_eq!(err.code, ErrorCode::TooManyEnvs, "{err}");
    a.close().unwrap();
    let mut c = client.make(None, "xarm/reach").unwrap();
    c.reset(Some(0)).unwrap();
    // Nothing touches c for longer than the idle timeout: the server closes it (status is a
    // server request, so watching for it does not touch c).
    let reaped = eventually(Duration::from_secs(10), || {
        client.status(&server.name).is_ok_and(|status| status.envs.is_empty())
    });
    assert!(reaped, "the idle env was not reaped");
    assert_eq!(c.step(&[0.0; 3]).unwrap_err().code, ErrorCode::UnknownEnv);
    let status = client.status(&server.name).unwrap();
    assert_eq!(status.reaped, 2, "{status:?}");
    assert!(status.envs.is_empty(), "{status:?}");
    assert_eq!((status.max_envs, status.idle_timeout_s), (2, 1.0));
}

/// Makes an env on `server` through a raw session, as the client `owner` with `key`.
fn raw_make(
    session: &zenoh::Session,
    server: &ServerProcess,
    owner: &str,
    key: ClientKey,
) -> EnvId {
    let keys = Keys::new(&server.namespace).unwrap();
    let make = MakeRequest {
        task: "xarm/reach".into(),
        options: EnvOptions::default(),
        owner: Some(owner.into()),
    };
    let replies = session
        .get(keys.server_op(&server.name, ServerOp::Make))
        .payload(encode(&make))
        .attachment(encode(&Caller::new(key, 10_000)))
        .wait()
        .unwrap();
    let sample = replies.recv().unwrap().into_result().unwrap();
    decode::<MakeReply>(&sample.payload().to_bytes(), "make reply").unwrap().env_id
}

#[test]
fn a_blink_shorter_than_the_grace_closes_nothing() {
    // A long grace, so that nothing here races it: the server's status shows it lose sight of
    // the owner and see it again (the grace's arithmetic is the host's unit tests', on a
    // manual clock).
    let server = ServerProcess::start_with(&["--reap-grace", "60"]);
    let keys = Keys::new(&server.namespace).unwrap();
    let key = ClientKey::random();
    // The key's holder, whose status lists the env, watches under another client id.
    let observer = server.client().with_key(key);
    let seen_s = || observer.status(&server.name).unwrap().envs[0].owner_seen_s;
    let session = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let token = session.liveliness().declare_token(keys.client("blinky")).wait().unwrap();
    raw_make(&session, &server, "blinky", key);
    assert!(eventually(Duration::from_secs(10), || seen_s().is_some()), "the owner was never seen");
    // A router hiccup: the token goes away, the server notices, then it is back.
    drop(token);
    assert!(
        eventually(Duration::from_secs(10), || seen_s() > Some(1.5)),
        "the absence went unseen"
    );
    let _token = session.liveliness().declare_token(keys.client("blinky")).wait().unwrap();
    assert!(eventually(Duration::from_secs(10), || seen_s() < Some(1.5)), "not seen again");
    let status = observer.status(&server.name).unwrap();
    assert_eq!((status.hosted, status.reaped), (1, 0), "a short absence closed the env");
}

#[test]
fn envs_of_a_client_gone_longer_than_the_grace_are_closed() {
    let server = ServerProcess::start_with(&["--reap-grace", "1"]);
    let keys = Keys::new(&server.namespace).unwrap();
    let observer = server.client();
    let hosted = || observer.status(&server.name).unwrap().hosted;
    // A raw client: its liveliness token, and makes that name it (or nobody) as the owner.
    let session = SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let token = session.liveliness().declare_token(keys.client("crashy")).wait().unwrap();
    let key = ClientKey::random();
    raw_make(&session, &server, "crashy", key);
    raw_make(&session, &server, "never-existed", key);
    assert_eq!(hosted(), 2);
    // An owner that never held a token is closed after the grace, a live one is kept.
    assert!(eventually(Duration::from_secs(5), || hosted() == 1), "the ghost's env outlived it");
    // The client vanishes without closing its env (as a crashed process would).
    drop(token);
    session.close().wait().unwrap();
    assert!(
        eventually(Duration::from_secs(5), || hosted() == 0),
        "the orphaned env was not closed"
    );
    // A typed client's envs carry its id as owner.
    let env = observer.make(None, "xarm/reach").unwrap();
    let status = observer.status(&server.name).unwrap();
    assert_eq!(status.envs[0].owner.as_deref(), Some(observer.id()));
    assert_eq!(status.reaped, 2);
    drop(env);
}

#[test]
fn status_counts_steps_and_errors() {
    let server = ServerProcess::start();
    let client = server.client();
    let mut env = client.make(None, "xarm/reach").unwrap();
    env.reset(Some(1)).unwrap();
    for _ in 0..5 {
        env.step(&[0.1, 0.0, 0.0]).unwrap();
    }
    env.step(&[0.0; 2]).unwrap_err();
    let status = client.status(&server.name).unwrap();
    let mine = &status.envs[0];
    assert_eq!(
        (mine.task.as_str(), mine.resets, mine.steps, mine.errors, mine.crashed),
        ("xarm/reach", 1, 5, 1, false)
    );
    assert_eq!(status.steps, 5);
    assert!(status.requests >= 8 && status.errors >= 1, "{status:?}");
    assert!(status.uptime_s > 0.0);
}

#[test]
fn batches_step_many_envs_in_one_round_trip_exactly_as_single_envs() {
    let server = ServerProcess::start();
    let client = server.client();
    let options = EnvOptions { obs: ObsMode::All, image_size: 32, ..Default::default() };
    let remote: Vec<_> =
        (0..4).map(|_| client.make_with(None, "xarm/push", &options).unwrap()).collect();
    let mut local: Vec<_> =
        (0..4).map(|_| fowm_envs::make_with("xarm/push", &options).unwrap()).collect();
    let ids: Vec<EnvId> = remote.iter().map(|e| e.env_id()).collect();
    let seeds = [7, 14, 21, 28];
    let resets = client
        .batch(
            &server.name,
            ids.iter().zip(seeds).map(|(&id, s)| BatchItem::reset(id, Some(s))).collect(),
        )
        .unwrap();
    for ((result, env), seed) in resets.into_iter().zip(&mut local).zip(seeds) {
        assert_eq!(result.unwrap().obs, env.reset(Some(seed)).unwrap().obs);
    }
    for t in 0..3 {
        let actions: Vec<Vec<f32>> =
            (0..4).map(|i| vec![0.2 * i as f32 - 0.3, 0.1 * t as f32, -0.2]).collect();
        let items = ids
            .iter()
            .zip(&actions)
            .map(|(&id, a)| BatchItem::step(id, Array::from_f32(a.clone())))
            .collect();
        let steps = client.batch(&server.name, items).unwrap();
        for ((result, env), action) in steps.into_iter().zip(&mut local).zip(&actions) {
            let got = result.unwrap();
            let want = env.step(action).unwrap();
            assert_eq!(
                (got.obs, got.reward, got.terminated, got.truncated, got.info),
                (want.obs, want.reward, want.terminated, want.truncated, want.info)
            );
        }
    }
    // Errors are per item: a bad action and an unknown env leave the other items' steps done.
    let items = vec![
        BatchItem::step(ids[0], Array::from_f32(vec![0.0; 2])),
        BatchItem::step(ids[1], Array::from_f32(vec![0.0; 3])),
        BatchItem::step(EnvId::random(), Array::from_f32(vec![0.0; 3])),
    ];
    let results = client.batch(&server.name, items).unwrap();
    assert_eq!(results[0].as_ref().unwrap_err().code, ErrorCode::InvalidAction);
    assert!(results[1].is_ok());
    assert_eq!(results[2].as_ref().unwrap_err().code, ErrorCode::UnknownEnv);
}

#[test]
fn render_returns_a_frame_at_the_requested_size() {
    let server = ServerProcess::start();
    let client = server.client();
    let mut remote = client.make(None, "xarm/lift").unwrap();
    let mut local = fowm_envs::make("xarm/lift").unwrap();
    remote.reset(Some(3)).unwrap();
    local.reset(Some(3)).unwrap();
    for size in [16, 96] {
        let frame = remote.render(size).unwrap();
        assert_eq!(frame.shape(), [3, size as usize, size as usize]);
        assert_eq!(frame, local.render(size).unwrap(), "size {size}");
    }
    let err = remote.render(0).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("size = 0"), "{}", err.message);
}

#[test]
fn two_servers_and_a_client_meet_through_a_router() {
    let (router_endpoint, namespace, _router, servers) = router_and_servers(&["left", "right"]);
    let client = Client::open(&SessionOptions::connect_to(&router_endpoint), &namespace).unwrap();
    assert!(eventually(Duration::from_secs(10), || client.servers().unwrap().len() == 3));
    let listed: Vec<String> =
        client.list().unwrap().0.into_iter().map(|(info, _)| info.server).collect();
    assert_eq!(listed, ["left", "right", "router"]);
    for server in &servers {
        let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
        assert_eq!(env.server(), server.name);
        env.reset(Some(0)).unwrap();
        env.step(&[0.1, 0.1, 0.1]).unwrap();
    }
    // The CLI lists them too.
    let out = Command::new(workspace_binary("fowm-server"))
        .args(["list", "--connect", &router_endpoint, "--namespace", &namespace])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout} {}", String::from_utf8_lossy(&out.stderr));
    for name in ["left", "right", "router"] {
        assert!(stdout.contains(&format!("{name}  protocol 2")), "{stdout}");
    }
    assert!(stdout.contains("xarm/peg_in_box"), "{stdout}");
}

/// A zenoh config (JSON5) with user/password authentication.
fn auth_config(dir: &std::path::Path, name: &str, body: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, body).unwrap();
    path.to_str().unwrap().to_owned()
}

#[test]
fn with_user_password_auth_only_clients_with_credentials_get_envs() {
    let dir = tempfile::tempdir().unwrap();
    let dictionary = dir.path().join("users.txt");
    std::fs::write(&dictionary, "alice:wonderland\n").unwrap();
    let scouting_off = "scouting: { multicast: { enabled: false } }";
    let server_config = auth_config(
        dir.path(),
        "server.json5",
        &format!(
            "{{ {scouting_off}, transport: {{ auth: {{ usrpwd: {{ user: \"server\", password: \"s3rver\", dictionary_file: {:?} }} }} }} }}",
            dictionary.to_str().unwrap()
        ),
    );
    let good = auth_config(dir.path(), "alice.json5", &format!("{{ {scouting_off}, transport: {{ auth: {{ usrpwd: {{ user: \"alice\", password: \"wonderland\" }} }} }} }}"));
    let wrong = auth_config(dir.path(), "mallory.json5", &format!("{{ {scouting_off}, transport: {{ auth: {{ usrpwd: {{ user: \"alice\", password: \"guess\" }} }} }} }}"));
    let namespace = unique_namespace();
    let admin_text = EnvId::random().to_string(); // any 32 hex digits
    let admin: ClientKey = admin_text.parse().unwrap();
    let admin_file = dir.path().join("admin.key");
    std::fs::write(&admin_file, format!("{admin_text}\n")).unwrap();
    let (endpoint, server) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
        ServerProcess::try_spawn_with_env(
            endpoint,
            &namespace,
            "guarded",
            &[
                "--zenoh-config",
                &server_config,
                "--listen",
                endpoint,
                "--admin-key-file",
                admin_file.to_str().unwrap(),
            ],
            &[("FOWM_LOG", "trace")],
        )
    });

    let options = |config: Option<&str>| SessionOptions {
        mode: Mode::Client,
        connect: vec![endpoint.clone()],
        zenoh_config: config.map(Into::into),
        ..Default::default()
    };
    for (who, config) in [("no credentials", None), ("a wrong password", Some(wrong.as_str()))] {
        // The session cannot open (zenoh refuses the link), or if it does, nothing answers.
        if let Ok(client) = Client::open(&options(config), &namespace) {
            let client = client.with_timeout(Duration::from_secs(2));
            assert!(client.make(Some(&server.name), "xarm/reach").is_err(), "{who} made an env");
            assert!(client.batch(&server.name, vec![]).is_err(), "{who} reached the server");
        }
    }
    let client = Client::open(&options(Some(&good)), &namespace).unwrap();
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    env.reset(Some(0)).unwrap();
    env.step(&[0.0, 0.1, 0.0]).unwrap();
    assert_eq!(client.status(&server.name).unwrap().envs.len(), 1, "only alice's env exists");
    // The admin key sees every client's envs.
    let admin_view = Client::open(&options(Some(&good)), &namespace).unwrap().with_key(admin);
    assert_eq!(admin_view.status(&server.name).unwrap().envs.len(), 1);
    // Even at trace level, no password and no key reaches the log.
    let log = server.log();
    assert!(log.contains("TRACE") || log.contains("DEBUG"), "the server logged at trace level");
    for secret in ["s3rver", "wonderland", &admin_text] {
        assert!(!log.contains(secret), "the server's log shows a secret: {secret}");
    }
}

#[test]
fn sigterm_answers_the_queries_in_flight_then_exits() {
    let mut server = ServerProcess::start();
    let client = server.client().with_timeout(Duration::from_secs(20));
    let options = EnvOptions { action_repeat: 50, ..Default::default() };
    let envs: Vec<_> =
        (0..16).map(|_| client.make_with(None, "xarm/push", &options).unwrap()).collect();
    let ids: Vec<EnvId> = envs.iter().map(|e| e.env_id()).collect();
    client
        .batch(&server.name, ids.iter().map(|&id| BatchItem::reset(id, Some(1))).collect())
        .unwrap();
    let items: Vec<BatchItem> =
        ids.iter().map(|&id| BatchItem::step(id, Array::from_f32(vec![0.5, 0.5, 0.0]))).collect();
    let started = Instant::now();
    let (batch_client, name) = (client.clone(), server.name.clone());
    let in_flight = std::thread::spawn(move || batch_client.batch(&name, items));
    // The batch has reached the server once a first step of it is done (16 steps of 50 action
    // repeats take far longer than that on 2 cores).
    let arrived = eventually(Duration::from_secs(10), || {
        client.status(&server.name).is_ok_and(|s| s.envs.iter().any(|e| e.steps > 0))
    });
    assert!(arrived, "the batch never reached the server");
    let status = server.terminate();
    let results = in_flight.join().unwrap().expect("the batch in flight was answered");
    assert!(status.success(), "{status:?}");
    assert_eq!(results.len(), 16);
    assert!(results.iter().all(Result::is_ok), "{results:?}");
    assert!(
        started.elapsed() > Duration::from_millis(40),
        "the batch should still have been running"
    );
    std::mem::forget(envs); // their server is gone; do not send closes
}

#[test]
fn a_router_outage_longer_than_the_grace_closes_no_env() {
    let namespace = unique_namespace();
    let (endpoint, mut router) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
        let args = ["--mode", "router", "--listen", endpoint];
        ServerProcess::try_spawn_with_env(endpoint, &namespace, "router", &args, &[])
    });
    let lab_args = ["--mode", "client", "--connect", &endpoint, "--reap-grace", "5"];
    let _lab = ServerProcess::spawn(&endpoint, &namespace, "lab", &lab_args);
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let lab_seen = || client.servers().is_ok_and(|s| s.iter().any(|n| n == "lab"));
    assert!(eventually(Duration::from_secs(10), lab_seen), "the lab server joined");
    let mut env = client.make(Some("lab"), "xarm/reach").unwrap();
    env.reset(Some(0)).unwrap();
    let seen = || {
        client.status("lab").is_ok_and(|s| s.envs.first().is_some_and(|e| e.owner_seen_s.is_some()))
    };
    assert!(eventually(Duration::from_secs(10), seen), "the lab saw its client");
    // The router is gone for 3 s: the scenario itself, not a wait for something to happen. With
    // the time both sessions take to reconnect, the client is unseen for longer than the grace.
    router.kill();
    std::thread::sleep(Duration::from_secs(3));
    let _router = ServerProcess::spawn(
        &endpoint,
        &namespace,
        "router",
        &["--mode", "router", "--listen", &endpoint],
    );
    let stepped = eventually(Duration::from_secs(30), || env.step(&[0.0, 0.0, 0.1]).is_ok());
    assert!(stepped, "the env was closed by the outage");
    assert_eq!(client.status("lab").unwrap().reaped, 0);
}

#[test]
fn a_second_server_of_one_name_or_a_prior_claim_stops_the_new_server_with_the_reason() {
    let first = ServerProcess::start();
    let args = ["--mode", "client", "--connect", &first.endpoint];
    let second = ServerProcess::try_spawn_with_env(
        &first.endpoint,
        &first.namespace,
        &first.name,
        &args,
        &[],
    );
    let log = second.err().expect("the second server of one name started");
    assert!(log.contains(&format!("a server named {:?} already serves", first.name)), "{log}");
    // A rogue session that claimed a name first: the real server refuses to start beside it.
    let rogue = SessionOptions::connect_to(&first.endpoint).open().unwrap();
    let keys = Keys::new(&first.namespace).unwrap();
    let zid = rogue.zid().to_string();
    let _claim = rogue.liveliness().declare_token(keys.alive("lab", &zid)).wait().unwrap();
    let real =
        ServerProcess::try_spawn_with_env(&first.endpoint, &first.namespace, "lab", &args, &[]);
    let log = real.err().expect("the server started beside a rogue claim to its name");
    assert!(log.contains(&zid), "the holder is named: {log}");
    // The first server serves on.
    assert_eq!(first.client().info(&first.name).unwrap().server, first.name);
}
