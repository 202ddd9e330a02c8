//! Signed requests (issue 28): attacked as a listener on the same network would, with a session
//! that receives every request (`{ns}/srv/**`) and sends what it saw again. Requests carry no
//! secret; a sniffed one can be neither replayed nor altered; a client pinned to the server's
//! identity refuses a rogue that claims its name; the admin signs, and nothing of its key crosses
//! the wire.

use fowm_client::SigningKey;
use fowm_envs::Env;
use fowm_proto::{
    decode, encode, Array, Caller, Error, ErrorCode, ReplySeal, ServerInfo, StepRequest,
};
use fowm_tests::ServerProcess;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

/// A request as a sniffer saw it: (key expression, attachment, body).
type Sniffed = (String, Vec<u8>, Vec<u8>);

/// A session that receives every request under `prefix` and answers none.
struct Sniffer {
    seen: Arc<Mutex<Vec<Sniffed>>>,
    _queryable: zenoh::query::Queryable<()>,
    _barrier: zenoh::liveliness::LivelinessToken,
    session: zenoh::Session,
}

impl Sniffer {
    /// Starts listening on every request of `server`'s namespace; returns once the server
    /// routes them here (a token declared after the queryable, on the same link, is seen).
    fn start(server: &ServerProcess) -> Self {
        let (endpoint, prefix) = (&server.endpoint, format!("{}/srv", server.namespace));
        let session = fowm_client::SessionOptions::connect_to(endpoint).open().unwrap();
        let seen: Arc<Mutex<Vec<Sniffed>>> = Arc::default();
        let sink = seen.clone();
        let queryable = session
            .declare_queryable(format!("{prefix}/**"))
            .callback(move |query| {
                let bytes = |z: Option<&zenoh::bytes::ZBytes>| {
                    z.map(|z| z.to_bytes().into_owned()).unwrap_or_default()
                };
                let key = query.key_expr().as_str().to_owned();
                sink.lock().unwrap().push((key, bytes(query.attachment()), bytes(query.payload())));
            })
            .wait()
            .unwrap();
        let keys = fowm_proto::Keys::new(&server.namespace).unwrap();
        let barrier = keys.client(&format!("sniffer-{}", session.zid()));
        let token = session.liveliness().declare_token(&barrier).wait().unwrap();
        let observer = fowm_client::SessionOptions::connect_to(endpoint).open().unwrap();
        let seen_barrier = fowm_tests::eventually(Duration::from_secs(10), || {
            let replies = observer.liveliness().get(&barrier).wait().unwrap();
            replies.recv().is_ok_and(|reply| reply.result().is_ok())
        });
        assert!(seen_barrier, "the server never passed on {barrier}");
        Self { seen, _queryable: queryable, _barrier: token, session }
    }

    /// The last request it saw whose key ends with `suffix`: (key, attachment, body).
    fn last(&self, suffix: &str) -> Sniffed {
        let seen = self.seen.lock().unwrap();
        seen.iter().rev().find(|(k, ..)| k.ends_with(suffix)).cloned().expect("a sniffed request")
    }

    /// Sends `body` with `attachment` to `key`, as an attacker would; the server's answer.
    fn send(&self, key: &str, attachment: &[u8], body: &[u8]) -> Result<Vec<u8>, Error> {
        let replies = self
            .session
            .get(key)
            .payload(body.to_vec())
            .attachment(attachment.to_vec())
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        // The sniffer's own queryable answers nothing; the first reply is the server's.
        let reply = replies.recv().expect("a reply");
        match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(err) => {
                let sealed: fowm_proto::SealedError =
                    decode(&err.payload().to_bytes(), "sealed error").expect("a sealed error");
                Err(decode(&sealed.error, "error").unwrap())
            }
        }
    }
}

