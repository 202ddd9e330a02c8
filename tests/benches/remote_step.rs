//! Remote stepping over zenoh on loopback, against a real fowm-server process.
//!
//! `cargo bench -p fowm-tests --bench remote_step` (after `cargo build --release --workspace`):
//! - step round trip p50/p99 for state and for all (84² rgb + state) observations, next to a raw
//!   zenoh query/reply with the same request and reply sizes in the same run, both bare and with
//!   the replier stepping the same env before it answers (the least any env server must spend);
//! - the same step from an unsigned client (a secret key instead of a signature), and what signing
//!   costs in-process: signing a request and checking it, sealing a reply and checking the seal;
//! - batched-step throughput for 1, 8 and 32 envs in one round trip each.
//!
//! With `--connect ENDPOINT --namespace NS --server NAME` it instead steps xarm/push envs of a
//! running server, driven from stdin (scripts/bench_python.py uses it to time the Rust client next
//! to Python's on the same server, in turns): each line `OBS STEPS` (OBS `state`, `rgb` or `all`)
//! times that many steps of one env of that obs (made, and warmed up with 200 steps, on first use)
//! and answers one JSON line `{"obs", "steps", "p50_us", "p99_us"}`; end of input ends it.

use fowm_envs::{Env, EnvOptions, ObsMode};
use fowm_proto::{encode, Array, BatchItem, EnvId, StepRequest};
use fowm_tests::ServerProcess;
use std::time::{Duration, Instant};
use zenoh::Wait;

const STEPS: usize = 2_000;

fn action(t: usize) -> [f32; 3] {
    let t = t as f32 * 0.21;
    [t.sin(), t.cos(), 0.3]
}

/// Latencies of `n` calls of `f`, sorted.
fn latencies(n: usize, mut f: impl FnMut(usize)) -> Vec<Duration> {
    let mut all: Vec<Duration> = (0..n)
        .map(|i| {
            let started = Instant::now();
            f(i);
            started.elapsed()
        })
        .collect();
    all.sort();
    all
}

fn pct(sorted: &[Duration], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize].as_secs_f64() * 1e6
}

/// Steps `env`, resetting at episode ends (the reset is not timed).
fn step_latencies(env: &mut dyn Env, n: usize) -> Vec<Duration> {
    env.reset(Some(0)).unwrap();
    let mut all = Vec::with_capacity(n);
    for i in 0..n {
        let started = Instant::now();
        let outcome = env.step(&action(i)).unwrap();
        all.push(started.elapsed());
        if outcome.truncated || outcome.terminated {
            env.reset(None).unwrap();
        }
    }
    all.sort();
    all
}

/// A raw zenoh queryable in its own session that answers every query with `reply_size` bytes,
/// after stepping `work` (an in-process env) once when given: the least any zenoh env server does.
struct RawReplier {
    endpoint: String,
    _session: zenoh::Session,
    _thread: std::thread::JoinHandle<()>,
}

impl RawReplier {
    fn start(reply_size: usize, mut work: Option<Box<dyn Env>>) -> Self {
        let (endpoint, session) = fowm_tests::on_a_free_port("tcp/127.0.0.1", |endpoint| {
            let listen = vec![endpoint.to_owned()];
            fowm_client::SessionOptions { listen, ..Default::default() }
                .open()
                .map_err(|e| e.to_string())
        });
        let queryable = session.declare_queryable("bench/raw").wait().unwrap();
        let payload = vec![0x5au8; reply_size];
        if let Some(env) = work.as_mut() {
            env.reset(Some(0)).unwrap();
        }
        let thread = std::thread::spawn(move || {
            let mut t = 0;
            while let Ok(query) = queryable.recv() {
                if let Some(env) = work.as_mut() {
                    t += 1;
                    if env.step(&action(t)).unwrap().truncated {
                        env.reset(None).unwrap();
                    }
                }
                let _ = query.payload().map(|p| p.to_bytes().len());
                let _ = query.reply(query.key_expr().clone(), payload.clone()).wait();
            }
        });
        Self { endpoint, _session: session, _thread: thread }
    }
}

fn raw_latencies(replier: &RawReplier, request_size: usize, n: usize) -> Vec<Duration> {
    let session = fowm_client::SessionOptions::connect_to(&replier.endpoint).open().unwrap();
    let request = vec![0xa5u8; request_size];
    let get = || {
        let replies = session
            .get("bench/raw")
            .payload(request.clone())
            .consolidation(zenoh::query::ConsolidationMode::None)
            .wait()
            .unwrap();
        let reply = replies.recv().unwrap();
        std::hint::black_box(reply.result().unwrap().payload().to_bytes().len());
    };
    for _ in 0..200 {
        get();
    }
    latencies(n, |_| get())
}

