//! `d4rl/antmaze-medium`: the ant in D4RL's medium maze, as its `antmaze-medium-{play,diverse}-v2`
//! evaluation envs run (the maze of `BIG_MAZE_TEST`, cells of 4 m, sparse reward, v2 resets).
//!
//! - Action: the eight hip and ankle motors' controls in [-1, 1], scaled to ±30 N·m (D4RL's
//!   `NormalizedBoxEnv`), held for 5 physics steps of 20 ms.
//! - Observation (29): qpos[..15] (the torso's x, y, z and quaternion, the eight joint angles)
//!   then qvel[..14]; the goal is not observed (D4RL's `eval` envs).
//! - Goal: near the far corner's cell, drawn again at each reset (v2): the cell's corner point
//!   (19.5, 19.5) plus uniform noise in [−0.5, 0.5] and then in [0, 0.5] on each axis.
//! - Reward: 1 within 0.5 m of the goal (x, y), else 0; reaching it ends the episode
//!   (terminated), so a return is 0 or 1. The time limit (1000 steps) truncates. The ant may
//!   fall over; that does not end an episode.
//! - Reset: the model's qpos (the torso at 0.75 m over the start cell, joints at 0) plus uniform
//!   noise of ±0.1 on each qpos, and qvel drawn from N(0, 0.1²).

use super::{compiled_model, no_episode, start};
use crate::env::{clip_action, Env};
use crate::sim::{physics, render::render_frame, scene::mocap_index};
use fowm_proto::{
    Array, BoxSpace, EnvSpec, Error, Info, InfoValue, ObsMode, Observation, ResetOutcome,
    StepOutcome,
};
use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::sync::{Arc, OnceLock};

/// The task id.
pub const TASK: &str = "d4rl/antmaze-medium";
/// Env steps per episode (the time limit).
pub const EPISODE_STEPS: u32 = 1000;
/// Physics steps per env step (D4RL's frame skip).
pub const FRAME_SKIP: usize = 5;
/// Seconds per env step: 5 × 20 ms.
pub const STEP_SECONDS: f64 = 0.1;
/// The observation's length: qpos[..15] and qvel[..14].
pub const OBS_DIM: usize = 29;
/// The action's length.
pub const ACTION_DIM: usize = 8;
/// The motors' torque at an action of ±1 (N·m).
pub const MAX_TORQUE: f64 = 30.0;
/// The side of a maze cell (m): D4RL's `maze_size_scaling`.
pub const CELL: f64 = 4.0;
/// The walls' height (m): D4RL's `maze_height` 0.5 × the cell side.
pub const WALL_HEIGHT: f64 = 2.0;
/// The distance (m) from the goal within which the ant has reached it.
pub const GOAL_RADIUS: f64 = 0.5;
/// The uniform noise on each qpos at reset.
pub const RESET_QPOS_NOISE: f64 = 0.1;
/// The standard deviation of each qvel at reset.
pub const RESET_QVEL_STD: f64 = 0.1;

/// D4RL's medium maze (`BIG_MAZE_TEST`), row by row: `#` a wall, `.` free, `R` the start (the
/// origin of the world), `G` the goal's cell. Row i, column j is the cell centred at
/// (4 j − 4, 4 i − 4).
pub const MEDIUM_MAZE: [&str; 8] = [
    "########", "#R.##..#", "#..#...#", "##...###", "#..#...#", "#.#..#.#", "#...#.G#", "########",
];

/// The (row, column) of a maze character.
fn find(maze: &[&str], what: u8) -> (usize, usize) {
    maze.iter()
        .enumerate()
        .find_map(|(i, row)| row.bytes().position(|c| c == what).map(|j| (i, j)))
        .expect("the maze has the cell")
}

/// The world (x, y) of the centre of cell (row, column): the start cell is the origin.
pub fn cell_centre(row: usize, column: usize) -> (f64, f64) {
    let (start_row, start_column) = find(&MEDIUM_MAZE, b'R');
    ((column as f64 - start_column as f64) * CELL, (row as f64 - start_row as f64) * CELL)
}

/// Whether cell (row, column) is a wall (outside the maze counts as wall).
pub fn is_wall(row: i64, column: i64) -> bool {
    let (Ok(row), Ok(column)) = (usize::try_from(row), usize::try_from(column)) else {
        return true;
    };
    MEDIUM_MAZE.get(row).and_then(|r| r.as_bytes().get(column)).is_none_or(|&c| c == b'#')
}

/// The maze's MJCF: the ant scene with a box per wall cell.
fn scene_xml() -> String {
    let mut blocks = String::new();
    for (i, row) in MEDIUM_MAZE.iter().enumerate() {
        for (j, cell) in row.bytes().enumerate() {
            if cell == b'#' {
                let (x, y) = cell_centre(i, j);
                let (half, z) = (CELL / 2.0, WALL_HEIGHT / 2.0);
                blocks.push_str(&format!(
                    "<geom name=\"block_{i}_{j}\" type=\"box\" pos=\"{x} {y} {z}\" \
                     size=\"{half} {half} {z}\" contype=\"1\" conaffinity=\"1\" \
                     rgba=\"0.7 0.5 0.3 1\"/>\n    "
                ));
            }
        }
    }
    include_str!("assets/antmaze.xml").replacen("<!--MAZE_BLOCKS-->", &blocks, 1)
}

