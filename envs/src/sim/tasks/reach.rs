//! `xarm/reach`: move the end effector to a goal point above the table.

use super::{move_towards, push3, xyz_norm_squared, Sim, Task, FULL_STEP};
use crate::sim::robot::TABLE_CENTRE;
use crate::sim::scene::{goal_marker_xml, mocap_index, SceneParts};
use fowm_proto::Error;
use mujoco_rs::prelude::MjModel;
use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Nominal goal; each episode adds U(±GOAL_NOISE) in x and y.
pub const GOAL_CENTRE: Vector3<f64> = Vector3::new(1.550, 0.287, 0.580);
pub const GOAL_NOISE: f64 = 0.125;
/// Success radius around the goal.
pub const SUCCESS_DISTANCE: f64 = 0.05;
/// Weight of the squared action norm in the reward.
pub const ACTION_PENALTY: f64 = 0.15;

/// The reach task; the goal is a mocap marker so that each env moves its own.
#[derive(Debug, Default)]
pub struct Reach {
    goal_mocap: usize,
}

impl Reach {
    pub fn new() -> Self {
        Self::default()
    }

    /// The current goal position (world frame).
    pub fn goal(&self, sim: &Sim) -> Vector3<f64> {
        Vector3::from(sim.data.mocap_pos()[self.goal_mocap])
    }

    /// Moves the goal (world frame).
    pub fn set_goal(&self, sim: &mut Sim, goal: Vector3<f64>) {
        sim.data.mocap_pos_mut()[self.goal_mocap] = goal.into();
    }
}

