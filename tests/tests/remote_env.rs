//! A real fowm-server process stepped from Rust through RemoteEnv, and hit with bad input.

use fowm_envs::{Env, ErrorCode};
use fowm_proto::{decode, encode, Array, EnvOp, Error, ResetRequest, ServerOp, StepRequest};
use fowm_tests::ServerProcess;
use std::time::Duration;
use zenoh::Wait;

#[test]
fn remote_reach_matches_in_process_bit_for_bit() {
    let server = ServerProcess::start();
    let client = server.client();
    assert_eq!(client.servers().unwrap(), vec![server.name.clone()]);
    let info = client.info(&server.name).unwrap();
    assert!(info.tasks.iter().any(|t| t == "xarm/reach"), "{:?}", info.tasks);

    let mut remote = client.make(None, "xarm/reach").unwrap();
    let mut local = fowm_envs::make("xarm/reach").unwrap();
    assert_eq!(remote.spec(), local.spec());

    let r = remote.reset(Some(7)).unwrap();
    let l = local.reset(Some(7)).unwrap();
    assert_eq!(r, l);
    let mut steps = 0;
    loop {
        let t = steps as f32 * 0.3;
        let action = [t.sin(), t.cos(), -0.5];
        let r = remote.step(&action).unwrap();
        let l = local.step(&action).unwrap();
        assert_eq!(r, l, "step {steps}");
        steps += 1;
        if r.truncated {
            break;
        }
    }
    assert_eq!(steps, 50);
    // The episode is over until the next reset.
    assert_eq!(remote.step(&[0.0; 3]).unwrap_err().code, ErrorCode::EpisodeOver);
    remote.reset(None).unwrap();
    remote.close().unwrap();
    assert_eq!(remote.reset(None).unwrap_err().code, ErrorCode::UnknownEnv);
    // The server's log goes to a pipe, not a terminal: plain text, no colour codes.
    let log = server.log();
    assert!(log.contains("made env") && !log.contains('\u{1b}'), "{log}");
}

#[test]
fn remote_expert_actions_match_in_process() {
    let server = ServerProcess::start();
    let client = server.client();
    let mut remote = client.make(None, "xarm/push").unwrap();
    let mut local = fowm_envs::make("xarm/push").unwrap();
    remote.reset(Some(3)).unwrap();
    local.reset(Some(3)).unwrap();
    for step in 0..10 {
        let r = remote.expert_action().unwrap();
        let l = local.expert_action().unwrap();
        assert_eq!(r, l, "step {step}");
        assert_eq!(r.len(), 3);
        assert_eq!(remote.step(&r).unwrap(), local.step(&l).unwrap());
    }
}

/// Sends raw bytes to a key and returns the decoded error reply.
fn raw_error(session: &zenoh::Session, key: &str, body: Vec<u8>, caller: Option<&[u8]>) -> Error {
    let get = session.get(key).payload(body).timeout(Duration::from_secs(10));
    let replies = match caller {
        Some(attachment) => get.attachment(attachment.to_vec()).wait().unwrap(),
        None => get.wait().unwrap(),
    };
    let reply = replies.recv().expect("a reply");
    let err = reply.result().expect_err("an error reply");
    decode(&err.payload().to_bytes(), "error reply").expect("error replies decode")
}

