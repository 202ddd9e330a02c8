//! How rewards are stored for replay: the authors' reward normalisers (their helper.py's
//! `get_reward_normalizer`), as a scale fixed at the run's start and a shift. Only what the
//! learner sees changes; logged and evaluated returns stay the env's.

use fowm_data::Dataset;
use fowm_lab::Config;

/// `r ↦ scale · r + shift`, applied to every reward before it is stored for replay.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardTransform {
    pub scale: f64,
    pub shift: f64,
}

impl Default for RewardTransform {
    fn default() -> Self {
        Self { scale: 1.0, shift: 0.0 }
    }
}

impl RewardTransform {
    /// The transform `config` asks for: with `reward_return_range` R > 0, the scale
    /// R / (max − min) of the offline dataset's episode returns (the D4RL locomotion
    /// normaliser; a run without a dataset keeps the scale 1); then `reward_shift`.
    pub fn for_run(config: &Config, dataset: Option<&Dataset>) -> anyhow::Result<Self> {
        let range = config.reward_return_range;
        let scale = match (range > 0.0, dataset) {
            (false, _) => 1.0,
            (true, None) => {
                tracing::warn!(
                    "reward_return_range = {range} scales rewards by the offline dataset's \
                     returns: this run has no dataset, so its rewards are stored unscaled"
                );
                1.0
            }
            (true, Some(dataset)) => {
                let returns: Vec<f64> = dataset.episodes().map(|e| e.episode_return()).collect();
                let max = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
                anyhow::ensure!(
                    max - min > 0.0,
                    "reward_return_range = {range}: the dataset's {} episodes return {min} each, \
                     so their range cannot set the reward scale (set reward_return_range = 0)",
                    returns.len()
                );
                range / (max - min)
            }
        };
        Ok(Self { scale, shift: config.reward_shift })
    }

    /// Whether it changes nothing.
    pub fn is_identity(&self) -> bool {
        *self == Self::default()
    }

    /// Transforms `rewards` in place.
    pub fn apply(&self, rewards: &mut [f32]) {
        if !self.is_identity() {
            for r in rewards {
                *r = (self.scale * *r as f64 + self.shift) as f32;
            }
        }
    }
}
