//! In-process env step cost vs the 40 raw MuJoCo physics steps it contains.
//!
//! `cargo bench --workspace --bench env_step`. The raw side replays the exact mocap targets and
//! gripper commands the env produced, on the same episodes, so both run the same physics; the
//! difference is everything the env adds (action check, clamp, mocap, observation, reward, info).

use fowm_envs::sim::robot::PHYSICS_STEPS_PER_ENV_STEP;
use fowm_envs::sim::tasks::reach::Reach;
use fowm_envs::sim::{XarmEnv, EPISODE_STEPS};
use fowm_envs::Env;
use std::time::{Duration, Instant};

const EPISODES: usize = 40;
const ROUNDS: usize = 5;

fn action(i: usize) -> [f32; 3] {
    let t = i as f32 * 0.21;
    [t.sin(), (1.3 * t).cos(), (0.7 * t).sin()]
}

/// What one env step commanded the physics: the mocap targets and the actuator controls.
type Command = (Vec<[f64; 3]>, Vec<f64>);

/// Time spent in `step` over `EPISODES` seeded episodes, and the commands the env gave the physics.
fn time_env_steps(env: &mut XarmEnv) -> (Duration, Vec<Command>) {
    let (mut spent, mut commands) = (Duration::ZERO, Vec::new());
    for episode in 0..EPISODES {
        env.reset(Some(episode as u64)).unwrap();
        for i in 0..EPISODE_STEPS as usize {
            let a = action(i + episode);
            let started = Instant::now();
            std::hint::black_box(env.step(&a).unwrap());
            spent += started.elapsed();
            let data = &env.sim().data;
            commands.push((data.mocap_pos().to_vec(), data.ctrl().to_vec()));
        }
    }
    (spent, commands)
}

/// Time spent in the raw physics of the same episodes, replaying the recorded commands.
fn time_raw_physics(env: &mut XarmEnv, commands: &[Command]) -> Duration {
    let mut spent = Duration::ZERO;
    let mut commands = commands.iter();
    for episode in 0..EPISODES {
        env.reset(Some(episode as u64)).unwrap();
        let data = &mut env.sim_mut().data;
        for _ in 0..EPISODE_STEPS {
            let (mocap, ctrl) = commands.next().unwrap();
            let started = Instant::now();
            data.mocap_pos_mut().copy_from_slice(mocap);
            data.ctrl_mut().copy_from_slice(ctrl);
            for _ in 0..PHYSICS_STEPS_PER_ENV_STEP {
                data.step();
            }
            spent += started.elapsed();
        }
    }
    spent
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let mut env = XarmEnv::new(Box::new(Reach::new())).unwrap();
    let steps = (EPISODES * EPISODE_STEPS as usize) as f64;
    let (mut env_times, mut raw_times) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        let (env_time, commands) = time_env_steps(&mut env);
        env_times.push(env_time.as_secs_f64() / steps);
        raw_times.push(time_raw_physics(&mut env, &commands).as_secs_f64() / steps);
    }
    let (env_s, raw_s) = (median(env_times), median(raw_times));
    println!(
        "xarm/reach in-process, state observations ({steps} steps x {ROUNDS} rounds, median):"
    );
    println!("  env step            {:8.1} us  {:8.0} steps/s", env_s * 1e6, 1.0 / env_s);
    println!("  40 raw mj_step      {:8.1} us  {:8.0} steps/s", raw_s * 1e6, 1.0 / raw_s);
    println!(
        "  env / raw physics   {:8.3}x  (overhead {:+.1} %, target < 10 %)",
        env_s / raw_s,
        (env_s / raw_s - 1.0) * 100.0
    );
}
