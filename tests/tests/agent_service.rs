//! `fowm-agent serve` from Rust: the client library's `AgentClient`, and raw requests without a
//! caller or to unknown operations, which get error replies while the service keeps serving; and
//! the service under attack: over-long episodes, throw-away keys, a flood from one caller and a
//! poisoned checkpoint are refused while honest callers are served.

use fowm_client::{AgentClient, Client, SessionOptions};
use fowm_proto::{
    decode, ActRequest, AgentOp, Array, Caller, ClientKey, Error, ErrorCode, FieldSpec, Keys,
    ObsMode, Observation, ObserveRequest,
};
use fowm_tests::{eventually, on_a_free_port, unique_namespace, workspace_binary, ReadyProcess};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

fn agent_cli(args: &[&str]) {
    let out = Command::new(workspace_binary("fowm-agent")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Collects 2 reach episodes and pretrains a tiny agent on them in `dir`; returns its checkpoint.
fn tiny_agent(dir: &std::path::Path) -> std::path::PathBuf {
    let (data, run) = (dir.join("data"), dir.join("run"));
    let collect = ["collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2"];
    agent_cli(&[&collect[..], &["--episodes", "2", "--out", data.to_str().unwrap()]].concat());
    let tiny = "mlp_dim=32 batch_size=16 num_samples=16 num_elites=4 iterations=1 eval_episodes=1 offline_steps=2 train_steps=0";
    let mut train = vec!["train", "--task", "xarm/reach", "--dataset", data.to_str().unwrap()];
    train.extend(["--out", run.to_str().unwrap()]);
    for set in tiny.split(' ') {
        train.extend(["--set", set]);
    }
    agent_cli(&train);
    run.join("checkpoint.safetensors")
}

/// `fowm-agent serve` for xarm/reach on `checkpoint` with `extra` flags: (endpoint, namespace,
/// process).
fn serve(checkpoint: &std::path::Path, extra: &[&str]) -> (String, String, ReadyProcess) {
    let namespace = unique_namespace();
    let (endpoint, agent) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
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
        ReadyProcess::spawn(command.args(extra), "fowm-agent serve rusty ready")
    });
    (endpoint, namespace, agent)
}

#[test]
fn the_rust_agent_client_acts_and_bad_requests_get_errors() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let (endpoint, namespace, _agent) = serve(&checkpoint, &[]);
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let agent = AgentClient::new(client, "rusty");
    let mut env = fowm_envs::make("xarm/reach").unwrap();
    let obs = env.reset(Some(0)).unwrap().obs;
    let action = agent.act(&obs, true, false).unwrap();
    assert_eq!(action.len(), 3);
    let status = agent.status().unwrap();
    assert_eq!((status.task.as_str(), status.learning, status.steps), ("xarm/reach", false, 0));
    // The loop's contract: the env it was trained in, what it observes, its episodes' length.
    assert_eq!(
        (status.env.obs, status.env.action_repeat, status.env.image_size),
        (ObsMode::State, 2, 84)
    );
    assert_eq!(FieldSpec::describe(&status.observations), "state float32[14]");
    assert_eq!(status.max_episode_steps, 25);
    let err = agent.save().unwrap_err();
    assert!(err.message.contains("without --learner-key-file"), "{err}");
    let wrong = fowm_proto::Observation::single("state", fowm_proto::Array::from_f32(vec![0.0; 4]));
    let err = agent.act(&wrong, false, false).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(
        err.message.contains(
            "the observation is state float32[4]; this agent observes state float32[14] \
             (xarm/reach with obs=state, image_size 84, action repeat 2)"
        ),
        "{err}"
    );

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
    let act =
        fowm_proto::encode(&fowm_proto::ActRequest { obs, t0: false, eval: true, owner: None });
    let err = raw(keys.agent_op("rusty", AgentOp::Act), act);
    assert!(err.message.contains("caller attachment"), "{err}");
    let err = raw(format!("{namespace}/agent/rusty/fly"), vec![]);
    assert!(err.message.contains("unknown agent operation"), "{err}");
    let err = raw(keys.agent_op("rusty", AgentOp::Status), vec![0xc1, 0x00]);
    assert_eq!(err.code, ErrorCode::BadRequest, "{err}");
    assert!(agent.status().is_ok(), "still serving");
}

