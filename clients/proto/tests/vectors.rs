//! The wire test vectors in tests/vectors/: one MessagePack file per message, and index.json
//! describing each (its key expression and its decoded value). The Python tests decode every
//! vector and re-encode it byte for byte.
//!
//! Run with `FOWM_WRITE_VECTORS=1` to rewrite them after a deliberate protocol change; otherwise
//! this test fails when the Rust encoding no longer matches the committed files.

use fowm_proto::*;
use serde_json::{json, Value as Json};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn vectors_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vectors")
}

/// A decoded MessagePack value in JSON: `{"$map": [[KEY, VALUE], ...]}` for maps (in order),
/// `{"$bin": HEX}` for bytes, `{"$float": X}` for float64 (`"inf"`, `"-inf"`, `"NaN"` when not
/// finite); nil, booleans, integers, strings and arrays as themselves.
fn to_json(value: &rmpv::Value) -> Json {
    use rmpv::Value;
    match value {
        Value::Nil => Json::Null,
        Value::Boolean(b) => json!(b),
        Value::Integer(i) => {
            i.as_u64().map(Json::from).or_else(|| i.as_i64().map(Json::from)).unwrap()
        }
        Value::F32(f) => json!({ "$f32": f }),
        Value::F64(f) if f.is_finite() => json!({ "$float": f }),
        Value::F64(f) => json!({ "$float": f.to_string() }),
        Value::String(s) => json!(s.as_str().unwrap()),
        Value::Binary(b) => {
            json!({ "$bin": b.iter().map(|x| format!("{x:02x}")).collect::<String>() })
        }
        Value::Array(items) => Json::Array(items.iter().map(to_json).collect()),
        Value::Map(entries) => {
            // A list of [key, value] pairs keeps the order, which the byte-for-byte check depends on.
            json!({ "$map": entries.iter().map(|(k, v)| json!([to_json(k), to_json(v)])).collect::<Vec<_>>() })
        }
        Value::Ext(..) => panic!("the protocol has no ext values"),
    }
}

fn spec(obs: Space) -> EnvSpec {
    EnvSpec {
        task: "xarm/push".into(),
        observation_space: obs,
        action_space: Space::Box(BoxSpace::uniform(DType::Float32, vec![3], -1.0, 1.0)),
        max_episode_steps: 50,
        step_seconds: 0.04,
    }
}

fn info(success: bool) -> Info {
    Info::from([("is_success".to_owned(), InfoValue::Bool(success))])
}

/// Every message kind, with the key it goes to (`S` = server name, `1` = env id).
/// The env id written as the 32 hex digits of `n`.
fn id(n: u128) -> EnvId {
    format!("{n:032x}").parse().unwrap()
}

