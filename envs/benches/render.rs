//! Offscreen rendering and per-task step cost.
//!
//! `cargo bench --workspace --bench render`. Prints, for each task, env steps/s with state and with
//! `all` observations (84² pixels) and their cost relative to the raw physics of a step; then ms per
//! 84² frame for N = 1, 4, 16 envs rendered one at a time vs in one batch (one pixel read).

use fowm_envs::sim::render::{render_rgb, render_rgb_batch};
use fowm_envs::sim::robot::PHYSICS_STEPS_PER_ENV_STEP;
use fowm_envs::{make_xarm, make_xarm_with, Env, EnvOptions, ObsMode};
use std::time::Instant;

const STEPS: usize = 300;

fn steps_per_second(task: &str, obs: ObsMode) -> f64 {
    let mut env = make_xarm_with(task, &EnvOptions { obs, ..Default::default() }).unwrap();
    env.reset(Some(0)).unwrap();
    let started = Instant::now();
    for i in 0..STEPS {
        let a = env.expert_action();
        if env.step(&a).unwrap().truncated {
            env.reset(Some(i as u64)).unwrap();
        }
    }
    STEPS as f64 / started.elapsed().as_secs_f64()
}

fn raw_physics_seconds(task: &str) -> f64 {
    let mut env = make_xarm(task).unwrap();
    env.reset(Some(0)).unwrap();
    let data = &mut env.sim_mut().data;
    let started = Instant::now();
    for _ in 0..STEPS * PHYSICS_STEPS_PER_ENV_STEP {
        data.step();
    }
    started.elapsed().as_secs_f64() / STEPS as f64
}

fn main() {
    println!(
        "{:28} {:>12} {:>12} {:>10} {:>10}",
        "task", "state st/s", "all st/s", "state/raw", "all/raw"
    );
    for task in
        ["xarm/reach", "xarm/push", "xarm/lift", "xarm/peg_in_box", "xarm/push-cylinder-obstacle"]
    {
        let raw = raw_physics_seconds(task);
        let state = steps_per_second(task, ObsMode::State);
        let all = steps_per_second(task, ObsMode::All);
        println!(
            "{task:28} {state:12.0} {all:12.0} {:10.2} {:10.2}",
            1.0 / state / raw,
            1.0 / all / raw
        );
    }
    println!();
    println!("84x84 frames (ms per frame):      one at a time    batched    ratio");
    for n in [1usize, 4, 16] {
        let mut envs: Vec<_> = (0..n).map(|_| make_xarm("xarm/push").unwrap()).collect();
        for (i, env) in envs.iter_mut().enumerate() {
            env.reset(Some(i as u64)).unwrap();
        }
        let datas: Vec<_> = envs.iter().map(|e| &e.sim().data).collect();
        render_rgb_batch(&datas, 84).unwrap(); // warm up: contexts, buffers
        let rounds = 40;
        let started = Instant::now();
        for _ in 0..rounds {
            for data in &datas {
                std::hint::black_box(render_rgb(data, 84).unwrap());
            }
        }
        let single = started.elapsed().as_secs_f64() * 1e3 / (rounds * n) as f64;
        let started = Instant::now();
        for _ in 0..rounds {
            std::hint::black_box(render_rgb_batch(&datas, 84).unwrap());
        }
        let batched = started.elapsed().as_secs_f64() * 1e3 / (rounds * n) as f64;
        println!("  N = {n:2}                          {single:8.3}      {batched:8.3}   {:5.2}x  (budget 1 ms)", single / batched);
    }
}
