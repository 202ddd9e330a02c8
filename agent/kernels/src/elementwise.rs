//! Elementwise kernels, each one pass: Mish (and, for a backward, its slope), ReLU in place, Σx²
//! and the Adam step.
//!
//! With n = eˣ(eˣ + 2): tanh(softplus(x)) = n / (n + 2), and
//! mish′(x) = tanh(softplus(x)) + 4·x·eˣ(eˣ + 1) / (n + 2)²; eˣ is clamped at e²⁰ (beyond which
//! mish(x) = x and mish′(x) = 1 in float32) and taken as 0 below e⁻⁸⁷, so that nothing overflows.

use crate::parallel::{for_parts, for_parts3, parallel_for, Shared};
use crate::path::kernel;
use crate::{bf16, exp_clamped, Element};

/// Panics unless the slices are equally long (naming the kernel).
fn same_length(kernel: &str, lens: &[usize]) {
    assert!(lens.windows(2).all(|w| w[0] == w[1]), "{kernel}: slices of unequal length {lens:?}");
}

/// mish(x) of each `xs` into `ys` (float32 or bfloat16, computed in float32).
pub fn mish<E: Element>(xs: &[E], ys: &mut [E]) {
    same_length("mish", &[xs.len(), ys.len()]);
    for_parts(ys, &|r, ys| mish_values(&xs[r], ys));
}

/// mish(x) − x·mish′(x) of each `xs` into `offsets` and mish′(x) into `slopes`: mish(x) is then
/// `offset + x·slope` (to float32 rounding), whose gradient is exactly the slope.
pub fn mish_with_slope(xs: &[f32], offsets: &mut [f32], slopes: &mut [f32]) {
    same_length("mish_with_slope", &[xs.len(), offsets.len(), slopes.len()]);
    let (offsets, slopes) = (Shared::new(offsets), Shared::new(slopes));
    parallel_for(xs.len(), &|r| {
        // SAFETY: the parts' ranges are disjoint.
        let cs = unsafe { offsets.part(r.clone()) };
        // SAFETY: as above.
        let ds = unsafe { slopes.part(r.clone()) };
        mish_slope_values(&xs[r], cs, ds)
    });
}

/// max(x, 0) in place (float32 or bfloat16); NaN stays NaN, −0 and negatives become +0.
pub fn relu<E: Element + Relu>(xs: &mut [E]) {
    for_parts(xs, &|_, xs| E::relu_part(xs));
}

/// Σ x², accumulated in float64.
pub fn sum_of_squares(xs: &[f32]) -> f64 {
    sum_of_squares_values(xs)
}

/// The constants of one Adam step.
#[derive(Clone, Copy, Debug)]
pub struct AdamStep {
    /// The gradients' clipping factor.
    pub scale: f32,
    pub beta1: f32,
    pub beta2: f32,
    /// The bias corrections 1 − β₁ᵗ and 1 − β₂ᵗ.
    pub correction1: f32,
    pub correction2: f32,
    pub lr: f32,
    pub epsilon: f32,
}

/// One Adam step of the moments `first` and `second` from `grads` (clipped by `k.scale`); the
/// parameters' change goes to `deltas`, to be subtracted by the caller. All four equally long.
pub fn adam_step(
    grads: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    deltas: &mut [f32],
    k: AdamStep,
) {
    same_length("adam_step", &[grads.len(), first.len(), second.len(), deltas.len()]);
    for_parts3(first, second, deltas, &|r, m, v, d| adam_step_part(&grads[r], m, v, d, k));
}

kernel! {
    /// mish(x) into `ys`.
    fn mish_values<E: Element>(xs: &[E], ys: &mut [E]) {
        for (y, &x) in ys.iter_mut().zip(xs) {
            let x = x.load();
            let e = exp_clamped(x);
            let n = e * (e + 2.0);
            *y = E::store(x * (n / (n + 2.0)));
        }
    }
}

kernel! {
    /// mish(x) − x·mish′(x) into `cs` and mish′(x) into `ds`.
    fn mish_slope_values(xs: &[f32], cs: &mut [f32], ds: &mut [f32]) {
        for ((c, d), &x) in cs.iter_mut().zip(ds.iter_mut()).zip(xs) {
            let e = exp_clamped(x);
            let n = e * (e + 2.0);
            let m = n + 2.0;
            let t = n / m;
            // The second term is below 1e-15 outside [−87, 20]: x is clamped there so that it
            // cannot overflow.
            let slope = t + x.clamp(-87.0, 20.0) * (4.0 * e * (e + 1.0) / (m * m));
            *d = slope;
            *c = x * t - x * slope;
        }
    }
}