#[test]
fn bad_input_gets_error_replies_and_the_server_keeps_serving() {
    let server = ServerProcess::start();
    let client = server.client().unsigned();
    let mut victim = client.make(Some(&server.name), "xarm/reach").unwrap();
    let mut bystander = client.make(Some(&server.name), "xarm/reach").unwrap();
    victim.reset(Some(1)).unwrap();
    bystander.reset(Some(2)).unwrap();

    let session = fowm_client::SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let keys = client.keys().clone();
    let step_key = keys.env_op(&server.name, victim.env_id(), EnvOp::Step);
    let step = |a: Vec<f32>| encode(&StepRequest::new(Array::from_f32(a)));
    let unknown = fowm_proto::EnvId::random();
    let caller = encode(&fowm_proto::Caller::new(client.key(), 10_000));

    let cases: Vec<(&str, String, Vec<u8>, ErrorCode, &str)> = vec![
        (
            "short action",
            step_key.clone(),
            step(vec![0.0; 2]),
            ErrorCode::InvalidAction,
            "2 elements",
        ),
        (
            "long action",
            step_key.clone(),
            step(vec![0.0; 4]),
            ErrorCode::InvalidAction,
            "4 elements",
        ),
        (
            "NaN action",
            step_key.clone(),
            step(vec![0.0, f32::NAN, 0.0]),
            ErrorCode::InvalidAction,
            "NaN",
        ),
        (
            "infinite action",
            step_key.clone(),
            step(vec![f32::INFINITY, 0.0, 0.0]),
            ErrorCode::InvalidAction,
            "inf",
        ),
        (
            "not msgpack",
            step_key.clone(),
            b"this is not msgpack".to_vec(),
            ErrorCode::BadRequest,
            "step request",
        ),
        ("empty step", step_key.clone(), vec![], ErrorCode::BadRequest, "action"),
        (
            "reset with a string seed",
            keys.env_op(&server.name, victim.env_id(), EnvOp::Reset),
            encode(&std::collections::BTreeMap::from([("seed", "seven")])),
            ErrorCode::BadRequest,
            "reset request",
        ),
        (
            "unknown task",
            keys.server_op(&server.name, ServerOp::Make),
            encode(&fowm_proto::MakeRequest {
                task: "xarm/juggle".into(),
                options: Default::default(),
                owner: None,
            }),
            ErrorCode::UnknownTask,
            "xarm/juggle",
        ),
        (
            "make garbage",
            keys.server_op(&server.name, ServerOp::Make),
            vec![0xc1, 0x00],
            ErrorCode::BadRequest,
            "make request",
        ),
        (
            "unknown env",
            keys.env_op(&server.name, unknown, EnvOp::Step),
            step(vec![0.0; 3]),
            ErrorCode::UnknownEnv,
            "no env with id",
        ),
        (
            "expert with a body",
            keys.env_op(&server.name, victim.env_id(), EnvOp::Expert),
            encode(&std::collections::BTreeMap::from([("noise", 0.5)])),
            ErrorCode::BadRequest,
            "expert request",
        ),
        (
            "expert garbage",
            keys.env_op(&server.name, victim.env_id(), EnvOp::Expert),
            vec![0xc1],
            ErrorCode::BadRequest,
            "expert request",
        ),
        (
            "expert of an unknown env",
            keys.env_op(&server.name, unknown, EnvOp::Expert),
            vec![],
            ErrorCode::UnknownEnv,
            "no env with id",
        ),
        (
            "unknown operation",
            format!("{}/srv/{}/env/{}/jump", keys.namespace(), server.name, victim.env_id()),
            vec![],
            ErrorCode::BadRequest,
            "jump",
        ),
    ];
    let err = raw_error(&session, &step_key, step(vec![0.0; 3]), None);
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("caller attachment"), "{}", err.message);
    let err = raw_error(&session, &step_key, step(vec![0.0; 3]), Some(b"\xc1junk"));
    assert!(err.message.contains("caller attachment"), "{}", err.message);
    for (what, key, body, code, needle) in cases {
        let err = raw_error(&session, &key, body, Some(&caller));
        assert_eq!(err.code, code, "{what}: {err}");
        assert!(
            err.message.contains(needle),
            "{what}: {:?} should mention {needle:?}",
            err.message
        );
        // The bystander keeps stepping, and so does the victim itself.
        bystander.step(&[0.1, 0.0, 0.0]).unwrap_or_else(|e| panic!("bystander after {what}: {e}"));
    }
    victim.step(&[0.0, 0.0, 0.1]).expect("the victim still steps after bad requests");

    // The typed client reports the same errors.
    let err = client.make(Some(&server.name), "xarm/juggle").err().unwrap();
    assert_eq!(err.code, ErrorCode::UnknownTask);
    assert_eq!(victim.step(&[0.0; 2]).unwrap_err().code, ErrorCode::InvalidAction);
    let reset: ResetRequest = ResetRequest { seed: Some(3) };
    assert!(decode::<ResetRequest>(&encode(&reset), "reset").is_ok());
}

#[test]
fn requests_to_a_dead_server_fail_fast_with_a_code() {
    let mut server = ServerProcess::start();
    let client = server.client().with_timeout(Duration::from_secs(3));
    let mut env = client.make(None, "xarm/reach").unwrap();
    env.reset(Some(0)).unwrap();
    server.kill();
    let started = std::time::Instant::now();
    let err = env.step(&[0.0; 3]).unwrap_err();
    assert!(matches!(err.code, ErrorCode::Unavailable | ErrorCode::Timeout), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5), "took {:?}", started.elapsed());
}

#[test]
fn sigterm_stops_the_server_cleanly() {
    let mut server = ServerProcess::start();
    let client = server.client();
    let mut env = client.make(None, "xarm/reach").unwrap();
    env.reset(None).unwrap();
    let status = server.terminate();
    assert!(status.success(), "{status:?}");
}

#[test]
fn remote_pixels_match_in_process_bit_for_bit() {
    use fowm_envs::{EnvOptions, ObsMode};
    let server = ServerProcess::start();
    let client = server.client();
    let options = EnvOptions {
        obs: ObsMode::All,
        image_size: 64,
        action_repeat: 2,
        frame_stack: 2,
        ..Default::default()
    };
    let mut remote = client.make_with(None, "xarm/push-sphere-obstacle", &options).unwrap();
    let mut local = fowm_envs::make_with("xarm/push-sphere-obstacle", &options).unwrap();
    assert_eq!(remote.spec(), local.spec());
    assert_eq!(remote.reset(Some(11)).unwrap(), local.reset(Some(11)).unwrap());
    for i in 0..5 {
        let action = [0.3, -0.2 * i as f32, 0.1];
        assert_eq!(remote.step(&action).unwrap(), local.step(&action).unwrap(), "step {i}");
    }
    let bad = EnvOptions { image_size: 5000, ..Default::default() };
    let err = client.make_with(None, "xarm/reach", &bad).err().unwrap();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("image_size"), "{}", err.message);
}
