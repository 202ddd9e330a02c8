//! `fowm-server render`: a rendered frame (PNG) or a scripted-expert episode (GIF) of a task, so
//! that a person can look at it.

use fowm_envs::sim::ScriptedExpert;
use fowm_envs::{make_xarm_with, Env, EnvOptions, ObsMode};
use std::fs::File;
use std::io::BufWriter;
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
    let options = EnvOptions { obs: ObsMode::Rgb, image_size: args.size, ..Default::default() };
    let mut env = make_xarm_with(&args.task, &options)?;
    let first = env.reset(Some(args.seed))?.obs;
    let size = args.size as usize;
    match extension.as_str() {
        "png" => {
            write_png(
                &args.out,
                &interleave(first.get("rgb").unwrap().as_u8().unwrap(), size),
                size,
            )?;
            Ok(format!(
                "wrote the first frame of {} (seed {}) to {}",
                args.task,
                args.seed,
                args.out.display()
            ))
        }
        "gif" => {
            let mut frames = vec![interleave(first.get("rgb").unwrap().as_u8().unwrap(), size)];
            let mut expert = ScriptedExpert::new(args.noise, args.seed);
            let mut total = 0.0;
            let success = loop {
                let action = expert.act(&env);
                let step = env.step(&action)?;
                total += step.reward;
                frames.push(interleave(step.obs.get("rgb").unwrap().as_u8().unwrap(), size));
                if step.terminated || step.truncated {
                    break matches!(
                        step.info.get("is_success"),
                        Some(fowm_envs::InfoValue::Bool(true))
                    );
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
        _ => unreachable!("checked above"),
    }
}

/// 3×H×W channel planes to row-major RGB triples.
pub fn interleave(chw: &[u8], size: usize) -> Vec<u8> {
    let plane = size * size;
    (0..plane).flat_map(|i| [chw[i], chw[plane + i], chw[2 * plane + i]]).collect()
}

/// Writes via a temporary file renamed into place, so a failed write leaves no partial image.
fn write_atomically(
    path: &Path,
    write: impl FnOnce(BufWriter<File>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = path.with_extension("partial");
    write(BufWriter::new(File::create(&tmp)?))?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

pub fn write_png(path: &Path, rgb: &[u8], size: usize) -> anyhow::Result<()> {
    use mujoco_rs::renderer::png;
    write_atomically(path, |file| {
        let mut encoder = png::Encoder::new(file, size as u32, size as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.write_header()?.write_image_data(rgb)?;
        Ok(())
    })
}

fn write_gif(path: &Path, frames: &[Vec<u8>], size: usize) -> anyhow::Result<()> {
    write_atomically(path, |file| {
        let mut encoder = gif::Encoder::new(file, size as u16, size as u16, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        for rgb in frames {
            let mut frame = gif::Frame::from_rgb_speed(size as u16, size as u16, rgb, 10);
            frame.delay = 8; // hundredths of a second: one env step of 0.08 s
            encoder.write_frame(&frame)?;
        }
        Ok(())
    })
}