#[test]
fn a_sniffed_signed_step_can_be_neither_replayed_nor_altered_and_carries_no_secret() {
    let server = ServerProcess::start();
    let sniffer = Sniffer::start(&server);
    let client = server.client();
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    env.reset(Some(1)).unwrap();
    env.step(&[0.1, 0.1, 0.1]).unwrap();
    let id = env.env_id();
    let steps = || {
        let envs = client.status(&server.name).unwrap().envs;
        envs.iter().find(|e| e.env_id == id).expect("the env in status").steps
    };
    assert_eq!(steps(), 1);

    let (key, attachment, body) = sniffer.last("/step");
    let caller: Caller = decode(&attachment, "caller").unwrap();
    assert_eq!(caller.key, None, "no secret key on the wire");
    assert_eq!(caller.signer, client.signer());
    // The newest request sent again gets its first reply (a lost reply's repeat), not a step.
    sniffer.send(&key, &attachment, &body).unwrap();
    assert_eq!(steps(), 1, "a repeat does not step");
    // Once the client has moved on, the sniffed step is a replay.
    env.step(&[0.0, 0.0, 0.0]).unwrap();
    let err = sniffer.send(&key, &attachment, &body).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest, "{err}");
    assert!(err.message.contains("replayed"), "{err}");
    // Another action under the sniffed signature does not verify.
    let altered = encode(&StepRequest::new(Array::from_f32(vec![1.0, 1.0, 1.0])));
    let err = sniffer.send(&key, &attachment, &altered).unwrap_err();
    assert!(err.message.contains("does not verify"), "{err}");
    // Nor the sniffed signature on another env's key.
    let other = client.make(Some(&server.name), "xarm/reach").unwrap();
    let other_key = key.replace(&env.env_id().to_string(), &other.env_id().to_string());
    let err = sniffer.send(&other_key, &attachment, &body).unwrap_err();
    assert!(err.message.contains("does not verify"), "{err}");
    assert_eq!(steps(), 2, "only the client's own steps ran");
    env.close().unwrap();
}

#[test]
fn a_sniffed_signed_make_cannot_be_replayed() {
    let server = ServerProcess::start();
    let sniffer = Sniffer::start(&server);
    let client = server.client();
    let _env = client.make(Some(&server.name), "xarm/reach").unwrap();
    let (key, attachment, body) = sniffer.last("/make");
    let err = sniffer.send(&key, &attachment, &body).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest, "{err}");
    assert!(err.message.contains("replayed"), "{err}");
    assert_eq!(client.status(&server.name).unwrap().hosted, 1, "no second env was made");
}

