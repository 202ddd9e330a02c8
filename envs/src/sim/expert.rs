//! The scripted experts as a policy, with Gaussian action noise for mixed-quality data.

use super::XarmEnv;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// A task's scripted expert with N(0, noise²) added to each action component (then clipped).
pub struct ScriptedExpert {
    noise: Option<Normal<f64>>,
    rng: ChaCha8Rng,
}

impl ScriptedExpert {
    /// An expert with noise standard deviation `noise` (0 for the plain expert), seeded.
    pub fn new(noise: f64, seed: u64) -> Self {
        let noise =
            (noise > 0.0).then(|| Normal::new(0.0, noise).expect("a finite positive noise"));
        Self { noise, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// The expert's (noisy) action in the env's current state.
    pub fn act(&mut self, env: &XarmEnv) -> Vec<f32> {
        self.perturb(env.expert_action())
    }

    /// Adds this expert's noise to an expert `action` (from any env, e.g. a remote one), clipped to
    /// [−1, 1].
    pub fn perturb(&mut self, mut action: Vec<f32>) -> Vec<f32> {
        if let Some(noise) = &self.noise {
            for a in &mut action {
                *a = (*a as f64 + noise.sample(&mut self.rng)).clamp(-1.0, 1.0) as f32;
            }
        }
        action
    }
}
