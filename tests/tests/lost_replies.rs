//! Requests whose reply is lost on the way (docs/server.md, "Known limits"): a real server answers
//! a numbered request sent again with its first reply, without running it twice; the client sends
//! again what is safe to send again, and nothing else. The lost reply is played by a session that
//! poses as a server (its own token and queryable) and drops the first query of each request.

use fowm_proto::{
    decode, encode, Array, BatchReply, Caller, EnvOp, Keys, ResetRequest, ServerInfo, StepOutcome,
    StepRequest,
};
use fowm_tests::ServerProcess;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

#[test]
fn a_step_sent_again_with_its_number_gets_the_first_reply_and_moves_the_arm_once() {
    let server = ServerProcess::start();
    // Unsigned: the test numbers raw requests with the client's secret key.
    let client = server.client().unsigned();
    let mut env = client.make(Some(&server.name), "xarm/reach").unwrap();
    fowm_envs::Env::reset(&mut env, Some(4)).unwrap();
    let session = fowm_client::SessionOptions::connect_to(&server.endpoint).open().unwrap();
    let keys = client.keys().clone();
    let step_key = keys.env_op(&server.name, env.env_id(), EnvOp::Step);
    let body = encode(&StepRequest::new(Array::from_f32(vec![0.5, -0.5, 0.2])));
    let step = |request: u64| -> Vec<u8> {
        let caller = Caller { request, ..Caller::new(client.key(), 10_000) };
        let replies = session
            .get(&step_key)
            .payload(body.clone())
            .attachment(encode(&caller))
            .wait()
            .unwrap();
        let reply = replies.recv().unwrap().into_result().expect("a step reply");
        reply.payload().to_bytes().into_owned()
    };
    let steps = || client.status(&server.name).unwrap().envs[0].steps;

    let first = step(1_000);
    assert_eq!(step(1_000), first, "the repeat gets the first reply");
    assert_eq!(steps(), 1, "and the env stepped once");
    let second: StepOutcome = decode(&step(1_001), "step").unwrap();
    let first: StepOutcome = decode(&first, "step").unwrap();
    assert_ne!(second.obs, first.obs, "a new number runs");
    assert_eq!(steps(), 2);
    // A reset under the number of the last step is a repeat too: the number names the request.
    let reset_key = keys.env_op(&server.name, env.env_id(), EnvOp::Reset);
    let caller = Caller { request: 1_001, ..Caller::new(client.key(), 10_000) };
    let replies = session
        .get(&reset_key)
        .payload(encode(&ResetRequest { seed: Some(0) }))
        .attachment(encode(&caller))
        .wait()
        .unwrap();
    let reply = replies.recv().unwrap().into_result().unwrap();
    assert_eq!(decode::<StepOutcome>(&reply.payload().to_bytes(), "step").unwrap(), second);

    // A request number that is not an unsigned integer is refused by name, and the env serves on.
    for bad in [rmpv::Value::from("seven"), rmpv::Value::from(-1), rmpv::Value::from(1.5)] {
        let caller =
            rmpv::decode::read_value(&mut &encode(&Caller::new(client.key(), 10_000))[..]).unwrap();
        let rmpv::Value::Map(mut fields) = caller else { panic!("the caller is a map") };
        fields.push(("request".into(), bad.clone()));
        let caller = rmpv::Value::Map(fields);
        let mut attachment = Vec::new();
        rmpv::encode::write_value(&mut attachment, &caller).unwrap();
        let replies =
            session.get(&step_key).payload(body.clone()).attachment(attachment).wait().unwrap();
        let error = replies.recv().unwrap().into_result().expect_err("a bad number is refused");
        let error: fowm_proto::Error = decode(&error.payload().to_bytes(), "error").unwrap();
        assert_eq!(error.code, fowm_proto::ErrorCode::BadRequest, "{bad}: {error}");
        assert!(error.message.contains("caller attachment"), "{bad}: {error}");
    }
    assert_eq!(steps(), 2, "refused requests do not step");
    step(1_002);
    assert_eq!(steps(), 3);
    fowm_envs::Env::close(&mut env).unwrap();
}

