//! Renders the first frame of each task to /tmp/frames/TASK.png (224²) and times 84² frames.
use fowm_envs::{make_xarm_with, Env, EnvOptions, ObsMode};
fn main() {
    std::fs::create_dir_all("/tmp/frames").unwrap();
    for task in ["xarm/lift", "xarm/peg_in_box", "xarm/push-cube-obstacle"] {
        let mut env = make_xarm_with(task, &EnvOptions { obs: ObsMode::Rgb, image_size: 224, ..Default::default() }).unwrap();
        let obs = env.reset(Some(2)).unwrap().obs;
        let chw = obs.get("rgb").unwrap().as_u8().unwrap();
        let plane = 224 * 224;
        let mut ppm = format!("P6 224 224 255\n").into_bytes();
        for i in 0..plane { for c in 0..3 { ppm.push(chw[c * plane + i]); } }
        std::fs::write(format!("/tmp/frames/{}.ppm", task.replace('/', "_")), ppm).unwrap();
    }
}
