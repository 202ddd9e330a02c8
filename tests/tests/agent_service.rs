//! `fowm-agent serve` from Rust: the client library's `AgentClient`, and raw requests without a
//! caller or to unknown operations, which get error replies while the service keeps serving.

use fowm_client::{AgentClient, Client, SessionOptions};
use fowm_proto::{decode, AgentOp, Error, ErrorCode, Keys};
use fowm_tests::{on_a_free_port, unique_namespace, workspace_binary, ReadyProcess};
use std::process::Command;
use std::time::Duration;
use zenoh::Wait;

fn agent_cli(args: &[&str]) {
    let out = Command::new(workspace_binary("fowm-agent")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn the_rust_agent_client_acts_and_bad_requests_get_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (data, run) = (dir.path().join("data"), dir.path().join("run"));
    let collect = ["collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2"];
    agent_cli(&[&collect[..], &["--episodes", "2", "--out", data.to_str().unwrap()]].concat());
    let tiny = "mlp_dim=32 batch_size=16 num_samples=16 num_elites=4 iterations=1 eval_episodes=1 offline_steps=2 train_steps=0";
    let mut train = vec!["train", "--task", "xarm/reach", "--dataset", data.to_str().unwrap()];
    train.extend(["--out", run.to_str().unwrap()]);
    for set in tiny.split(' ') {
        train.extend(["--set", set]);
    }
    agent_cli(&train);
    let namespace = unique_namespace();
    let checkpoint = run.join("checkpoint.safetensors");
    let (endpoint, _agent) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
        let mut command = Command::new(workspace_binary("fowm-agent"));
        command.args([
            "serve",
            "--task",
            "xarm/reach",
            "--name",
            "rusty",
            "--namespace",
            &namespace,
        ]);
        command.args(["--listen", endpoint, "--checkpoint", checkpoint.to_str().unwrap()]);
        ReadyProcess::spawn(&mut command, "fowm-agent serve rusty ready")
    });

    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let agent = AgentClient::new(client, "rusty");
    let mut env = fowm_envs::make("xarm/reach").unwrap();
    let obs = env.reset(Some(0)).unwrap().obs;
    let action = agent.act(&obs, true, false).unwrap();
    assert_eq!(action.len(), 3);
    let status = agent.status().unwrap();
    assert_eq!((status.task.as_str(), status.learning, status.steps), ("xarm/reach", false, 0));
    assert!(agent.save().unwrap().path.ends_with("checkpoint.safetensors"));
    let wrong = fowm_proto::Observation::single("state", fowm_proto::Array::from_f32(vec![0.0; 4]));
    let err = agent.act(&wrong, false, false).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("this agent observes"), "{err}");

    // Raw requests: no caller attachment, an unknown operation, a body that does not decode.
    let session = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(&namespace).unwrap();
    let raw = |key: String, body: Vec<u8>| -> Error {
        let replies =
            session.get(&key).payload(body).timeout(Duration::from_secs(10)).wait().unwrap();
        let reply = replies.recv().expect("a reply");
        let err = reply.result().expect_err("an error reply");
        decode(&err.payload().to_bytes(), "error reply").unwrap()
    };
    let act = fowm_proto::encode(&fowm_proto::ActRequest { obs, t0: false, eval: true });
    let err = raw(keys.agent_op("rusty", AgentOp::Act), act);
    assert!(err.message.contains("caller attachment"), "{err}");
    let err = raw(format!("{namespace}/agent/rusty/fly"), vec![]);
    assert!(err.message.contains("unknown agent operation"), "{err}");
    let err = raw(keys.agent_op("rusty", AgentOp::Status), vec![0xc1, 0x00]);
    assert_eq!(err.code, ErrorCode::BadRequest, "{err}");
    assert!(agent.status().is_ok(), "still serving");
}