/// A session posing as server `flaky`: it drops the first query of each distinct (key,
/// attachment) without a reply and answers the next (`info` and `batch`; it never answers
/// `status`), and records what it got.
struct Flaky {
    queries: Arc<Mutex<Vec<(String, Caller)>>>,
    _queryable: zenoh::query::Queryable<()>,
    _token: zenoh::liveliness::LivelinessToken,
    _session: zenoh::Session,
}

impl Flaky {
    fn start(endpoint: &str, keys: &Keys) -> Self {
        let session = fowm_client::SessionOptions::connect_to(endpoint).open().unwrap();
        let queries: Arc<Mutex<Vec<(String, Caller)>>> = Arc::default();
        let seen = queries.clone();
        let prefix = format!("{}/srv/flaky/", keys.namespace());
        let queryable = session
            .declare_queryable(format!("{prefix}**"))
            .complete(true)
            .callback(move |query| {
                let op = query.key_expr().as_str()[prefix.len()..].to_owned();
                let attachment = query.attachment().unwrap().to_bytes();
                let caller: Caller = decode(&attachment, "caller").unwrap();
                let mut seen = seen.lock().unwrap();
                let again = seen.iter().any(|(o, c)| *o == op && *c == caller);
                seen.push((op.clone(), caller));
                drop(seen);
                if !again || op == "status" {
                    return; // dropped: the query ends with no reply at all
                }
                let answer = match op.as_str() {
                    "info" => encode(&ServerInfo {
                        server: "flaky".into(),
                        version: fowm_proto::PROTOCOL_VERSION.into(),
                        tasks: vec![],
                    }),
                    "batch" => encode(&BatchReply { results: vec![] }),
                    other => panic!("flaky answers no {other}"),
                };
                query.reply(query.key_expr().clone(), answer).wait().unwrap();
            })
            .wait()
            .unwrap();
        let zid = session.zid().to_string();
        let token = session.liveliness().declare_token(keys.alive("flaky", &zid)).wait().unwrap();
        Self { queries, _queryable: queryable, _token: token, _session: session }
    }

    /// The ops it got, in order, and each one's request number.
    fn got(&self) -> Vec<(String, u64)> {
        self.queries.lock().unwrap().iter().map(|(op, c)| (op.clone(), c.request)).collect()
    }
}

#[test]
fn the_client_sends_again_only_what_is_safe_to_send_again() {
    let hub = ServerProcess::start();
    // Unsigned: flaky seals nothing, and its repeats are told apart by their attachments.
    let client = hub.client().unsigned().with_timeout(Duration::from_secs(5));
    let flaky = Flaky::start(&hub.endpoint, client.keys());
    assert!(fowm_tests::eventually(Duration::from_secs(5), || {
        client.servers().unwrap().contains(&"flaky".to_owned())
    }));

    // info changes nothing: sent again, unnumbered.
    assert_eq!(client.info("flaky").unwrap().server, "flaky");
    assert_eq!(flaky.got(), [("info".to_owned(), 0), ("info".to_owned(), 0)]);

    // A batch is numbered: sent again with the same number, and a new batch gets a new one.
    assert!(client.batch("flaky", vec![]).unwrap().is_empty());
    assert!(client.batch("flaky", vec![]).unwrap().is_empty());
    let batches: Vec<u64> =
        flaky.got().into_iter().filter(|(op, _)| op == "batch").map(|(_, n)| n).collect();
    assert_eq!(batches.len(), 4, "{batches:?}");
    assert!(batches[0] != 0 && batches[0] == batches[1], "{batches:?}");
    assert!(batches[2] != batches[0] && batches[2] == batches[3], "{batches:?}");

    // make is never sent twice (a second env would be made): its lost reply is an error.
    let Err(err) = client.make(Some("flaky"), "xarm/reach") else { panic!("flaky made an env") };
    assert_eq!(err.code, fowm_proto::ErrorCode::Unavailable, "{err}");
    assert!(err.message.contains("no server answers"), "{err}");
    assert_eq!(flaky.got().iter().filter(|(op, _)| op == "make").count(), 1);

    // A request never answered: the client gives up after its repeats, well within its timeout.
    let started = std::time::Instant::now();
    let err = client.status("flaky").unwrap_err();
    assert_eq!(err.code, fowm_proto::ErrorCode::Unavailable, "{err}");
    assert!(err.message.contains("sent 4 times"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());
    assert_eq!(flaky.got().iter().filter(|(op, _)| op == "status").count(), 4);
}
