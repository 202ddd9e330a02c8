//! Evaluation videos: an episode's frames (the env's `render`: the reset frame, then one per
//! step) written as a looping GIF named by the episode and its seed, atomically (a crash never
//! leaves a partial file).

use crate::evaluate::EpisodeRecord;
use anyhow::Context;
use fowm_envs::Env;
use std::path::{Path, PathBuf};

/// The default frame side in pixels (`--video-size`; the same as `fowm-server render`'s).
pub const DEFAULT_SIZE: u32 = 224;
/// The largest frame side: the renderer's bound.
pub const MAX_SIZE: u32 = fowm_proto::EnvOptions::MAX_IMAGE_SIZE;

/// Where an evaluation's videos go and how they look.
#[derive(Clone, Debug)]
pub struct Video {
    pub dir: PathBuf,
    /// Frame side in pixels.
    pub size: u32,
    /// How long each frame shows, in hundredths of a second.
    pub frame_delay: u16,
}

impl Video {
    /// Videos in `dir` of `size`-pixel frames, played in real time for agent steps of
    /// `action_repeat` simulator steps.
    pub fn new(dir: PathBuf, size: u32, action_repeat: u32) -> Self {
        let seconds = fowm_envs::sim::robot::STEP_SECONDS * action_repeat.max(1) as f64;
        Self { dir, size, frame_delay: (100.0 * seconds).round() as u16 }
    }

    /// Makes the folder if it is missing and checks that files can be written in it; errors
    /// name `flag`, the option that gave the folder.
    pub fn prepare(&self, flag: &str) -> anyhow::Result<()> {
        let dir = &self.dir;
        anyhow::ensure!(
            (1..=MAX_SIZE).contains(&self.size),
            "--video-size {} must be in 1..={MAX_SIZE}",
            self.size
        );
        anyhow::ensure!(
            !dir.exists() || dir.is_dir(),
            "{flag} {}: not a folder (videos are written into a folder)",
            dir.display()
        );
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{flag} {}: cannot create the folder", dir.display()))?;
        let probe = dir.join(format!(".write-check-{}", std::process::id()));
        std::fs::write(&probe, b"")
            .with_context(|| format!("{flag} {}: cannot write files there", dir.display()))?;
        let _ = std::fs::remove_file(&probe);
        Ok(())
    }

    /// The video of evaluation episode `episode` with seed `seed`, named by its outcome:
    /// DIR/episode-000-seed-1000000-success.gif (or `-failure`).
    pub fn path(&self, episode: usize, seed: u64, success: bool) -> PathBuf {
        let outcome = if success { "success" } else { "failure" };
        self.dir.join(format!("episode-{episode:03}-seed-{seed}-{outcome}.gif"))
    }
}

/// One episode's frames, each row-major RGB triples.
pub struct Recording {
    size: u32,
    frames: Vec<Vec<u8>>,
}

impl Recording {
    pub fn new(size: u32) -> Self {
        Self { size, frames: Vec::new() }
    }

    /// Renders the env's current state as the next frame, captioned with the episode so far
    /// (`record`): its agent steps, return and (in green, once reached) success.
    pub fn capture(&mut self, env: &mut dyn Env, record: &EpisodeRecord) -> anyhow::Result<()> {
        let image = env.render(self.size).context("cannot render a video frame")?;
        let side = self.size as usize;
        let expected = [3, side, side];
        let pixels = image.as_u8().filter(|_| image.shape() == expected).with_context(|| {
            format!(
                "the env rendered {:?} {:?}, not uint8 {expected:?}",
                image.dtype(),
                image.shape()
            )
        })?;
        let mut frame = fowm_common::frames::interleave(pixels, side);
        let success = record.episode_success;
        let outcome = if success { "  success" } else { "" };
        let caption =
            format!("step {}  return {:.1}{outcome}", record.episode_length, record.episode_reward);
        fowm_chart::caption_frame(&mut frame, self.size, self.size, &caption, success)?;
        self.frames.push(frame);
        Ok(())
    }

    /// Writes the frames to `path` as a looping GIF, each shown `frame_delay` hundredths of a
    /// second, atomically.
    pub fn write(&self, path: &Path, frame_delay: u16) -> anyhow::Result<()> {
        let bytes = fowm_common::frames::gif(&self.frames, self.size as u16, frame_delay)?;
        fowm_common::write_atomically(path, &bytes)
            .with_context(|| format!("cannot write the video {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_say_episode_and_seed() {
        let video = Video::new(PathBuf::from("v"), 64, 2);
        let path = video.path(3, 1_000_003, true);
        assert_eq!(path, Path::new("v/episode-003-seed-1000003-success.gif"));
        assert_eq!(video.frame_delay, 16, "two 0.08 s simulator steps per frame");
    }
}