/// A reach observation: the 14-dim state vector, all `x`.
fn state(x: f32) -> Observation {
    Observation::single("state", Array::from_f32(vec![x; 14]))
}

/// An `act` for agent "rusty" sent as a bare session with the secret key `key` (as a throw-away
/// client would), naming `owner` as its session; the agent's answer.
fn raw_act(
    session: &zenoh::Session,
    keys: &Keys,
    key: ClientKey,
    owner: Option<&str>,
) -> Result<(), Error> {
    let owner = owner.map(str::to_owned);
    let act = fowm_proto::encode(&ActRequest { obs: state(0.1), t0: true, eval: true, owner });
    let replies = session
        .get(keys.agent_op("rusty", AgentOp::Act))
        .payload(act)
        .attachment(fowm_proto::encode(&Caller::new(key, 10_000)))
        .timeout(Duration::from_secs(10))
        .wait()
        .unwrap();
    match replies.recv().unwrap().into_result() {
        Ok(_) => Ok(()),
        Err(e) => Err(decode(&e.payload().to_bytes(), "error reply").unwrap()),
    }
}

fn step(truncated: bool) -> ObserveRequest {
    ObserveRequest {
        obs: state(0.1),
        action: Array::from_f32(vec![0.0; 3]),
        reward: -0.2,
        next_obs: state(0.1),
        terminated: false,
        truncated,
        success: false,
    }
}

#[test]
fn episodes_end_within_the_tasks_length_and_idle_callers_make_room() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let (learner_key, key_file) = learner_key_file(dir.path());
    let extra =
        ["--learn", "--learner-key-file", key_file.to_str().unwrap(), "--caller-idle-timeout", "5"];
    let (endpoint, namespace, _agent) = serve(&checkpoint, &extra);
    let client = || Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let learner = AgentClient::new(client().with_key(learner_key), "rusty");
    // The task's episodes have 25 steps (50 env steps, each action repeated twice): the 25th must
    // end the episode, and a caller's episode cannot grow past it.
    for _ in 0..24 {
        learner.observe(&step(false)).unwrap();
    }
    let err = learner.observe(&step(false)).unwrap_err();
    assert!(err.message.contains("at most 25 steps"), "{err}");
    assert_eq!(learner.observe(&step(true)).unwrap().episodes, 1);
    // 63 throw-away keys and the learner fill the caller table; once they fall silent past the
    // idle timeout, a new caller is served.
    let session = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(&namespace).unwrap();
    let raw_act = |key: ClientKey| raw_act(&session, &keys, key, None);
    let started = std::time::Instant::now();
    for _ in 1..fowm_proto::MAX_AGENT_CALLERS {
        raw_act(ClientKey::random()).unwrap();
    }
    let newcomer = ClientKey::random();
    let err = raw_act(newcomer).unwrap_err();
    if started.elapsed() < Duration::from_secs(5) {
        // (A machine slower than that has forgotten the first callers already.)
        assert_eq!(err.code, ErrorCode::Busy, "{err}");
        assert!(err.message.contains("active clients already"), "{err}");
    }
    let served = eventually(Duration::from_secs(15), || raw_act(newcomer).is_ok());
    assert!(served, "the idle callers were never forgotten");
}

/// The learner key of a new key file in `dir`: (its text, the file).
fn learner_key_file(dir: &std::path::Path) -> (ClientKey, std::path::PathBuf) {
    let key_text = fowm_proto::EnvId::random().to_string();
    let key_file = dir.join("learner.key");
    std::fs::write(&key_file, format!("{key_text}\n")).unwrap();
    (key_text.parse().unwrap(), key_file)
}

