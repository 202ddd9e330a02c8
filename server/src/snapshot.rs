//! `fowm-server render`: a rendered frame (PNG) or a scripted-expert episode (GIF) of a task, so
//! that a person can look at it.

use fowm_common::frames::{gif, interleave, png};
use fowm_common::write_atomically;
use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{make_xarm_with, Env, EnvOptions, ObsMode};
use std::path::Path;

/// What to render.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// Task id, e.g. xarm/push-sphere-bright
    #[arg(long)]
    pub task: String,
    /// Reset seed
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file: .png for the first frame, .gif for an episode of the scripted expert
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Image side in pixels
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    /// Expert action noise (standard deviation) for .gif episodes
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
}

/// Renders as `args` say; returns a one-line summary.
pub fn render(args: &RenderArgs) -> anyhow::Result<String> {
    let extension =
        args.out.extension().and_then(|e| e.to_str()).unwrap_or_default().to_ascii_lowercase();
    if extension != "png" && extension != "gif" {
        anyhow::bail!("--out {} must end in .png or .gif", args.out.display());
    }
    let size = args.size as usize;
    if extension == "png" {
        // Any task's camera: its first frame after the seeded reset.
        let mut env = fowm_envs::make(&args.task)?;
        env.reset(Some(args.seed))?;
        let frame = env.render(args.size)?;
        write_png(&args.out, &interleave(frame.as_u8().expect("uint8 frames"), size), size)?;
        return Ok(format!(
            "wrote the first frame of {} (seed {}) to {}",
            args.task,
            args.seed,
            args.out.display()
        ));
    }
    let options = EnvOptions { obs: ObsMode::Rgb, image_size: args.size, ..Default::default() };
    let mut env = make_xarm_with(&args.task, &options)?;
    let first = env.reset(Some(args.seed))?.obs;
    // A scripted-expert episode: the xArm tasks have experts.
    let mut frames = vec![interleave(first.get("rgb").unwrap().as_u8().unwrap(), size)];
    let mut expert = ScriptedExpert::new(args.noise, args.seed);
    let mut total = 0.0;
    let success = loop {
        let action = expert.act(&env);
        let step = env.step(&action)?;
        total += step.reward;
        frames.push(interleave(step.obs.get("rgb").unwrap().as_u8().unwrap(), size));
        if step.terminated || step.truncated {
            break matches!(step.info.get("is_success"), Some(fowm_envs::InfoValue::Bool(true)));
        }
    };
    write_gif(&args.out, &frames, size)?;
    Ok(format!(
        "wrote an expert episode of {} (seed {}, {} frames, return {total:.2}, success {success}) to {}",
        args.task,
        args.seed,
        frames.len(),
        args.out.display()
    ))
}

/// Writes one RGB image (row-major triples, size×size) as a PNG file, atomically.
pub fn write_png(path: &Path, rgb: &[u8], size: usize) -> anyhow::Result<()> {
    write_atomically(path, &png(rgb, size as u32)?)
}

/// Writes the frames as a looping GIF, one env step (0.08 s) per frame, atomically.
fn write_gif(path: &Path, frames: &[Vec<u8>], size: usize) -> anyhow::Result<()> {
    write_atomically(path, &gif(frames, size as u16, 8)?)
}