kernel! {
    /// Σ x², in sixteen running float64 sums (so that it vectorises).
    fn sum_of_squares_values(xs: &[f32]) -> f64 {
        let mut sums = [0f64; 16];
        let chunks = xs.chunks_exact(16);
        let rest: f64 = chunks.remainder().iter().map(|&x| x as f64 * x as f64).sum();
        for chunk in chunks {
            for (sum, &x) in sums.iter_mut().zip(chunk) {
                *sum += x as f64 * x as f64;
            }
        }
        sums.iter().sum::<f64>() + rest
    }
}

kernel! {
    /// [`adam_step`] of one part.
    fn adam_step_part(grads: &[f32], first: &mut [f32], second: &mut [f32], deltas: &mut [f32], k: AdamStep) {
        for (((&g, m), v), delta) in grads.iter().zip(first.iter_mut()).zip(second.iter_mut()).zip(deltas.iter_mut()) {
            let g = g * k.scale;
            *m = k.beta1 * *m + (1.0 - k.beta1) * g;
            *v = k.beta2 * *v + (1.0 - k.beta2) * g * g;
            *delta = k.lr * (*m / k.correction1) / ((*v / k.correction2).sqrt() + k.epsilon);
        }
    }
}

/// Elements [`relu`] handles, each with its own loop.
pub trait Relu: Sized {
    fn relu_part(xs: &mut [Self]);
}

impl Relu for f32 {
    fn relu_part(xs: &mut [f32]) {
        relu_f32(xs)
    }
}

impl Relu for bf16 {
    fn relu_part(xs: &mut [bf16]) {
        relu_bf16(bytemuck::cast_slice_mut(xs))
    }
}

kernel! {
    /// max(x, 0) in place (bfloat16 bits); NaN stays.
    fn relu_bf16(xs: &mut [u16]) {
        for x in xs.iter_mut() {
            // Sign bit set and not a NaN (magnitude bits at most infinity's): a negative or −0.
            let negative = (*x & 0x8000) != 0 && (*x & 0x7FFF) <= 0x7F80;
            *x = if negative { 0 } else { *x };
        }
    }
}