#[test]
fn an_agent_that_does_not_learn_takes_no_observe_and_save_keeps_the_pretrained_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let pretrained = std::fs::read(&checkpoint).unwrap();
    let (key, key_file) = learner_key_file(dir.path());
    let run = checkpoint.parent().unwrap();
    // Served without --learn (and by its run folder): observe is refused, save writes nothing.
    let (endpoint, namespace, agent) =
        serve(run, &["--learner-key-file", key_file.to_str().unwrap()]);
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let learner = AgentClient::new(client.with_key(key), "rusty");
    let err = learner.observe(&step(false)).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("started without --learn"), "{err}");
    assert_eq!(learner.save().unwrap().path, checkpoint.display().to_string());
    drop((learner, agent));
    // With --learn, save writes a new checkpoint beside the pretrained one, which stays as it was.
    let (endpoint, namespace, _agent) =
        serve(&checkpoint, &["--learn", "--learner-key-file", key_file.to_str().unwrap()]);
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let learner = AgentClient::new(client.with_key(key), "rusty");
    for last in (0..25).map(|i| i == 24) {
        learner.observe(&step(last)).unwrap();
    }
    let saved = std::path::PathBuf::from(learner.save().unwrap().path);
    assert_eq!(saved.parent(), Some(run));
    assert!(saved.file_name().unwrap().to_str().unwrap().starts_with("served-"), "{saved:?}");
    assert!(saved.is_file());
    assert_eq!(
        std::fs::read(&checkpoint).unwrap(),
        pretrained,
        "the pretrained checkpoint is kept"
    );
}

#[test]
fn the_callers_of_gone_clients_make_room_before_the_idle_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    // Idle callers are kept an hour: only their clients' being gone can free the table.
    let (endpoint, namespace, _agent) = serve(&checkpoint, &["--caller-idle-timeout", "3600"]);
    let session = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(&namespace).unwrap();
    let raw_act = |key: ClientKey, owner: &str| raw_act(&session, &keys, key, Some(owner));
    // A live client, and callers that name sessions holding no token (clients that went away).
    let live = AgentClient::new(
        Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap(),
        "rusty",
    );
    live.act(&state(0.1), true, true).unwrap();
    for i in 1..fowm_proto::MAX_AGENT_CALLERS {
        raw_act(ClientKey::random(), &format!("gone{i}")).unwrap();
    }
    // The table is full; a newcomer whose own session is alive makes the agent look its
    // callers' clients up, forget the gone ones, and serve it.
    let newcomer = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    let newcomer = AgentClient::new(newcomer, "rusty");
    newcomer.act(&state(0.1), true, true).expect("the gone callers were forgotten");
    assert_eq!(newcomer.status().unwrap().callers, 2, "the live client's caller and the newcomer");
    live.act(&state(0.1), false, true).unwrap();
    raw_act(ClientKey::random(), "gone-later").unwrap();
    assert_eq!(live.status().unwrap().callers, 3);
}

#[test]
fn a_flood_from_one_caller_waits_behind_itself() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let (endpoint, namespace, _agent) = serve(&checkpoint, &[]);
    let keys = Keys::new(&namespace).unwrap();
    let session = SessionOptions::connect_to(&endpoint).open().unwrap();
    let victim = AgentClient::new(
        Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap(),
        "rusty",
    );
    victim.act(&state(0.1), true, false).unwrap(); // the victim's session and state are ready
    let (answered, busy) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let attacker = ClientKey::random();
    let act =
        fowm_proto::encode(&ActRequest { obs: state(0.1), t0: false, eval: false, owner: None });
    let flood: Vec<_> = (0..100)
        .map(|_| {
            let (answered, busy) = (answered.clone(), busy.clone());
            session
                .get(keys.agent_op("rusty", AgentOp::Act))
                .payload(act.clone())
                .attachment(fowm_proto::encode(&Caller::new(attacker, 60_000)))
                .timeout(Duration::from_secs(60))
                .callback(move |reply| match reply.result() {
                    Ok(_) => drop(answered.fetch_add(1, Ordering::SeqCst)),
                    Err(e) => {
                        let err: Error = decode(&e.payload().to_bytes(), "error").unwrap();
                        assert_eq!(err.code, ErrorCode::Busy, "{err}");
                        busy.fetch_add(1, Ordering::SeqCst);
                    }
                })
                .wait()
                .unwrap()
        })
        .collect();
    victim.act(&state(0.1), false, false).unwrap();
    let ahead = answered.load(Ordering::SeqCst);
    // At most the attacker's queue (8) and the one in service were served before the victim.
    assert!(ahead <= 9, "{ahead} of the attacker's requests went before the victim's");
    assert!(
        eventually(Duration::from_secs(60), || answered.load(Ordering::SeqCst)
            + busy.load(Ordering::SeqCst)
            == 100),
        "every flood request was answered"
    );
    assert!(busy.load(Ordering::SeqCst) >= 80, "the flood beyond its queue was told busy");
    drop(flood);
}