fn round_trips(server: &ServerProcess, client: &fowm_client::Client, obs: ObsMode) {
    let options = EnvOptions { obs, ..Default::default() };
    let mut remote = client.make_with(Some(&server.name), "xarm/push", &options).unwrap();
    let mut local = fowm_envs::make_with("xarm/push", &options).unwrap();
    let request_size = encode(&StepRequest::new(Array::from_f32(action(0).to_vec()))).len();
    local.reset(Some(0)).unwrap();
    let reply_size = encode(&local.step(&action(0)).unwrap()).len();
    let replier = RawReplier::start(reply_size, None);
    let working =
        RawReplier::start(reply_size, Some(fowm_envs::make_with("xarm/push", &options).unwrap()));
    let mut unsigned =
        client.clone().unsigned().make_with(Some(&server.name), "xarm/push", &options).unwrap();
    step_latencies(&mut remote, 200); // warm up
    step_latencies(&mut unsigned, 200);
    let ours = step_latencies(&mut remote, STEPS);
    let plain = step_latencies(&mut unsigned, STEPS);
    let raw = raw_latencies(&replier, request_size, STEPS);
    let raw_working = raw_latencies(&working, request_size, STEPS);
    let compute = step_latencies(local.as_mut(), STEPS);
    let spec = latencies(STEPS, |_| {
        std::hint::black_box(remote.fetch_spec().unwrap());
    });
    let name = format!("{obs:?}").to_lowercase();
    println!("step round trip, xarm/push obs={name} (request {request_size} B, reply {reply_size} B), {STEPS} steps:");
    println!("                                      p50 us    p99 us");
    println!(
        "  fowm remote step                  {:8.1}  {:8.1}",
        pct(&ours, 0.5),
        pct(&ours, 0.99)
    );
    println!(
        "  fowm remote step, unsigned        {:8.1}  {:8.1}",
        pct(&plain, 0.5),
        pct(&plain, 0.99)
    );
    println!("  raw zenoh query/reply, same sizes {:8.1}  {:8.1}", pct(&raw, 0.5), pct(&raw, 0.99));
    println!(
        "  the env's in-process step         {:8.1}  {:8.1}",
        pct(&compute, 0.5),
        pct(&compute, 0.99)
    );
    println!(
        "  raw zenoh, replier steps the env  {:8.1}  {:8.1}",
        pct(&raw_working, 0.5),
        pct(&raw_working, 0.99)
    );
    println!(
        "  fowm spec query (no env work)     {:8.1}  {:8.1}",
        pct(&spec, 0.5),
        pct(&spec, 0.99)
    );
    println!(
        "  fowm step / raw stepping replier  {:8.2}x {:8.2}x   (target <= 1.2x)",
        pct(&ours, 0.5) / pct(&raw_working, 0.5),
        pct(&ours, 0.99) / pct(&raw_working, 0.99)
    );
    println!(
        "  fowm spec / raw replier           {:8.2}x {:8.2}x   (the protocol's own overhead)",
        pct(&spec, 0.5) / pct(&raw, 0.5),
        pct(&spec, 0.99) / pct(&raw, 0.99)
    );
    println!(
        "  signed / unsigned step            {:8.2}x {:8.2}x   ({:+.1} us at p50)",
        pct(&ours, 0.5) / pct(&plain, 0.5),
        pct(&ours, 0.99) / pct(&plain, 0.99),
        pct(&ours, 0.5) - pct(&plain, 0.5)
    );
    signing_costs(request_size, reply_size);
}

/// What signing costs in-process per step, for a request and a reply of these sizes.
fn signing_costs(request_size: usize, reply_size: usize) {
    use fowm_client::signing::{identity_of, seal_verifies};
    let (client, server) =
        (fowm_client::SigningKey::generate(), fowm_client::SigningKey::generate());
    let (body, reply) = (vec![0xa5u8; request_size], vec![0x5au8; reply_size]);
    let key = "fowm/srv/bench/env/00000000000000000000000000000000/step";
    let caller = client.sign_request(key, 10_000, 1, &body);
    let signature = caller.signature.unwrap();
    let seal = server.seal(&signature, true, &reply);
    let time = |f: &mut dyn FnMut()| pct(&latencies(STEPS, |_| f()), 0.5);
    let sign = time(&mut || {
        std::hint::black_box(client.sign_request(key, 10_000, 1, &body));
    });
    let check = time(&mut || {
        std::hint::black_box(identity_of(&caller, key, &body).unwrap());
    });
    let sealing = time(&mut || {
        std::hint::black_box(server.seal(&signature, true, &reply));
    });
    let unsealing = time(&mut || {
        assert!(seal_verifies(&seal, &server.public(), &signature, true, &reply));
    });
    println!(
        "  signing in-process, p50 us: sign {sign:.1}, check {check:.1}, seal {sealing:.1}, check \
         the seal {unsealing:.1} (total {:.1})",
        sign + check + sealing + unsealing
    );
}

