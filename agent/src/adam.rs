//! Adam (β₁ 0.9, β₂ 0.999) with global gradient-norm clipping, whose state (moments and step) can be
//! saved in checkpoints and restored.

use crate::fused;
use tch::{Kind, Tensor};

pub struct Adam {
    params: Vec<(String, Tensor)>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    /// Each parameter's change in a step, for the one-pass CPU kernel.
    deltas: Vec<Tensor>,
    steps: i64,
    pub lr: f64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

impl Adam {
    pub fn new(params: Vec<(String, Tensor)>, lr: f64) -> Self {
        let zeros = |p: &Vec<(String, Tensor)>| p.iter().map(|(_, t)| t.zeros_like()).collect();
        Self {
            first: zeros(&params),
            second: zeros(&params),
            deltas: zeros(&params),
            params,
            steps: 0,
            lr,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Clips the gradients to total norm `max_norm`, takes one Adam step and returns the norm
    /// before clipping. Gradients with a non-finite norm (a NaN or an infinity anywhere) are not
    /// applied: the parameters and moments stay as they were, and the norm says why. Float32 CPU parameters take one pass of
    /// `fowm_kernels::elementwise::adam_step` (moments and change) and one subtraction each;
    /// others take libtorch's elementwise ops.
    pub fn step(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).collect();
            let squares = |g: &Tensor| {
                fused::floats(g).map_or_else(
                    || g.square().sum(Kind::Double).double_value(&[]),
                    fowm_kernels::elementwise::sum_of_squares,
                )
            };
            let norm = grads.iter().filter(|g| g.defined()).map(squares).sum::<f64>().sqrt();
            if !norm.is_finite() {
                return norm;
            }
            let scale = if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 };
            self.steps += 1;
            let correction1 = 1.0 - BETA1.powi(self.steps as i32);
            let correction2 = 1.0 - BETA2.powi(self.steps as i32);
            let constants = fowm_kernels::elementwise::AdamStep {
                scale: scale as f32,
                beta1: BETA1 as f32,
                beta2: BETA2 as f32,
                correction1: correction1 as f32,
                correction2: correction2 as f32,
                lr: self.lr as f32,
                epsilon: EPSILON as f32,
            };
            for (i, grad) in grads.iter().enumerate() {
                if !grad.defined() {
                    continue;
                }
                let mut param = self.params[i].1.shallow_clone();
                // SAFETY: the moments and deltas are this optimiser's own tensors; checkpoints read
                // them only between steps.
                let fused_step = unsafe {
                    (
                        fused::floats(grad),
                        fused::floats_mut(&self.first[i]),
                        fused::floats_mut(&self.second[i]),
                        fused::floats_mut(&self.deltas[i]),
                    )
                };
                if let (Some(g), Some(m), Some(v), Some(delta)) = fused_step {
                    fowm_kernels::elementwise::adam_step(g, m, v, delta, constants);
                    // A libtorch subtraction, so that autograd sees the parameter change.
                    param -= &self.deltas[i];
                    continue;
                }
                let grad = grad * scale;
                self.first[i] *= BETA1;
                self.first[i] += &grad * (1.0 - BETA1);
                self.second[i] *= BETA2;
                self.second[i] += grad.square() * (1.0 - BETA2);
                param -= (&self.first[i] / correction1)
                    / ((&self.second[i] / correction2).sqrt() + EPSILON)
                    * self.lr;
            }
            norm
        })
    }

    /// The optimiser state as named tensors under `prefix` (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = Vec::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("{prefix}.m.{name}"), self.first[i].shallow_clone()));
            out.push((format!("{prefix}.v.{name}"), self.second[i].shallow_clone()));
        }
        out.push((format!("{prefix}.steps"), Tensor::from_slice(&[self.steps])));
        out
    }

    /// Restores the state saved by [`Adam::state`].
    pub fn load_state(
        &mut self,
        prefix: &str,
        saved: &std::collections::HashMap<String, Tensor>,
    ) -> anyhow::Result<()> {
        let get = |key: String| {
            saved.get(&key).ok_or_else(|| anyhow::anyhow!("the checkpoint lacks {key}"))
        };
        tch::no_grad(|| -> anyhow::Result<()> {
            for (i, (name, _)) in self.params.iter().enumerate() {
                self.first[i].copy_(get(format!("{prefix}.m.{name}"))?);
                self.second[i].copy_(get(format!("{prefix}.v.{name}"))?);
            }
            Ok(())
        })?;
        self.steps = get(format!("{prefix}.steps"))?.int64_value(&[0]);
        Ok(())
    }
}
