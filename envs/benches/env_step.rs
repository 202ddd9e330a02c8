//! In-process env step cost vs the 40 raw MuJoCo physics steps it contains.
//!
//! `cargo bench -p fowm-envs --bench env_step`. Prints steps/s, µs per step and the overhead of
//! everything the env adds (action check, clamp, mocap, observation, reward) over raw physics.

use fowm_envs::sim::robot::PHYSICS_STEPS_PER_ENV_STEP;
use fowm_envs::sim::tasks::reach::Reach;
use fowm_envs::sim::XarmEnv;
use fowm_envs::Env;
use std::time::Instant;

const STEPS: usize = 2_000;
const ROUNDS: usize = 5;

fn action(i: usize) -> [f32; 3] {
    let t = i as f32 * 0.21;
    [t.sin(), (1.3 * t).cos(), (0.7 * t).sin()]
}

/// Seconds per env step of `STEPS` steps, resetting at the end of each episode.
fn time_env_steps(env: &mut XarmEnv) -> f64 {
    env.reset(Some(0)).unwrap();
    let started = Instant::now();
    for i in 0..STEPS {
        if env.step(&action(i)).unwrap().truncated {
            env.reset(None).unwrap();
        }
    }
    started.elapsed().as_secs_f64() / STEPS as f64
}

/// Seconds per 40 raw physics steps on the same scene, moving the mocap as the env would.
fn time_raw_physics(env: &mut XarmEnv) -> f64 {
    env.reset(Some(0)).unwrap();
    let data = &mut env.sim_mut().data;
    let start = data.mocap_pos()[0];
    let started = Instant::now();
    for i in 0..STEPS {
        let a = action(i);
        let offset = if (i / 50) % 2 == 0 { 1.0 } else { -1.0 };
        data.mocap_pos_mut()[0] = [start[0] + 0.001 * a[0] as f64 * offset, start[1] + 0.001 * a[1] as f64, start[2]];
        for _ in 0..PHYSICS_STEPS_PER_ENV_STEP {
            data.step();
        }
    }
    started.elapsed().as_secs_f64() / STEPS as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let mut env = XarmEnv::new(Box::new(Reach::new())).unwrap();
    let (mut env_times, mut raw_times) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        env_times.push(time_env_steps(&mut env));
        raw_times.push(time_raw_physics(&mut env));
    }
    let (env_s, raw_s) = (median(env_times), median(raw_times));
    println!("xarm/reach in-process, state observations ({STEPS} steps x {ROUNDS} rounds, median):");
    println!("  env step            {:8.1} us  {:8.0} steps/s", env_s * 1e6, 1.0 / env_s);
    println!("  40 raw mj_step      {:8.1} us  {:8.0} steps/s", raw_s * 1e6, 1.0 / raw_s);
    println!("  env / raw physics   {:8.3}x  (overhead {:+.1} %, target < 10 %)", env_s / raw_s, (env_s / raw_s - 1.0) * 100.0);
}
