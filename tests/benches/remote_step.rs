//! Env steps/s of xarm/reach over zenoh on loopback (a real fowm-server process) vs in-process.
//!
//! `cargo bench -p fowm-tests --bench remote_step` (after `cargo build --release --workspace`).

use fowm_envs::Env;
use fowm_tests::ServerProcess;
use std::time::Instant;

const STEPS: usize = 1_000;

fn steps_per_second(env: &mut dyn Env) -> f64 {
    env.reset(Some(0)).unwrap();
    let started = Instant::now();
    for i in 0..STEPS {
        let t = i as f32 * 0.21;
        if env.step(&[t.sin(), t.cos(), 0.3]).unwrap().truncated {
            env.reset(None).unwrap();
        }
    }
    STEPS as f64 / started.elapsed().as_secs_f64()
}

fn main() {
    let server = ServerProcess::start();
    let client = server.client();
    let mut remote = client.make(None, "xarm/reach").unwrap();
    let mut local = fowm_envs::make("xarm/reach").unwrap();
    // Warm up both paths, then measure side by side.
    steps_per_second(&mut remote);
    let local_rate = steps_per_second(local.as_mut());
    let remote_rate = steps_per_second(&mut remote);
    println!("xarm/reach, {STEPS} steps each:");
    println!("  in-process                 {local_rate:8.0} steps/s  {:7.1} us/step", 1e6 / local_rate);
    println!("  remote (Rust, zenoh tcp)   {remote_rate:8.0} steps/s  {:7.1} us/step", 1e6 / remote_rate);
    println!("  remote / in-process time   {:8.2}x  (+{:.1} us per step for the round trip)",
        local_rate / remote_rate, 1e6 / remote_rate - 1e6 / local_rate);
}