#[test]
fn a_checkpoint_with_non_finite_weights_does_not_act() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    poison_first_float_tensor(&checkpoint);
    let (endpoint, namespace, _agent) = serve(&checkpoint, &[]);
    let agent = AgentClient::new(
        Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap(),
        "rusty",
    );
    let err = agent.act(&state(0.1), true, true).unwrap_err();
    assert_eq!(err.code, ErrorCode::Internal, "{err}");
    assert!(err.message.contains("non-finite weights"), "{err}");
    assert!(agent.status().is_ok(), "still serving");
}

/// Writes NaN over the first value of the first float32 tensor of a safetensors file (an 8-byte
/// header length, a JSON header, then the data).
fn poison_first_float_tensor(path: &std::path::Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    let (_, tensor) = header
        .as_object()
        .unwrap()
        .iter()
        .find(|(name, t)| name.starts_with("model.") && t["dtype"] == "F32")
        .expect("a float32 tensor of the model");
    let start = 8 + header_len + tensor["data_offsets"][0].as_u64().unwrap() as usize;
    bytes[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn the_agent_service_refuses_to_listen_beyond_loopback_without_access_control() {
    let out = Command::new(workspace_binary("fowm-agent"))
        .args(["serve", "--task", "xarm/reach", "--checkpoint", "/nonexistent/checkpoint"])
        .args(["--listen", "tcp/0.0.0.0:0"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("refusing to listen on tcp/0.0.0.0:0 without access control"),
        "{stderr}"
    );
    assert!(stderr.contains("--insecure"), "{stderr}");
}

#[test]
fn a_second_agent_of_one_name_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let (endpoint, namespace, _first) = serve(&checkpoint, &[]);
    let mut command = Command::new(workspace_binary("fowm-agent"));
    command.args(["serve", "--task", "xarm/reach", "--name", "rusty", "--namespace", &namespace]);
    command.args(["--connect", &endpoint, "--checkpoint", checkpoint.to_str().unwrap()]);
    let second = ReadyProcess::spawn(&mut command, "fowm-agent serve rusty ready");
    let log = second.err().expect("a second agent of one name started");
    assert!(log.contains("an agent named \"rusty\" already serves"), "{log}");
}

#[test]
fn an_oversized_body_is_refused_without_the_agent_holding_it() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_agent(dir.path());
    let (endpoint, namespace, agent_process) = serve(&checkpoint, &[]);
    let keys = Keys::new(&namespace).unwrap();
    let before = fowm_tests::peak_rss_mib(agent_process.pid());
    let attacker = SessionOptions::connect_to(&endpoint).open().unwrap();
    let body = vec![0x91u8; 128 << 20];
    // zenoh refuses a message over the agent's limit in its transport; whatever the attacker sees,
    // the agent neither holds the body nor stops serving.
    let _ = attacker
        .get(keys.agent_op("rusty", AgentOp::Act))
        .payload(body)
        .attachment(fowm_proto::encode(&Caller::new(ClientKey::random(), 1000)))
        .timeout(Duration::from_secs(5))
        .wait()
        .map(|replies| replies.recv());
    drop(attacker);
    let grown = fowm_tests::peak_rss_mib(agent_process.pid()).saturating_sub(before);
    assert!(grown < 64, "a 128 MiB body grew the agent by {grown} MiB");
    let agent = AgentClient::new(
        Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap(),
        "rusty",
    );
    assert_eq!(agent.act(&state(0.1), true, true).unwrap().len(), 3, "still serving");
}
