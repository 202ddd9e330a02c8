//! The D4RL AntMaze (medium): the maze's layout and walls, seeded resets and v2 goals, the sparse
//! reward and its termination at states built by hand, the time limit, an ant that moves under
//! actuation, and a top-down camera.

use fowm_envs::d4rl::antmaze::{self, AntMazeEnv, MEDIUM_MAZE};
use fowm_envs::{make, Env, ErrorCode, ObsMode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The model's qpos with the torso moved to (x, y).
fn standing_at(env: &AntMazeEnv, x: f64, y: f64) -> Vec<f64> {
    let mut qpos = env.data().model_clone().qpos0().to_vec();
    qpos[0] = x;
    qpos[1] = y;
    qpos
}

#[test]
fn the_maze_is_d4rls_medium_maze_with_the_start_at_the_origin() {
    assert_eq!(MEDIUM_MAZE.len(), 8);
    assert!(MEDIUM_MAZE.iter().all(|row| row.len() == 8));
    assert_eq!(antmaze::cell_centre(1, 1), (0.0, 0.0), "the start cell");
    assert_eq!(antmaze::cell_centre(6, 6), (20.0, 20.0), "the goal cell");
    let free = MEDIUM_MAZE.iter().map(|r| r.bytes().filter(|&c| c != b'#').count()).sum::<usize>();
    assert_eq!(free, 26);
    assert!(antmaze::is_wall(1, 3) && !antmaze::is_wall(1, 2) && antmaze::is_wall(-1, 0));
    let env = AntMazeEnv::new(ObsMode::State).unwrap();
    let walls = 64 - free;
    let model = env.data().model_clone();
    assert_eq!(
        model.ffi().ngeom as usize,
        walls + 1 + 1 + 1 + 12,
        "floor, walls, goal, torso, legs"
    );
}

#[test]
fn resets_are_seeded_near_the_start_with_a_goal_near_the_far_corner() {
    let mut a = make("d4rl/antmaze-medium").unwrap();
    let mut b = AntMazeEnv::new(ObsMode::State).unwrap();
    let first = a.reset(Some(4)).unwrap().obs;
    assert_eq!(first, b.reset(Some(4)).unwrap().obs);
    let s = first.get("state").unwrap().as_f32().unwrap();
    assert_eq!(s.len(), antmaze::OBS_DIM);
    assert!(s[0].abs() <= 0.1 && s[1].abs() <= 0.1 && (s[2] - 0.75).abs() <= 0.1, "{s:?}");
    let mut goals = Vec::new();
    for seed in 0..50 {
        b.reset(Some(seed)).unwrap();
        let (x, y) = b.goal();
        assert!((19.0..=20.5).contains(&x) && (19.0..=20.5).contains(&y), "seed {seed}: {x}, {y}");
        goals.push((x, y));
    }
    goals.dedup();
    assert_eq!(goals.len(), 50, "v2 resets draw a new goal each episode");
}

#[test]
fn the_reward_is_one_at_the_goal_which_ends_the_episode() {
    let mut env = AntMazeEnv::new(ObsMode::State).unwrap();
    env.reset(Some(0)).unwrap();
    let (gx, gy) = env.goal();
    let qpos = standing_at(&env, gx + 0.1, gy - 0.1);
    env.set_state(&qpos, &[0.0; 14]).unwrap();
    let step = env.step(&[0.0; 8]).unwrap();
    assert_eq!(step.reward, 1.0);
    assert!(step.terminated && !step.truncated);
    assert!(matches!(step.info["is_success"], fowm_envs::InfoValue::Bool(true)));
    assert_eq!(env.step(&[0.0; 8]).unwrap_err().code, ErrorCode::EpisodeOver);
    // A metre away: nothing, and the episode goes on.
    let qpos = standing_at(&env, gx - 1.0, gy);
    env.set_state(&qpos, &[0.0; 14]).unwrap();
    let step = env.step(&[0.0; 8]).unwrap();
    assert_eq!(step.reward, 0.0);
    assert!(!step.terminated && !step.truncated);
}

#[test]
fn a_resting_ant_is_truncated_by_the_time_limit() {
    let mut env = AntMazeEnv::new(ObsMode::State).unwrap();
    env.reset(Some(1)).unwrap();
    for t in 1..=antmaze::EPISODE_STEPS {
        let step = env.step(&[0.0; 8]).unwrap();
        assert!(!step.terminated, "step {t}");
        assert_eq!(step.truncated, t == antmaze::EPISODE_STEPS, "step {t}");
    }
}

#[test]
fn the_ant_moves_under_actuation_and_the_walls_stop_it() {
    let mut env = AntMazeEnv::new(ObsMode::State).unwrap();
    env.reset(Some(2)).unwrap();
    // D4RL's actuator order: actions 0 and 1 drive hip_4 and ankle_4 (qpos 13 and 14, the last
    // leg of the body tree); full torque on them alone drives both to the top of their ranges.
    for _ in 0..20 {
        env.step(&[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    }
    let qpos = env.data().qpos();
    let (hip_4, ankle_4, hip_1) = (qpos[13], qpos[14], qpos[7]);
    assert!(hip_4 > 25f64.to_radians(), "hip_4 at {:.1}°", hip_4.to_degrees());
    assert!(ankle_4 > 65f64.to_radians(), "ankle_4 at {:.1}°", ankle_4.to_degrees());
    assert!(hip_1.abs() < 20f64.to_radians(), "hip_1, undriven, at {:.1}°", hip_1.to_degrees());
    // Random torques for 10 s move the torso.
    env.reset(Some(3)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let start = env.xy();
    for _ in 0..100 {
        let action: Vec<f32> = (0..8).map(|_| rng.random_range(-1.0..=1.0)).collect();
        env.step(&action).unwrap();
    }
    let (x, y) = env.xy();
    let moved = ((x - start.0).powi(2) + (y - start.1).powi(2)).sqrt();
    assert!(moved > 0.05, "the torso moved {moved} m");
    // Thrown at 10 m/s at the wall 6 m along x, it stays on this side of it.
    let qpos = standing_at(&env, 4.0, 0.0);
    let mut qvel = [0.0; 14];
    qvel[0] = 10.0;
    env.set_state(&qpos, &qvel).unwrap();
    for _ in 0..20 {
        env.step(&[0.0; 8]).unwrap();
    }
    assert!(env.xy().0 < 6.0 - 0.2, "the torso is at x = {}", env.xy().0);
}

#[test]
fn the_camera_sees_the_maze_and_the_goal() {
    let mut env = AntMazeEnv::new(ObsMode::State).unwrap();
    env.reset(Some(0)).unwrap();
    let frame = env.render(64).unwrap();
    let p = frame.as_u8().unwrap();
    let n = p.len() / 3;
    let (r, g, b) = (&p[..n], &p[n..2 * n], &p[2 * n..]);
    let walls = (0..n).filter(|&i| r[i] > 120 && r[i] > b[i] + 40 && g[i] > b[i]).count();
    let goal = (0..n).filter(|&i| r[i] > 150 && g[i] < 80 && b[i] < 80).count();
    assert!(walls > n / 5, "{walls} wall pixels of {n}");
    assert!(goal >= 1, "the goal marker is in view");
    assert!(AntMazeEnv::new(ObsMode::Rgb).is_err());
}
