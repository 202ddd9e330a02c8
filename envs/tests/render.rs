//! Pixel observations: the objects and targets appear where the camera projects them, images are
//! deterministic, and the observation modes have their documented keys, shapes and dtypes.

use fowm_envs::sim::XarmEnv;
use fowm_envs::{make_xarm_with, Env, EnvOptions, ObsMode, Space};
use mujoco_rs::prelude::MjtObjBase;
use nalgebra::{Matrix3, Vector3};

fn rgb_env(task: &str, size: u32) -> XarmEnv {
    make_xarm_with(task, &EnvOptions { obs: ObsMode::Rgb, image_size: size, ..Default::default() })
        .unwrap()
}

/// The pixel (column, row) where the agent camera sees world point `p`.
fn project(env: &XarmEnv, p: Vector3<f64>, size: usize) -> (usize, usize) {
    let data = &env.sim().data;
    let camera = data.model().name_to_id(MjtObjBase::mjOBJ_CAMERA, "camera0").unwrap();
    let pos = Vector3::from(data.cam_xpos()[camera]);
    let rot = Matrix3::from_row_slice(&data.cam_xmat()[camera]);
    let local = rot.transpose() * (p - pos); // camera looks along −z, y up
    let focal = (size as f64 / 2.0) / (50f64.to_radians() / 2.0).tan();
    let u = size as f64 / 2.0 + focal * local.x / -local.z;
    let v = size as f64 / 2.0 - focal * local.y / -local.z;
    (u.round() as usize, v.round() as usize)
}

/// Whether some pixel within `radius` of (u, v) satisfies `colour`.
fn colour_near(
    chw: &[u8],
    size: usize,
    (u, v): (usize, usize),
    radius: usize,
    colour: impl Fn(u8, u8, u8) -> bool,
) -> bool {
    let plane = size * size;
    let lo = |x: usize| x.saturating_sub(radius);
    let hi = |x: usize| (x + radius).min(size - 1);
    (lo(v)..=hi(v)).any(|y| {
        (lo(u)..=hi(u)).any(|x| {
            let i = y * size + x;
            colour(chw[i], chw[plane + i], chw[2 * plane + i])
        })
    })
}

fn green(r: u8, g: u8, b: u8) -> bool {
    g as i32 > r as i32 + 30 && g as i32 > b as i32 + 30
}

fn red(r: u8, g: u8, b: u8) -> bool {
    r as i32 > g as i32 + 40 && r as i32 > b as i32 + 40
}

fn image(env: &mut XarmEnv, seed: u64) -> Vec<u8> {
    let obs = env.reset(Some(seed)).unwrap().obs;
    obs.get("rgb").unwrap().as_u8().unwrap().to_vec()
}

fn mean(pixels: &[u8]) -> f64 {
    pixels.iter().map(|&p| p as f64).sum::<f64>() / pixels.len() as f64
}

#[test]
fn push_object_and_goal_appear_where_projected() {
    let size = 84;
    for task in ["xarm/push", "xarm/push-sphere", "xarm/push-cylinder-obstacle"] {
        let mut env = rgb_env(task, size as u32);
        for seed in 0..5 {
            let pixels = image(&mut env, seed);
            let state = env.task_state();
            let c = fowm_envs::sim::robot::TABLE_CENTRE;
            let goal = Vector3::new(state[6] as f64, state[7] as f64, state[8] as f64) + c;
            let object = Vector3::new(state[9] as f64, state[10] as f64, state[11] as f64) + c;
            assert!(
                colour_near(&pixels, size, project(&env, object, size), 2, green),
                "{task} seed {seed}: no green object where projected"
            );
            assert!(
                colour_near(&pixels, size, project(&env, goal, size), 2, red),
                "{task} seed {seed}: no red goal where projected"
            );
        }
    }
}