fn batched_throughput(server: &ServerProcess, client: &fowm_client::Client) {
    println!(
        "batched step throughput, xarm/push obs=state and obs=rgb (84²), one round trip per batch:"
    );
    println!("  envs   state steps/s   us/batch    rgb steps/s   us/batch");
    for n in [1usize, 8, 32] {
        let mut row = format!("  {n:4}");
        for obs in [ObsMode::State, ObsMode::Rgb] {
            let options = EnvOptions { obs, ..Default::default() };
            let envs: Vec<_> = (0..n)
                .map(|_| client.make_with(Some(&server.name), "xarm/push", &options).unwrap())
                .collect();
            let ids: Vec<EnvId> = envs.iter().map(|e| e.env_id()).collect();
            let resets =
                ids.iter().zip(0..).map(|(&id, seed)| BatchItem::reset(id, Some(seed))).collect();
            client.batch(&server.name, resets).unwrap();
            let rounds = (4000 / n).clamp(40, 1000) / if obs == ObsMode::Rgb { 4 } else { 1 };
            let started = Instant::now();
            for t in 0..rounds {
                let items = ids
                    .iter()
                    .map(|&id| BatchItem::step(id, Array::from_f32(action(t).to_vec())))
                    .collect();
                let results = client.batch(&server.name, items).unwrap();
                // Episodes are 50 steps: restart the finished ones in the next round's place.
                let done: Vec<BatchItem> = results
                    .iter()
                    .zip(&ids)
                    .filter(|(r, _)| r.as_ref().map_or(true, |o| o.truncated || o.terminated))
                    .map(|(_, &id)| BatchItem::reset(id, None))
                    .collect();
                if !done.is_empty() {
                    client.batch(&server.name, done).unwrap();
                }
            }
            let elapsed = started.elapsed().as_secs_f64();
            row += &format!(
                "   {:12.0}  {:9.0}",
                (rounds * n) as f64 / elapsed,
                elapsed / rounds as f64 * 1e6
            );
            drop(envs);
        }
        println!("{row}");
    }
}

/// The value after `flag` on the command line, if it is there.
fn flag_value(args: &[String], flag: &str) -> Option<String> {
    args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned()
}

/// Steps envs of the server at `endpoint` as stdin asks (see the module doc).
fn remote_mode(args: &[String], endpoint: &str) {
    use std::io::{BufRead, Write};
    let namespace = flag_value(args, "--namespace").unwrap_or_else(|| "fowm".to_owned());
    let server = flag_value(args, "--server").expect("--server NAME");
    let options = fowm_client::SessionOptions::connect_to(endpoint);
    let client = fowm_client::Client::open(&options, &namespace).unwrap();
    let mut envs: Vec<(ObsMode, fowm_client::RemoteEnv)> = Vec::new();
    let stdout = std::io::stdout();
    for line in std::io::stdin().lock().lines() {
        let line = line.unwrap();
        let mut words = line.split_whitespace();
        let (Some(name), Some(steps)) = (words.next(), words.next()) else { continue };
        let obs = match name {
            "state" => ObsMode::State,
            "rgb" => ObsMode::Rgb,
            "all" => ObsMode::All,
            other => panic!("unknown obs {other:?}: state, rgb or all"),
        };
        let steps: usize = steps.parse().expect("STEPS is a count");
        let index = match envs.iter().position(|(o, _)| *o == obs) {
            Some(i) => i,
            None => {
                let options = EnvOptions { obs, ..Default::default() };
                let mut env = client.make_with(Some(&server), "xarm/push", &options).unwrap();
                step_latencies(&mut env, 200);
                envs.push((obs, env));
                envs.len() - 1
            }
        };
        let all = step_latencies(&mut envs[index].1, steps);
        let mut out = stdout.lock();
        writeln!(
            out,
            "{{\"obs\": \"{name}\", \"steps\": {steps}, \"p50_us\": {:.1}, \"p99_us\": {:.1}}}",
            pct(&all, 0.5),
            pct(&all, 0.99)
        )
        .unwrap();
        out.flush().unwrap();
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(endpoint) = flag_value(&args, "--connect") {
        return remote_mode(&args, &endpoint);
    }
    let server = ServerProcess::start_with(&["--max-envs", "1024"]);
    let client = server.client();
    round_trips(&server, &client, ObsMode::State);
    round_trips(&server, &client, ObsMode::All);
    batched_throughput(&server, &client);
}
