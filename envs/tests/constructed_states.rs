//! Rewards, success thresholds, reset ranges and the gripper of push, lift and peg_in_box, at
//! states built by hand.

use fowm_envs::sim::robot::{GRASP_OFFSET, TABLE_CENTRE};
use fowm_envs::sim::tasks::{lift, peg_in_box, push};
use fowm_envs::{make_xarm, Env};
use nalgebra::Vector3;

fn state(env: &mut fowm_envs::sim::XarmEnv) -> Vec<f32> {
    env.task_state()
}

fn v3(s: &[f32]) -> Vector3<f64> {
    Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64)
}

#[test]
fn push_resets_in_range_and_rewards_object_distance() {
    let mut env = make_xarm("xarm/push").unwrap();
    for seed in 0..30 {
        env.reset(Some(seed)).unwrap();
        let s = state(&mut env);
        let goal = v3(&s[6..9]) + TABLE_CENTRE;
        let obj = v3(&s[9..12]) + TABLE_CENTRE;
        assert!(
            (obj.x - push::OBJECT_START.x).abs() <= push::OBJECT_NOISE + 1e-3,
            "seed {seed} obj {obj}"
        );
        assert!(
            (obj.y - push::OBJECT_START.y).abs() <= push::OBJECT_NOISE + 1e-3,
            "seed {seed} obj {obj}"
        );
        assert!(
            (obj.z - (push::TABLE_TOP + push::OBJECT_HALF_SIZE)).abs() < 2e-3,
            "seed {seed}: on the table, z {}",
            obj.z
        );
        assert!(
            (goal.x - push::GOAL_CENTRE.x).abs() <= push::GOAL_NOISE
                && (goal.y - push::GOAL_CENTRE.y).abs() <= push::GOAL_NOISE
        );
        assert!((goal.z - push::GOAL_CENTRE.z).abs() < 1e-6);
        assert!(((s[33] as f64) - (obj - goal).norm()).abs() < 1e-5);
    }
    // Zero action: the reward is minus the object's distance to the goal.
    env.reset(Some(1)).unwrap();
    let step = env.step(&[0.0, 0.0, 0.0]).unwrap();
    let s = state(&mut env);
    assert!((step.reward + s[33] as f64).abs() < 1e-5, "{} vs {}", step.reward, s[33]);
    // Full action in x: 0.15 penalty on top.
    let step = env.step(&[1.0, 0.0, 0.0]).unwrap();
    let s = state(&mut env);
    assert!((step.reward + s[33] as f64 + 0.15).abs() < 1e-5);
}

#[test]
fn lift_gripper_follows_w_and_the_pick_term_pays_height() {
    let mut env = make_xarm("xarm/lift").unwrap();
    env.reset(Some(2)).unwrap();
    let mut s = state(&mut env);
    assert!(s[27] < 0.15, "starts open: {}", s[27]);
    for _ in 0..2 {
        env.step(&[0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    s = state(&mut env);
    assert!(s[27] > 0.8, "w = +1 closes: {}", s[27]);
    for _ in 0..2 {
        env.step(&[0.0, 0.0, 0.0, -1.0]).unwrap();
    }
    s = state(&mut env);
    assert!(s[27] < 0.05, "w = −1 opens: {}", s[27]);
    // Far from the cube, nothing lifted: reach term only, with the height mismatch penalty.
    let step = env.step(&[0.0, 0.0, 0.0, -1.0]).unwrap();
    s = state(&mut env);
    // Lift state: eef 0..3, eef vel 3..6, obj 6..9, quat 9..13, obj vel 13..16, obj angvel 16..19,
    // eef − obj 19..22, ‖eef − obj‖ 22, ‖eef_xy − obj_xy‖ 23, z_t − c_z 24, z_t − obj_z 25, z_t − eef_z 26, gripper 27.
    let (d, d_xy, dz) = (s[22] as f64, s[23] as f64, s[21] as f64);
    let expected = if d_xy < 0.05 { -d } else { -d - 2.0 * dz.abs() } / 100.0;
    assert!(
        d >= 0.05 && (step.reward - expected).abs() < 1e-5,
        "reward {} expected {expected}",
        step.reward
    );
    // z_t is 15 cm above the start height, in the table-centre frame like the other heights.
    let obj_z = s[8] as f64 + TABLE_CENTRE.z;
    let z_t = s[24] as f64 + TABLE_CENTRE.z;
    assert!(((s[25] as f64) - (z_t - obj_z)).abs() < 1e-5);
    assert!((z_t - (obj_z + lift::LIFT_HEIGHT)).abs() < 2e-3, "z_t {z_t} obj {obj_z}");
}

#[test]
fn lift_succeeds_once_the_expert_holds_the_cube_high_and_pays_z_t() {
    let mut env = make_xarm("xarm/lift").unwrap();
    env.reset(Some(0)).unwrap();
    let mut last = None;
    for _ in 0..50 {
        let a = env.expert_action();
        let step = env.step(&a).unwrap();
        if matches!(step.info.get("is_success"), Some(fowm_envs::InfoValue::Bool(true))) {
            last = Some(step);
            break;
        }
    }
    let step = last.expect("the expert lifts the cube");
    let s = state(&mut env);
    let z_t = s[24] as f64 + TABLE_CENTRE.z;
    // pick term z_t plus a reach term within a few centimetres: at most 0.05/100 off.
    assert!((step.reward - z_t).abs() < 0.01, "reward {} vs z_t {z_t}", step.reward);
}

#[test]
fn peg_starts_high_carrying_the_peg_and_rewards_being_over_the_box() {
    let mut env = make_xarm("xarm/peg_in_box").unwrap();
    for seed in 0..20 {
        env.reset(Some(seed)).unwrap();
        let s = state(&mut env);
        let eef = v3(&s[0..3]) + TABLE_CENTRE;
        let peg = v3(&s[9..12]) + TABLE_CENTRE;
        let target = v3(&s[6..9]) + TABLE_CENTRE;
        assert!(
            (eef.z - (peg_in_box::START_HEIGHT - GRASP_OFFSET)).abs() < 0.055,
            "seed {seed} eef {eef}"
        );
        assert!(
            (eef - peg - Vector3::new(0.0, 0.0, peg_in_box::PEG_DROP)).norm() < 2e-3,
            "seed {seed}: peg below the grasp site"
        );
        assert!((target.x - peg_in_box::BOX_CENTRE.x).abs() <= peg_in_box::BOX_NOISE);
        assert!((target.y - peg_in_box::BOX_CENTRE.y).abs() <= peg_in_box::BOX_NOISE);
    }
    // Far from the box: no bonus, reward = −d_xy − 0.2‖a‖².
    env.reset(Some(0)).unwrap();
    let step = env.step(&[0.0, 0.0, 0.0]).unwrap();
    let s = state(&mut env);
    let d_xy = (s[28] as f64).hypot(s[29] as f64);
    assert!(d_xy > 0.045 && (step.reward + d_xy).abs() < 1e-5);
    // In the box (the expert's final state): success and a reward near 2 − 6 d.
    for _ in 0..49 {
        let a = env.expert_action();
        env.step(&a).unwrap();
    }
    let s = state(&mut env);
    assert!((s[33] as f64) <= peg_in_box::SUCCESS_DISTANCE, "peg-box distance {}", s[33]);
}