kernel! {
    /// max(x, 0) in place; NaN stays.
    fn relu_f32(xs: &mut [f32]) {
        for x in xs.iter_mut() {
            *x = if *x <= 0.0 { 0.0 } else { *x };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs() -> Vec<f32> {
        let mut xs: Vec<f32> = (0..4099).map(|i| (i as f32 - 2049.0) * 0.013).collect();
        xs.extend([0.0, -0.0, 1e-8, -1e-8, 30.0, -30.0, 100.0, -100.0, f32::NAN]);
        xs
    }

    /// mish in float64 from its definition.
    fn mish_reference(x: f32) -> f64 {
        let x = x as f64;
        x * x.exp().ln_1p().tanh()
    }

    #[test]
    fn mish_matches_its_definition_on_both_paths() {
        let xs = inputs();
        let mut fast = vec![0f32; xs.len()];
        mish(&xs, &mut fast);
        let mut portable = vec![0f32; xs.len()];
        mish_values::portable(&xs, &mut portable);
        for ((&x, &a), &b) in xs.iter().zip(&fast).zip(&portable) {
            if x.is_nan() {
                assert!(a.is_nan() && b.is_nan());
                continue;
            }
            let want = mish_reference(x);
            let tolerance = 4.0 * f32::EPSILON as f64 * want.abs().max(1e-30) + 1e-37;
            assert!((a as f64 - want).abs() <= tolerance, "mish({x}) = {a}, want {want}");
            assert!((b as f64 - want).abs() <= tolerance, "portable mish({x}) = {b}");
        }
    }

    #[test]
    fn the_slope_form_gives_mish_and_its_derivative_on_both_paths() {
        let xs: Vec<f32> = inputs().into_iter().filter(|x| x.is_finite()).collect();
        let (mut c, mut d) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
        mish_with_slope(&xs, &mut c, &mut d);
        let (mut pc, mut pd) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
        mish_slope_values::portable(&xs, &mut pc, &mut pd);
        for (i, &x) in xs.iter().enumerate() {
            let h = 1e-3f64;
            let slope = (mish_reference((x as f64 + h) as f32)
                - mish_reference((x as f64 - h) as f32))
                / (2.0 * h);
            for (c, d) in [(c[i], d[i]), (pc[i], pd[i])] {
                let value = c as f64 + x as f64 * d as f64;
                assert!((value - mish_reference(x)).abs() <= 1e-5 * (1.0 + x.abs() as f64));
                assert!((d as f64 - slope).abs() <= 1e-3, "mish'({x}) = {d}, want {slope}");
            }
        }
    }

    #[test]
    fn bf16_mish_rounds_the_float32_result_once_on_both_paths() {
        let xs: Vec<bf16> = inputs().into_iter().map(bf16::from_f32).collect();
        let mut fast = vec![bf16::ZERO; xs.len()];
        mish(&xs, &mut fast);
        let mut portable = vec![bf16::ZERO; xs.len()];
        mish_values::portable(&xs, &mut portable);
        for ((&x, &a), &b) in xs.iter().zip(&fast).zip(&portable) {
            let mut want = [0f32];
            mish_values::portable(&[x.to_f32()], &mut want);
            let want = bf16::from_f32(want[0]);
            assert!(a.to_bits() == want.to_bits() || (a.is_nan() && want.is_nan()), "{x}");
            assert!(b.to_bits() == want.to_bits() || (b.is_nan() && want.is_nan()), "{x}");
        }
    }

    #[test]
    fn relu_zeroes_negatives_and_keeps_nan_on_both_paths() {
        let xs = inputs();
        let mut fast = xs.clone();
        relu(&mut fast);
        let mut portable = xs.clone();
        relu_f32::portable(&mut portable);
        for ((&x, &a), &b) in xs.iter().zip(&fast).zip(&portable) {
            if x.is_nan() {
                assert!(a.is_nan() && b.is_nan());
            } else {
                let want: f32 = if x <= 0.0 { 0.0 } else { x };
                assert_eq!(a.to_bits(), want.to_bits(), "relu({x})");
                assert_eq!(a.to_bits(), b.to_bits());
            }
        }
        let mut halves: Vec<bf16> = xs.iter().map(|&x| bf16::from_f32(x)).collect();
        relu(&mut halves);
        for (&x, &h) in xs.iter().zip(&halves) {
            let want = bf16::from_f32(if x.is_nan() || x > 0.0 { x } else { 0.0 });
            assert!(h.to_bits() == want.to_bits() || (h.is_nan() && x.is_nan()), "relu({x})");
        }
    }

    #[test]
    fn sums_and_adam_steps_agree_between_paths() {
        let grads: Vec<f32> =
            (0..40_000).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let want: f64 = grads.iter().map(|&g| g as f64 * g as f64).sum();
        assert!((sum_of_squares(&grads) - want).abs() <= 1e-9 * want);
        assert!((sum_of_squares_values::portable(&grads) - want).abs() <= 1e-9 * want);
        let k = AdamStep {
            scale: 0.5,
            beta1: 0.9,
            beta2: 0.999,
            correction1: 0.1,
            correction2: 0.001,
            lr: 3e-4,
            epsilon: 1e-8,
        };
        let n = grads.len();
        let (mut m, mut v, mut d) = (vec![0.01f32; n], vec![0.02f32; n], vec![0f32; n]);
        adam_step(&grads, &mut m, &mut v, &mut d, k);
        let (mut pm, mut pv, mut pd) = (vec![0.01f32; n], vec![0.02f32; n], vec![0f32; n]);
        adam_step_part::portable(&grads, &mut pm, &mut pv, &mut pd, k);
        for i in 0..n {
            let g = grads[i] * k.scale;
            let mi = k.beta1 * 0.01 + (1.0 - k.beta1) * g;
            let vi = k.beta2 * 0.02 + (1.0 - k.beta2) * g * g;
            let di = k.lr * (mi / k.correction1) / ((vi / k.correction2).sqrt() + k.epsilon);
            for (a, b) in
                [(m[i], mi), (v[i], vi), (d[i], di), (pm[i], mi), (pv[i], vi), (pd[i], di)]
            {
                assert!((a - b).abs() <= 1e-5 * b.abs().max(1e-6), "{a} against {b}");
            }
        }
    }

    #[test]
    #[should_panic(expected = "adam_step: slices of unequal length")]
    fn unequal_slices_are_refused_by_name() {
        let mut m = vec![0f32; 3];
        let (mut v, mut d) = (vec![0f32; 3], vec![0f32; 2]);
        adam_step(
            &[0.0; 3],
            &mut m,
            &mut v,
            &mut d,
            AdamStep {
                scale: 1.0,
                beta1: 0.9,
                beta2: 0.999,
                correction1: 1.0,
                correction2: 1.0,
                lr: 1.0,
                epsilon: 1e-8,
            },
        );
    }
}