impl Task for Reach {
    fn id(&self) -> &'static str {
        "xarm/reach"
    }

    fn scene(&self) -> SceneParts {
        SceneParts {
            worldbody: goal_marker_xml("goal", r#"type="sphere" size="0.02""#),
            ..SceneParts::default()
        }
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), Error> {
        self.goal_mocap = mocap_index(model, "goal")?;
        Ok(())
    }

    fn controls_gripper(&self) -> bool {
        false
    }

    fn state_dim(&self) -> usize {
        14
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng) {
        let offset = Vector3::new(
            rng.random_range(-GOAL_NOISE..=GOAL_NOISE),
            rng.random_range(-GOAL_NOISE..=GOAL_NOISE),
            0.0,
        );
        self.set_goal(sim, GOAL_CENTRE + offset);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f32>) {
        let eef = sim.robot.eef(&sim.data);
        let goal = self.goal(sim);
        push3(out, &(eef - TABLE_CENTRE));
        push3(out, &sim.eef_velocity());
        push3(out, &(goal - TABLE_CENTRE));
        push3(out, &(eef - goal));
        out.push((eef - goal).norm() as f32);
        out.push(sim.robot.gripper_angle(&sim.data) as f32);
    }

    fn reward(&self, sim: &Sim, action: &[f32]) -> f64 {
        let distance = (sim.robot.eef(&sim.data) - self.goal(sim)).norm();
        -(distance + ACTION_PENALTY * xyz_norm_squared(action))
    }

    fn reward_range(&self) -> (f64, f64) {
        (-(super::SCENE_SPAN + ACTION_PENALTY * super::MAX_XYZ_NORM_SQUARED), 0.0)
    }

    fn is_success(&self, sim: &Sim) -> bool {
        (sim.robot.eef(&sim.data) - self.goal(sim)).norm() <= SUCCESS_DISTANCE
    }

    fn mixed_quality_noise(&self, hold_steps: u32) -> f64 {
        super::calibrated_noise(1.0, 0.4, hold_steps)
    }

    fn expert_action(&self, sim: &Sim) -> Vec<f32> {
        move_towards(sim, &self.goal(sim), FULL_STEP, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::sim::robot::{Robot, GRASP_OFFSET, RESET_MOCAP, RESET_NOISE};
    use crate::sim::scene::compiled_model;
    use crate::sim::XarmEnv;
    use mujoco_rs::prelude::MjData;

    /// A reach simulation with the arm at rest with its flange at `flange` and the goal at `goal`.
    fn constructed(flange: Vector3<f64>, goal: Vector3<f64>) -> (Reach, Sim) {
        let mut reach = Reach::new();
        let model = compiled_model(&reach.scene()).unwrap();
        reach.bind(&model).unwrap();
        let robot = Robot::new(&model).unwrap();
        let mut sim = Sim::new(MjData::new(model), robot);
        sim.robot.place(&mut sim.data, &flange);
        reach.set_goal(&mut sim, goal);
        sim.data.forward();
        (reach, sim)
    }

    #[test]
    fn the_grasp_site_hangs_below_the_flange() {
        let flange = Vector3::new(1.5, 0.3, 0.8);
        let (_, sim) = constructed(flange, GOAL_CENTRE);
        let eef = sim.robot.eef(&sim.data);
        assert!((eef - (flange - Vector3::new(0.0, 0.0, GRASP_OFFSET))).norm() < 1e-4, "eef {eef}");
    }

    #[test]
    fn reward_and_success_at_constructed_states() {
        let goal = Vector3::new(1.55, 0.3, 0.58);
        for (offset, success) in [(0.0, true), (0.049, true), (0.051, false), (0.2, false)] {
            let eef_target = goal + Vector3::new(offset, 0.0, 0.0);
            let (reach, sim) = constructed(eef_target + Vector3::new(0.0, 0.0, GRASP_OFFSET), goal);
            let distance = (sim.robot.eef(&sim.data) - goal).norm();
            assert!((distance - offset).abs() < 1e-4, "distance {distance} for offset {offset}");
            assert_eq!(reach.is_success(&sim), success, "offset {offset}");
            let action = [0.5, -1.0, 0.0];
            let expected = -(distance + 0.15 * (0.25 + 1.0));
            assert!((reach.reward(&sim, &action) - expected).abs() < 1e-12);
            let mut obs = Vec::new();
            reach.observe(&sim, &mut obs);
            assert_eq!(obs.len(), reach.state_dim());
            assert!((obs[12] as f64 - distance).abs() < 1e-6);
            let goal_rel = goal - TABLE_CENTRE;
            assert_eq!(&obs[6..9], &[goal_rel.x as f32, goal_rel.y as f32, goal_rel.z as f32]);
        }
    }

    #[test]
    fn seeded_resets_stay_in_their_ranges_and_repeat() {
        let mut env = XarmEnv::new(Box::new(Reach::new())).unwrap();
        let mut off_target = 0;
        for seed in 0..100 {
            let first = env.reset(Some(seed)).unwrap();
            let state = first.obs.get("state").unwrap().as_f32().unwrap().to_vec();
            let eef =
                Vector3::new(state[0] as f64, state[1] as f64, state[2] as f64) + TABLE_CENTRE;
            let start = RESET_MOCAP - Vector3::new(0.0, 0.0, GRASP_OFFSET);
            // A few starts close to the base and high are out of the arm's reach: it starts as near
            // as its joint limits allow.
            let excess = (0..3)
                .map(|axis| (eef[axis] - start[axis]).abs() - RESET_NOISE)
                .fold(f64::MIN, f64::max);
            assert!(excess <= 0.04, "seed {seed} eef {eef}");
            off_target += (excess > 0.003) as usize;
            let goal =
                Vector3::new(state[6] as f64, state[7] as f64, state[8] as f64) + TABLE_CENTRE;
            assert!(
                (goal.x - GOAL_CENTRE.x).abs() <= GOAL_NOISE + 1e-6
                    && (goal.y - GOAL_CENTRE.y).abs() <= GOAL_NOISE + 1e-6
            );
            assert!((goal.z - GOAL_CENTRE.z).abs() < 1e-6);
            // No displacement yet; the gripper open, or pushed a little by the table: the reset range
            // reaches 1.75 cm below the table top (REFERENCE.md §1), so low starts rest the fingers on it.
            assert_eq!(&state[3..6], &[0.0; 3], "seed {seed}");
            assert!(state[13] < 0.15, "seed {seed} gripper {}", state[13]);
            assert!(eef.z > 0.535, "seed {seed}: the table holds the fingers up, eef z {}", eef.z);
            assert_eq!(env.reset(Some(seed)).unwrap(), first, "seed {seed} repeats bit for bit");
        }
        assert!(off_target <= 3, "{off_target} of 100 starts out of reach");
        let a = env.reset(Some(1)).unwrap();
        let b = env.reset(Some(2)).unwrap();
        assert_ne!(a, b);
    }

    #[test]
    fn actions_move_the_end_effector_by_a_twentieth() {
        let mut env = XarmEnv::new(Box::new(Reach::new())).unwrap();
        let state =
            |o: &fowm_proto::Observation| o.get("state").unwrap().as_f32().unwrap().to_vec();
        let before = state(&env.reset(Some(5)).unwrap().obs);
        let mut after = before.clone();
        for _ in 0..3 {
            after = state(&env.step(&[0.0, 1.0, 0.0]).unwrap().obs);
        }
        // The mocap moves by exactly a/20 from link7 each step; the end effector follows it through
        // the weld, a little behind.
        let moved = after[1] - before[1];
        assert!(moved > 0.13 && moved <= 0.151, "moved {moved} m in y over 3 full steps");
        assert!((after[0] - before[0]).abs() < 0.005 && (after[2] - before[2]).abs() < 0.005);
        // Reach sends w = +1: the gripper closes.
        assert!((after[13] - 0.85).abs() < 0.02, "gripper {}", after[13]);
        // The velocity is the displacement over the last env step.
        assert!((after[4] - 0.05).abs() < 0.01, "eef y velocity {}", after[4]);
        let last = state(&env.step(&[0.0, 0.0, 0.0]).unwrap().obs);
        assert!((last[4] - (last[1] - after[1])).abs() < 1e-6);
    }

    #[test]
    fn the_workspace_clamp_holds_under_a_random_action_storm() {
        use rand::SeedableRng;
        let mut env = XarmEnv::new(Box::new(Reach::new())).unwrap();
        let ws = *env.sim().robot.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let tolerance = 0.055; // one step of motion past a bound at most
        for episode in 0..6 {
            env.reset(Some(episode)).unwrap();
            // Push hard towards one corner, then random actions, for the whole episode.
            let corner: [f32; 3] =
                [1.0 - 2.0 * (episode % 2) as f32, 1.0 - 2.0 * (episode / 2 % 2) as f32, 1.0];
            for step in 0..50 {
                let action: Vec<f32> = if step < 30 {
                    corner.to_vec()
                } else {
                    (0..3).map(|_| rng.random_range(-1.0..=1.0)).collect()
                };
                env.step(&action).unwrap();
                let eef = env.sim().robot.eef(&env.sim().data);
                for axis in 0..3 {
                    assert!(
                        eef[axis] >= ws.low[axis] - tolerance
                            && eef[axis] <= ws.high[axis] + tolerance,
                        "episode {episode} step {step}: eef {eef} outside the workspace"
                    );
                }
            }
        }
    }
}
