//! 10 000 random bodies sent to every operation of a real server: each gets a reply (an error with
//! a code unless the body happened to be a valid request), and afterwards the server's envs still
//! step exactly as in-process envs do.

use fowm_envs::Env;
use fowm_proto::{
    decode, encode, Array, EnvOp, Error, ErrorCode, Keys, ServerOp, StepRequest, MAX_REQUEST_BYTES,
};
use fowm_tests::ServerProcess;
use std::collections::BTreeMap;
use std::time::Duration;
use zenoh::Wait;

const BODIES: usize = 10_000;
/// Queries in flight at once.
const WINDOW: usize = 64;

/// xorshift64*: a small deterministic generator, so a failure can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// A MessagePack value of a random kind, nested up to `depth`.
fn random_value(rng: &mut Rng, depth: u32) -> rmpv::Value {
    use rmpv::Value;
    match rng.below(if depth == 0 { 7 } else { 9 }) {
        0 => Value::Nil,
        1 => Value::Boolean(rng.below(2) == 1),
        2 => Value::from(rng.next() as i64),
        3 => Value::from(f64::from_bits(rng.next())),
        4 => Value::from(
            ["step", "reset", "xarm/reach", "float32", "uint8", "", "state"][rng.below(7)],
        ),
        5 => {
            let n = rng.below(40);
            Value::Binary(rng.bytes(n))
        }
        6 => Value::from(-(rng.below(100) as i64)),
        7 => Value::Array((0..rng.below(5)).map(|_| random_value(rng, depth - 1)).collect()),
        _ => Value::Map(
            (0..rng.below(5))
                .map(|_| {
                    let keys = [
                        "task", "options", "seed", "action", "items", "env_id", "op", "size",
                        "dtype", "shape", "data", "obs", "owner", "x",
                    ];
                    (Value::from(keys[rng.below(keys.len())]), random_value(rng, depth - 1))
                })
                .collect(),
        ),
    }
}

/// A hostile body: random bytes, a random well-formed value, a mutated valid request, or an
/// oversized one.
fn random_body(rng: &mut Rng, valid: &[Vec<u8>]) -> Vec<u8> {
    match rng.below(20) {
        0..=5 => {
            let n = rng.below(64);
            rng.bytes(n)
        }
        6..=12 => {
            let mut out = Vec::new();
            rmpv::encode::write_value(&mut out, &random_value(rng, 3)).unwrap();
            out
        }
        13..=18 => {
            let mut body = valid[rng.below(valid.len())].clone();
            for _ in 0..1 + rng.below(3) {
                if body.is_empty() {
                    break;
                }
                let at = rng.below(body.len());
                match rng.below(3) {
                    0 => body[at] = rng.next() as u8,
                    1 => body.truncate(at),
                    _ => body.insert(at, rng.next() as u8),
                }
            }
            body
        }
        _ => vec![0x90; MAX_REQUEST_BYTES + 1 + rng.below(1000)],
    }
}

#[test]
fn ten_thousand_random_bodies_leave_the_server_serving_correctly() {
    let server = ServerProcess::start();
    let client = server.client().unsigned();
    let mut victim = client.make(None, "xarm/reach").unwrap();
    victim.reset(Some(1)).unwrap();
    let keys = Keys::new(&server.namespace).unwrap();
    let id = victim.env_id();
    let mut targets: Vec<String> =
        [ServerOp::Info, ServerOp::Status, ServerOp::Make, ServerOp::Batch]
            .iter()
            .map(|&op| keys.server_op(&server.name, op))
            .collect();
    targets.extend(
        [EnvOp::Reset, EnvOp::Step, EnvOp::Spec, EnvOp::Render, EnvOp::Expert]
            .iter()
            .map(|&op| keys.env_op(&server.name, id, op)),
    );
    // Closes go to an env of their own (a random body may well be a valid close), so that the
    // victim keeps taking hostile requests throughout.
    let closable = client.make(None, "xarm/reach").unwrap();
    targets.push(keys.env_op(&server.name, closable.env_id(), EnvOp::Close));
    let valid = vec![
        encode(&StepRequest::new(Array::from_f32(vec![0.1, 0.2, 0.3]))),
        encode(&fowm_proto::ResetRequest { seed: Some(9) }),
        encode(&fowm_proto::MakeRequest {
            task: "xarm/reach".into(),
            options: Default::default(),
            owner: None,
        }),
        encode(&fowm_proto::BatchRequest {
            items: vec![fowm_proto::BatchItem::step(id, Array::from_f32(vec![0.0; 3]))],
        }),
        encode(&fowm_proto::RenderRequest { size: 8 }),
    ];
    let session = fowm_client::SessionOptions::connect_to(&server.endpoint).open().unwrap();
    // The fuzzer acts with the victim's key, so that its bodies reach the victim's env.
    let caller = encode(&fowm_proto::Caller::new(client.key(), 30_000));
    let mut rng = Rng(0x5eed_f00d);
    let mut codes: BTreeMap<String, usize> = BTreeMap::new();
    let mut sent = 0;
    while sent < BODIES {
        let window: Vec<_> = (0..WINDOW.min(BODIES - sent))
            .map(|i| {
                let key = &targets[(sent + i) % targets.len()];
                let body = random_body(&mut rng, &valid);
                (
                    key.clone(),
                    session
                        .get(key.as_str())
                        .payload(body)
                        .attachment(caller.clone())
                        .timeout(Duration::from_secs(30))
                        .wait()
                        .unwrap(),
                )
            })
            .collect();
        for (key, replies) in window {
            let reply = replies.recv().unwrap_or_else(|_| panic!("no reply from {key}"));
            let code = match reply.result() {
                Ok(_) => "ok".to_owned(),
                Err(err) => decode::<Error>(&err.payload().to_bytes(), "error reply")
                    .unwrap_or_else(|e| panic!("{key}: undecodable error reply: {e}"))
                    .code
                    .to_string(),
            };
            *codes.entry(code).or_default() += 1;
        }
        sent += WINDOW;
    }
    println!("replies by code: {codes:?}");
    assert!(
        !codes.contains_key(&ErrorCode::Internal.to_string()),
        "no request may crash an env: {codes:?}"
    );
    assert!(codes[&ErrorCode::BadRequest.to_string()] > BODIES / 2, "{codes:?}");
    assert!(
        codes.get(&ErrorCode::UnknownEnv.to_string()).copied().unwrap_or(0) < BODIES / 5,
        "{codes:?}"
    );
    assert!(codes.contains_key(&ErrorCode::TooLarge.to_string()), "{codes:?}");

    // The server still makes envs that step exactly as in-process ones.
    let mut remote = client.make(None, "xarm/reach").unwrap();
    let mut local = fowm_envs::make("xarm/reach").unwrap();
    assert_eq!(remote.reset(Some(4)).unwrap(), local.reset(Some(4)).unwrap());
    for t in 0..20 {
        let action = [(t as f32 * 0.3).sin(), 0.2, -0.1];
        assert_eq!(remote.step(&action).unwrap(), local.step(&action).unwrap(), "step {t}");
    }
    // And so does the fuzzed env itself.
    let mut fresh = fowm_envs::make("xarm/reach").unwrap();
    assert_eq!(victim.reset(Some(5)).unwrap(), fresh.reset(Some(5)).unwrap());
    assert_eq!(victim.step(&[0.3, 0.0, 0.1]).unwrap(), fresh.step(&[0.3, 0.0, 0.1]).unwrap());
}