fn model() -> Result<Arc<MjModel>, Error> {
    static MODEL: OnceLock<Result<Arc<MjModel>, String>> = OnceLock::new();
    compiled_model(&MODEL, &scene_xml(), "the AntMaze model")
}

/// A simulated D4RL AntMaze (medium).
pub struct AntMazeEnv {
    data: MjData<Arc<MjModel>>,
    spec: EnvSpec,
    action_space: BoxSpace,
    goal_marker: usize,
    goal: (f64, f64),
    rng: ChaCha8Rng,
    steps: u32,
    in_episode: bool,
}

impl AntMazeEnv {
    /// An AntMaze observing its state (the only observation D4RL defines for it); `obs` other
    /// than `state` is refused by name.
    pub fn new(obs: ObsMode) -> Result<Self, Error> {
        let model = model()?;
        let goal_marker = mocap_index(&model, "goal")?;
        let (data, spec, action_space) =
            start(TASK, obs, model, (OBS_DIM, ACTION_DIM), (EPISODE_STEPS, STEP_SECONDS))?;
        let rng = ChaCha8Rng::seed_from_u64(rand::rng().random());
        let goal = cell_centre_of_goal();
        Ok(Self { data, spec, action_space, goal_marker, goal, rng, steps: 0, in_episode: false })
    }

    /// The simulation's data (for tests and tools that inspect or construct states).
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// The current goal (x, y).
    pub fn goal(&self) -> (f64, f64) {
        self.goal
    }

    /// Moves the goal (and its marker) to (x, y), e.g. for a controller commanded elsewhere.
    pub fn set_goal(&mut self, goal: (f64, f64)) {
        self.goal = goal;
        self.data.mocap_pos_mut()[self.goal_marker] = [goal.0, goal.1, 0.5];
    }

    /// The torso's (x, y).
    pub fn xy(&self) -> (f64, f64) {
        (self.data.qpos()[0], self.data.qpos()[1])
    }

    /// The torso's distance from the goal in the plane.
    pub fn goal_distance(&self) -> f64 {
        let (x, y) = self.xy();
        ((x - self.goal.0).powi(2) + (y - self.goal.1).powi(2)).sqrt()
    }

    /// Sets the full state (qpos of 15, qvel of 14) and starts an episode from it, as a reset
    /// would, keeping the goal: for tests that need a constructed state.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Observation, Error> {
        super::set_state(&mut self.data, qpos, qvel, "an AntMaze")?;
        self.steps = 0;
        self.in_episode = true;
        Ok(self.observation())
    }

    /// The observation of the current state: qpos[..15] then qvel[..14].
    pub fn observation(&self) -> Observation {
        let state = self.data.qpos()[..15].iter().chain(&self.data.qvel()[..14]);
        Observation::single("state", Array::from_f32(state.map(|&x| x as f32).collect()))
    }

    /// A goal as a v2 reset draws it, near the goal cell's corner point.
    fn draw_goal(&mut self) -> (f64, f64) {
        let (x, y) = cell_centre_of_goal();
        let corner = -0.125 * CELL;
        let mut axis = |centre: f64| {
            let noise = self.rng.random_range(0.0..=0.25 * CELL) - 0.125 * CELL;
            let more = self.rng.random_range(0.0..=0.5) * 0.25 * CELL;
            (centre + corner + noise + more).max(0.0)
        };
        (axis(x), axis(y))
    }

    fn info(&self) -> Info {
        Info::from([
            ("is_success".to_owned(), InfoValue::Bool(self.goal_distance() <= GOAL_RADIUS)),
            ("goal_distance".to_owned(), InfoValue::Float(self.goal_distance())),
        ])
    }
}

/// The centre of the maze's goal cell.
fn cell_centre_of_goal() -> (f64, f64) {
    let (row, column) = find(&MEDIUM_MAZE, b'G');
    cell_centre(row, column)
}

impl Env for AntMazeEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reward_range(&self) -> (f64, f64) {
        (0.0, 1.0)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let goal = self.draw_goal();
        let model = self.data.model_clone();
        let qpos: Vec<f64> = model
            .qpos0()
            .iter()
            .map(|&q| q + self.rng.random_range(-RESET_QPOS_NOISE..=RESET_QPOS_NOISE))
            .collect();
        let normal = Normal::new(0.0, RESET_QVEL_STD).expect("a positive std");
        let qvel: Vec<f64> =
            (0..self.data.qvel().len()).map(|_| normal.sample(&mut self.rng)).collect();
        let obs = self.set_state(&qpos, &qvel)?;
        self.set_goal(goal);
        Ok(ResetOutcome { obs, info: self.info() })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        if !self.in_episode {
            return Err(no_episode());
        }
        let action = clip_action(&self.action_space, action)?;
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(&action) {
            *ctrl = MAX_TORQUE * a as f64;
        }
        self.in_episode = false;
        physics::step_checked(&mut self.data, FRAME_SKIP)?;
        self.steps += 1;
        let reached = self.goal_distance() <= GOAL_RADIUS;
        let truncated = !reached && self.steps >= EPISODE_STEPS;
        self.in_episode = !(reached || truncated);
        Ok(StepOutcome {
            obs: self.observation(),
            reward: if reached { 1.0 } else { 0.0 },
            terminated: reached,
            truncated,
            info: self.info(),
            reset: None,
        })
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        render_frame(&self.data, size as usize)
    }
}