#[test]
fn reach_goal_appears_and_images_are_not_blank() {
    let size = 84;
    let mut env = rgb_env("xarm/reach", size as u32);
    for seed in 0..5 {
        let pixels = image(&mut env, seed);
        let state = env.task_state();
        let goal = Vector3::new(state[6] as f64, state[7] as f64, state[8] as f64)
            + fowm_envs::sim::robot::TABLE_CENTRE;
        assert!(
            colour_near(&pixels, size, project(&env, goal, size), 2, red),
            "seed {seed}: no red goal where projected"
        );
        let m = mean(&pixels);
        let spread =
            pixels.iter().map(|&p| (p as f64 - m).powi(2)).sum::<f64>() / pixels.len() as f64;
        assert!(
            m > 10.0 && spread.sqrt() > 10.0,
            "seed {seed}: blank-looking image (mean {m}, std {})",
            spread.sqrt()
        );
    }
}

#[test]
fn bright_lighting_brightens_the_image() {
    let plain = mean(&image(&mut rgb_env("xarm/push-cube", 84), 0));
    let bright = mean(&image(&mut rgb_env("xarm/push-cube-bright", 84), 0));
    assert!(bright > plain * 1.3, "bright {bright} vs plain {plain}");
}

#[test]
fn images_are_deterministic_and_sized() {
    let mut a = rgb_env("xarm/lift", 64);
    let mut b = rgb_env("xarm/lift", 64);
    let first = image(&mut a, 4);
    assert_eq!(first.len(), 3 * 64 * 64);
    assert_eq!(first, image(&mut b, 4));
    let after = a.step(&[0.5, 0.0, -0.5, -1.0]).unwrap().obs;
    let again = b.step(&[0.5, 0.0, -0.5, -1.0]).unwrap().obs;
    assert_eq!(after, again);
    assert_ne!(after.get("rgb").unwrap().as_u8().unwrap(), first.as_slice(), "the arm moved");
    let large = image(&mut rgb_env("xarm/lift", 224), 4);
    assert_eq!(large.len(), 3 * 224 * 224);
}

#[test]
fn all_mode_has_rgb_and_robot_state() {
    let mut env =
        make_xarm_with("xarm/peg_in_box", &EnvOptions { obs: ObsMode::All, ..Default::default() })
            .unwrap();
    let Space::Dict(dict) = &env.spec().observation_space else { panic!("all is a Dict space") };
    assert_eq!(dict.spaces["rgb"].as_box().unwrap().shape, vec![3, 84, 84]);
    assert_eq!(dict.spaces["state"].as_box().unwrap().shape, vec![4]);
    let obs = env.reset(Some(1)).unwrap().obs;
    let robot = obs.get("state").unwrap().as_f32().unwrap().to_vec();
    let eef = env.sim().robot.eef(&env.sim().data);
    assert_eq!(
        &robot[..3],
        &[eef.x as f32, eef.y as f32, eef.z as f32],
        "world-frame end effector"
    );
    assert_eq!(robot[3], env.task_state()[34], "gripper angle");
    assert_eq!(obs.get("rgb").unwrap().len(), 3 * 84 * 84);
}

#[test]
fn bad_image_sizes_are_rejected_by_name() {
    for size in [0, 4096] {
        let err = fowm_envs::make_with(
            "xarm/reach",
            &EnvOptions { obs: ObsMode::Rgb, image_size: size, ..Default::default() },
        )
        .err()
        .unwrap();
        assert!(err.message.contains("image_size"), "{}", err.message);
    }
}

#[test]
fn a_batch_renders_exactly_what_single_renders_do() {
    use fowm_envs::sim::render::{render_rgb, render_rgb_batch};
    let mut envs: Vec<XarmEnv> =
        (0..6).map(|_| fowm_envs::make_xarm("xarm/push-sphere").unwrap()).collect();
    for (seed, env) in envs.iter_mut().enumerate() {
        env.reset(Some(seed as u64)).unwrap();
    }
    let datas: Vec<_> = envs.iter().map(|e| &e.sim().data).collect();
    let batched = render_rgb_batch(&datas, 84).unwrap();
    assert_eq!(batched.len(), 6);
    for (i, data) in datas.iter().enumerate() {
        assert_eq!(batched[i], render_rgb(data, 84).unwrap(), "env {i}");
    }
    assert_ne!(batched[0], batched[1], "different seeds, different images");
    // More views than one buffer holds (12 × 12 at 84 px) split into several reads.
    let many: Vec<_> = (0..150).map(|i| datas[i % 6]).collect();
    let images = render_rgb_batch(&many, 84).unwrap();
    assert_eq!(images[149], batched[149 % 6]);
}