fn vectors() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let state = Array::from_f32(vec![0.5, -1.25, 3.0]);
    let rgb = Array::from_u8(vec![3, 2, 2], (0..12).collect()).unwrap();
    let all = Observation(BTreeMap::from([
        ("rgb".to_owned(), rgb.clone()),
        ("state".to_owned(), Array::from_f32(vec![0.1, 0.2, 0.3, 0.0])),
    ]));
    let state_space = Space::Box(BoxSpace {
        dtype: DType::Float32,
        shape: vec![3],
        low: vec![f64::NEG_INFINITY],
        high: vec![f64::INFINITY],
    });
    let dict_space = Space::Dict(DictSpace {
        spaces: BTreeMap::from([
            (
                "rgb".to_owned(),
                Space::Box(BoxSpace::uniform(DType::Uint8, vec![3, 2, 2], 0.0, 255.0)),
            ),
            (
                "state".to_owned(),
                Space::Box(BoxSpace {
                    dtype: DType::Float32,
                    shape: vec![4],
                    low: vec![-1.0, -2.0, 0.0, 0.0],
                    high: vec![1.0, 2.0, 1.5, 0.85],
                }),
            ),
        ]),
    });
    let step = StepOutcome {
        obs: Observation::single("state", state.clone()),
        reward: -0.375,
        terminated: false,
        truncated: true,
        info: info(false),
        reset: None,
    };
    let reset =
        ResetOutcome { obs: Observation::single("state", state.clone()), info: info(false) };
    let mut vectors = vec![
        ("empty", "ns/srv/S/info", encode(&Empty {})),
        (
            "info_reply",
            "ns/srv/S/info",
            encode(&ServerInfo {
                server: "lab-pc-4242".into(),
                version: PROTOCOL_VERSION.into(),
                tasks: vec!["xarm/reach".into(), "xarm/push".into()],
            }),
        ),
        (
            "status_reply",
            "ns/srv/S/status",
            encode(&ServerStatus {
                server: "lab-pc-4242".into(),
                version: PROTOCOL_VERSION.into(),
                uptime_s: 12.5,
                requests: 300,
                errors: 2,
                steps: 70_000,
                reaped: 1,
                hosted: 3,
                max_envs: 256,
                idle_timeout_s: 3600.0,
                envs: vec![EnvStatus {
                    env_id: id(7),
                    task: "xarm/lift".into(),
                    owner: Some("a1b2".into()),
                    resets: 3,
                    steps: 150,
                    errors: 0,
                    idle_s: 0.25,
                    owner_seen_s: Some(0.5),
                    crashed: false,
                }],
            }),
        ),
        (
            "caller_attachment",
            "(the attachment of every request)",
            encode(&Caller::new("0123456789abcdef0123456789abcdef".parse().unwrap(), 10_000)),
        ),
        (
            "caller_attachment_numbered",
            "(the attachment of an env op or batch: a repeat gets the first reply)",
            encode(&Caller {
                request: 42,
                ..Caller::new("0123456789abcdef0123456789abcdef".parse().unwrap(), 10_000)
            }),
        ),
        (
            "make_request",
            "ns/srv/S/make",
            encode(&MakeRequest {
                task: "xarm/push".into(),
                options: EnvOptions {
                    obs: ObsMode::All,
                    image_size: 2,
                    action_repeat: 2,
                    frame_stack: 1,
                    robot: Default::default(),
                },
                owner: Some("a1b2".into()),
            }),
        ),
        (
            "make_request_minimal",
            "ns/srv/S/make",
            encode(&BTreeMap::from([("task", "xarm/reach")])),
        ),
        (
            "make_reply_state",
            "ns/srv/S/make",
            encode(&MakeReply { env_id: id(1), spec: spec(state_space) }),
        ),
        (
            "make_reply_all",
            "ns/srv/S/make",
            encode(&MakeReply { env_id: id(70_000), spec: spec(dict_space) }),
        ),
        (
            "reset_request",
            "ns/srv/S/env/00000000000000000000000000000001/reset",
            encode(&ResetRequest { seed: Some(u64::MAX) }),
        ),
        (
            "reset_request_no_seed",
            "ns/srv/S/env/00000000000000000000000000000001/reset",
            encode(&ResetRequest { seed: None }),
        ),
        ("reset_reply", "ns/srv/S/env/00000000000000000000000000000001/reset", encode(&reset)),
        (
            "step_request",
            "ns/srv/S/env/00000000000000000000000000000001/step",
            encode(&StepRequest::new(Array::from_f32(vec![1.0, -2.0, 0.5]))),
        ),
        ("step_reply_state", "ns/srv/S/env/00000000000000000000000000000001/step", encode(&step)),
        (
            "step_request_autoreset",
            "ns/srv/S/env/00000000000000000000000000000001/step",
            encode(&StepRequest {
                autoreset: true,
                ..StepRequest::new(Array::from_f32(vec![0.5]))
            }),
        ),
        (
            "step_reply_autoreset",
            "ns/srv/S/env/00000000000000000000000000000001/step",
            encode(&StepOutcome { reset: Some(reset.clone()), ..step.clone() }),
        ),
        (
            "step_reply_all",
            "ns/srv/S/env/00000000000000000000000000000001/step",
            encode(&StepOutcome {
                obs: all,
                reward: 1.0,
                terminated: true,
                truncated: false,
                info: info(true),
                reset: None,
            }),
        ),
        (
            "spec_reply",
            "ns/srv/S/env/00000000000000000000000000000001/spec",
            encode(&spec(Space::Box(BoxSpace::uniform(DType::Uint8, vec![3, 2, 2], 0.0, 255.0)))),
        ),
        (
            "render_request",
            "ns/srv/S/env/00000000000000000000000000000001/render",
            encode(&RenderRequest { size: 224 }),
        ),
        (
            "render_reply",
            "ns/srv/S/env/00000000000000000000000000000001/render",
            encode(&RenderReply { rgb }),
        ),
        (
            "expert_reply",
            "ns/srv/S/env/00000000000000000000000000000001/expert",
            encode(&ExpertReply { action: Array::from_f32(vec![0.25, 0.0, -1.0]) }),
        ),
        (
            "batch_request",
            "ns/srv/S/batch",
            encode(&BatchRequest {
                items: vec![
                    BatchItem::reset(id(1), Some(3)),
                    BatchItem::reset(id(2), None),
                    BatchItem::step(id(3), Array::from_f32(vec![0.0, 0.5, -0.5])),
                ],
            }),
        ),
        (
            "batch_reply",
            "ns/srv/S/batch",
            encode_batch_reply(&[
                Ok(encode(&step)),
                Ok(encode(&reset)),
                Err(Error::new(
                    ErrorCode::UnknownEnv,
                    "no env with id 00000000000000000000000000000003 of yours on this server",
                )),
            ]),
        ),
    ];
    let state = || Observation::single("state", Array::from_f32(vec![0.5, -1.0]));
    vectors.extend([
        (
            "make_request_robot",
            "ns/srv/S/make",
            encode(&MakeRequest {
                task: "real/xarm7-reach".into(),
                options: EnvOptions {
                    obs: ObsMode::All,
                    image_size: 224,
                    robot: RobotOptions {
                        controller: Some("192.168.1.207:502".into()),
                        camera: Some("/dev/video4".into()),
                        reward: Some("vision".into()),
                        side_channel: None,
                    },
                    ..EnvOptions::default()
                },
                owner: None,
            }),
        ),
        ("estop_request", "ns/srv/S/env/{id}/estop", encode(&Empty {})),
        ("label_request", "ns/srv/S/label", encode(&LabelRequest { label: 0.5, controller: None })),
        (
            "act_request",
            "ns/agent/A/act",
            encode(&ActRequest {
                obs: state(),
                t0: true,
                eval: false,
                owner: Some("a1b2c3d4e5f60718".into()),
            }),
        ),
        (
            "act_reply",
            "ns/agent/A/act",
            encode(&ActReply { action: Array::from_f32(vec![0.25, -0.75]), updates: 1200 }),
        ),
        (
            "observe_request",
            "ns/agent/A/observe",
            encode(&ObserveRequest {
                obs: state(),
                action: Array::from_f32(vec![0.25, -0.75]),
                reward: -0.5,
                next_obs: state(),
                terminated: false,
                truncated: true,
                success: false,
            }),
        ),
        ("observe_reply", "ns/agent/A/observe", encode(&ObserveReply { steps: 50, episodes: 1 })),
        (
            "agent_status",
            "ns/agent/A/status",
            encode(&AgentStatus {
                agent: "A".into(),
                task: "xarm/reach".into(),
                method: "fowm".into(),
                steps: 50,
                episodes: 1,
                updates: 1250,
                learning: true,
                pending_updates: 12,
                success_rate: Some(0.0),
                losses: BTreeMap::from([("value_loss".to_owned(), 0.125)]),
                skipped_updates: 1,
                callers: 3,
                env: EnvOptions { action_repeat: 2, ..EnvOptions::default() },
                observations: BTreeMap::from([(
                    "state".to_owned(),
                    FieldSpec { dtype: DType::Float32, shape: vec![14] },
                )]),
                max_episode_steps: 25,
            }),
        ),
        (
            "save_reply",
            "ns/agent/A/save",
            encode(&SaveReply { path: "run/checkpoint.safetensors".into(), updates: 1250 }),
        ),
    ]);
    // Every code a server sends (timeout and unavailable are the client's own).
    let sent = ErrorCode::ALL
        .into_iter()
        .filter(|code| !matches!(code, ErrorCode::Timeout | ErrorCode::Unavailable));
    for code in sent {
        let name: &'static str = Box::leak(format!("error_{}", code.as_str()).into_boxed_str());
        vectors.push((
            name,
            "(any error reply)",
            encode(&Error::new(code, format!("what went wrong ({code})"))),
        ));
    }
    vectors
}

#[test]
fn test_vectors_match_the_committed_files() {
    let dir = vectors_dir();
    let write =
        std::env::var_os("FOWM_WRITE_VECTORS").is_some() || !dir.join("index.json").exists();
    let mut index = Vec::new();
    for (name, key, bytes) in vectors() {
        let value = rmpv::decode::read_value(&mut bytes.as_slice()).unwrap();
        index.push(json!({ "name": name, "key": key, "file": format!("{name}.msgpack"), "value": to_json(&value) }));
        let path = dir.join(format!("{name}.msgpack"));
        if write {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(&path, &bytes).unwrap();
        } else {
            let committed =
                std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(committed, bytes, "{name}: the encoding changed; rerun with FOWM_WRITE_VECTORS=1 if that is deliberate");
        }
    }
    let index =
        serde_json::to_string_pretty(&json!({ "protocol": PROTOCOL_VERSION, "vectors": index }))
            .unwrap()
            + "\n";
    let index_path = dir.join("index.json");
    if write {
        std::fs::write(&index_path, index).unwrap();
    } else {
        assert_eq!(std::fs::read_to_string(&index_path).unwrap(), index, "index.json is stale");
    }
}