#[test]
fn a_client_pinned_to_the_servers_identity_refuses_a_rogue_that_claims_its_name() {
    let server = ServerProcess::start();
    let client = server.client();
    client.pin(&server.name, server.identity());
    assert!(client.info(&server.name).is_ok());
    // The rogue: a token claiming the name, and a queryable that answers every request first,
    // with forged replies sealed by its own key.
    let rogue = fowm_client::SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let keys = fowm_proto::Keys::new(&server.namespace).unwrap();
    let rogue_key = SigningKey::generate();
    let answered = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counter = answered.clone();
    let _token = rogue
        .liveliness()
        .declare_token(keys.alive(&server.name, &rogue.zid().to_string()))
        .wait()
        .unwrap();
    let _queryable = rogue
        .declare_queryable(format!("{}/srv/{}/**", server.namespace, server.name))
        .complete(true)
        .callback(move |query| {
            let forged = encode(&ServerInfo {
                server: "forged".into(),
                version: fowm_proto::PROTOCOL_VERSION.into(),
                tasks: vec!["rogue/task".into()],
            });
            let caller = fowm_client::caller_of(&query).unwrap().unwrap();
            let seal: ReplySeal = rogue_key.seal(&caller.signature.unwrap(), true, &forged);
            query.reply(query.key_expr().clone(), forged).attachment(encode(&seal)).wait().unwrap();
            counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .wait()
        .unwrap();
    // An unpinned client sees two sessions claim the name and trusts neither.
    let unpinned = server.client();
    assert!(fowm_tests::eventually(Duration::from_secs(5), || {
        unpinned.info(&server.name).is_err_and(|e| e.message.contains("posing as the server"))
    }));
    // The pinned one takes the server's sealed replies only, whoever answers first.
    for _ in 0..5 {
        let info = client.info(&server.name).unwrap();
        assert_eq!(info.server, server.name);
        assert!(info.tasks.iter().any(|t| t == "xarm/reach"), "{:?}", info.tasks);
    }
    // (The rogue's callback may still run when the server's reply has come: wait for it.)
    let rogue_answered = || answered.load(std::sync::atomic::Ordering::Relaxed) >= 5;
    assert!(
        fowm_tests::eventually(Duration::from_secs(5), rogue_answered),
        "the rogue answered each"
    );
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    env.reset(Some(3)).unwrap();
    env.close().unwrap();
    // A client pinned to another key refuses the server too.
    let wrong = server.client();
    wrong.pin(&server.name, SigningKey::generate().public());
    let err = wrong.with_timeout(Duration::from_secs(5)).info(&server.name).unwrap_err();
    assert!(err.message.contains("ignored"), "{err}");
}

#[test]
fn a_signing_admin_sees_every_env_and_sends_no_secret() {
    let dir = tempfile::tempdir().unwrap();
    let admin_file = dir.path().join("admin");
    let out = std::process::Command::new(fowm_tests::workspace_binary("fowm-server"))
        .args(["keygen", "--out", admin_file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let admin = SigningKey::read(&admin_file, "the admin key").unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains(&admin.public().to_string()));
    let public = fowm_client::signing::public_path_of(&admin_file);
    let server = ServerProcess::start_with(&["--admin-key-file", public.to_str().unwrap()]);
    let sniffer = Sniffer::start(&server);
    let owner = server.client();
    let env = owner.make(Some(&server.name), "xarm/reach").unwrap();
    let stranger = server.client();
    assert!(stranger.status(&server.name).unwrap().envs.is_empty(), "a stranger sees none");
    let operator = server.client().with_signing_key(admin.clone());
    let envs = operator.status(&server.name).unwrap().envs;
    assert_eq!(envs.iter().map(|e| e.env_id).collect::<Vec<_>>(), [env.env_id()]);
    // (The sniffer may get the operator's request after the server has answered it: wait.)
    let signer_of = |attachment: &[u8]| decode::<Caller>(attachment, "caller").unwrap().signer;
    let admins = || {
        let seen = sniffer.seen.lock().unwrap();
        let mine =
            |(k, a, _): &&Sniffed| k.ends_with("/status") && signer_of(a) == Some(admin.public());
        seen.iter().rev().find(mine).cloned()
    };
    assert!(fowm_tests::eventually(Duration::from_secs(5), || admins().is_some()), "sniffed");
    let (key, attachment, body) = admins().expect("the admin's sniffed status");
    let caller: Caller = decode(&attachment, "caller").unwrap();
    assert_eq!((caller.key, caller.signer), (None, Some(admin.public())), "signed, no secret");
    // The admin's view, sniffed and sent again, is not shown again.
    let err = sniffer.send(&key, &attachment, &body).unwrap_err();
    assert!(err.message.contains("replayed"), "{err}");
    // The admin's tools refuse the public file.
    let Err(err) = fowm_client::signing::acting_as(server.client(), &public, "the admin key")
    else {
        panic!("a client acting with a public key")
    };
    assert!(err.contains("holds a public key"), "{err}");
}

#[test]
fn a_known_servers_file_records_first_use_and_then_pins_the_server() {
    let server = ServerProcess::start();
    let dir = tempfile::tempdir().unwrap();
    let known = dir.path().join("known_servers");
    let first = server.client().with_known_servers(&known).unwrap();
    first.info(&server.name).unwrap();
    let entry = format!("{}/{} {}\n", server.namespace, server.name, server.identity());
    assert_eq!(std::fs::read_to_string(&known).unwrap(), entry, "recorded on first use");
    let later = server.client().with_known_servers(&known).unwrap();
    assert_eq!(later.pinned(&server.name), Some(server.identity()), "pinned before any request");
    assert!(later.info(&server.name).is_ok());
    // A file that names another identity for the server: its replies are refused.
    let other = SigningKey::generate().public();
    std::fs::write(&known, format!("{}/{} {other}\n", server.namespace, server.name)).unwrap();
    let wrong = server.client().with_known_servers(&known).unwrap();
    let err = wrong.with_timeout(Duration::from_secs(5)).info(&server.name).unwrap_err();
    assert!(err.message.contains("ignored"), "{err}");
    std::fs::write(&known, "fowm/lab 1234\n").unwrap();
    let Err(err) = server.client().with_known_servers(&known) else { panic!("a bad file loaded") };
    assert!(err.message.contains("known_servers:1"), "{err}");
}

#[test]
fn malformed_signed_attachments_are_refused_by_name_and_the_server_keeps_serving() {
    use rmpv::Value;
    let server = ServerProcess::start();
    let sniffer = Sniffer::start(&server);
    let client = server.client();
    let make_key = client.keys().server_op(&server.name, fowm_proto::ServerOp::Make);
    let body = encode(&fowm_proto::MakeRequest {
        task: "xarm/reach".into(),
        options: Default::default(),
        owner: None,
    });
    let bytes = |n: usize| Value::Binary(vec![7; n]);
    let attachment = |fields: Vec<(&str, Value)>| {
        let map = fields.into_iter().map(|(k, v)| (Value::from(k), v)).collect();
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &Value::Map(map)).unwrap();
        out
    };
    let timeout = ("timeout_ms", Value::from(5000));
    let cases = [
        (
            "a short signer",
            vec![
                timeout.clone(),
                ("request", 9.into()),
                ("signer", bytes(31)),
                ("signature", bytes(64)),
            ],
            "32 bytes",
        ),
        (
            "a short signature",
            vec![
                timeout.clone(),
                ("request", 9.into()),
                ("signer", bytes(32)),
                ("signature", bytes(63)),
            ],
            "64 bytes",
        ),
        (
            "a signer without a signature",
            vec![timeout.clone(), ("request", 9.into()), ("signer", bytes(32))],
            "either a key, or a signer and a signature",
        ),
        (
            "a key beside a signer",
            vec![
                timeout.clone(),
                ("key", Value::from("ab".repeat(16))),
                ("request", 9.into()),
                ("signer", bytes(32)),
                ("signature", bytes(64)),
            ],
            "either a key, or a signer and a signature",
        ),
        (
            "no request number",
            vec![timeout.clone(), ("signer", bytes(32)), ("signature", bytes(64))],
            "request number",
        ),
        (
            "a forged signature",
            vec![
                timeout.clone(),
                ("request", 9.into()),
                ("signer", bytes(32)),
                ("signature", bytes(64)),
            ],
            "does not verify",
        ),
    ];
    for (what, fields, named) in cases {
        let replies = sniffer
            .session
            .get(&make_key)
            .payload(body.clone())
            .attachment(attachment(fields))
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("a reply");
        let err = reply.result().expect_err(what).payload().to_bytes().into_owned();
        // An error to a request with a signature is sealed; others are plain.
        let err: Error = match decode::<fowm_proto::SealedError>(&err, "sealed error") {
            Ok(sealed) => decode(&sealed.error, "error").unwrap(),
            Err(_) => decode(&err, "error").unwrap(),
        };
        assert_eq!(err.code, ErrorCode::BadRequest, "{what}: {err}");
        assert!(err.message.contains(named), "{what}: {err}");
    }
    assert_eq!(client.status(&server.name).unwrap().hosted, 0, "nothing was made");
    client.make(Some(&server.name), "xarm/reach").expect("the server keeps serving");
}
