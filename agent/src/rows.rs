//! One pass for a layer's elementwise tail: `act(LayerNorm(x + bias) · gain + shift)` (or
//! `act(x + bias)` without the norm) over the rows of a matmul's product, on the CPU, in float32
//! or bfloat16 (computed in float32 and rounded once). libtorch runs the bias, the norm, its affine
//! and the activation as four or five passes, and its bfloat16 tanh and ELU are slow; here each row
//! is read once and written once. Forward only: products that need gradients take libtorch's ops.
//!
//! Rows belong to groups of equal size (the heads of an ensemble: `[heads, B, W]` with bias, gain
//! and shift `[heads, 1, W]`; one group for a plain MLP's `[B, W]` and `[W]`).

use crate::fused::{exp_clamped, from_bf16, kernel, parallel_parts, to_bf16, Shared, PARALLEL_MIN};
use crate::nets::Activation;
use tch::{Device, Kind, Tensor};

/// LayerNorm's ε (libtorch's default, as the networks use).
const EPS: f32 = 1e-5;

/// A layer's tail: its parameters as float32, one row of `width` per group.
pub(crate) struct Tail {
    width: usize,
    rows_per_group: usize,
    bias: Vec<f32>,
    norm: Option<(Vec<f32>, Vec<f32>)>,
    activation: Option<Activation>,
}

/// `act(LayerNorm(product + bias) · gain + shift)` (no norm when `norm` is `None`, no activation
/// when `activation` is), row by row over the last axis, in `product`'s precision; `None` where
/// this does not apply (not a CPU float32 or bfloat16 tensor, gradients needed, or parameters
/// that do not divide the rows into groups): callers then compose libtorch's ops.
pub fn bias_norm_act(
    product: &Tensor,
    bias: &Tensor,
    norm: Option<(&Tensor, &Tensor)>,
    activation: Option<Activation>,
) -> Option<Tensor> {
    let kind = product.kind();
    if !handles(product) || product.requires_grad() || product.dim() < 1 {
        return None;
    }
    let width = *product.size().last()? as usize;
    let rows = product.numel() / width.max(1);
    let groups = bias.numel() / width.max(1);
    let consistent = width > 0
        && groups > 0
        && bias.numel() == groups * width
        && rows.is_multiple_of(groups)
        && norm.is_none_or(|(g, s)| g.numel() == bias.numel() && s.numel() == bias.numel());
    if !consistent {
        return None;
    }
    let floats = |t: &Tensor| -> Vec<f32> {
        Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).contiguous().view([-1]))
            .expect("float32 parameters")
    };
    let tail = Tail {
        width,
        rows_per_group: rows / groups,
        bias: floats(bias),
        norm: norm.map(|(gain, shift)| (floats(gain), floats(shift))),
        activation,
    };
    let input = product.contiguous();
    let output = input.empty_like();
    match kind {
        Kind::BFloat16 => run_parts::<u16>(&input, &output, &tail, tail_bf16),
        _ => run_parts::<f32>(&input, &output, &tail, tail_f32),
    }
    Some(output)
}

/// Runs `kernel` over the rows of `input` into `output` (contiguous CPU tensors of `E`, the
/// same shape), in parts of whole rows on libtorch's threads when the work is large.
fn run_parts<E: Element + Send + Sync>(
    input: &Tensor,
    output: &Tensor,
    tail: &Tail,
    kernel: fn(&[E], &mut [E], &Tail, usize),
) {
    let (n, width) = (input.numel(), tail.width);
    // SAFETY: `input` and the freshly allocated `output` are distinct contiguous CPU tensors of
    // n elements of E, alive for this call.
    let xs = unsafe { std::slice::from_raw_parts(input.data_ptr() as *const E, n) };
    let ys = Shared::new(unsafe { std::slice::from_raw_parts_mut(output.data_ptr() as *mut E, n) });
    parallel_parts(n / width, 1, n >= PARALLEL_MIN, &|rows| {
        let elements = rows.start * width..rows.end * width;
        // SAFETY: the parts' row ranges are disjoint.
        kernel(&xs[elements.clone()], unsafe { ys.part(elements) }, tail, rows.start)
    });
}

/// Whether [`bias_norm_act`] runs on tensors like `t`: float32 or bfloat16 on the CPU.
pub(crate) fn handles(t: &Tensor) -> bool {
    t.device() == Device::Cpu && matches!(t.kind(), Kind::Float | Kind::BFloat16)
}

/// A stored element: float32, or bfloat16 bits.
trait Element: Copy {
    fn load(self) -> f32;
    fn store(x: f32) -> Self;
}

impl Element for f32 {
    #[inline(always)]
    fn load(self) -> f32 {
        self
    }
    #[inline(always)]
    fn store(x: f32) -> Self {
        x
    }
}

impl Element for u16 {
    #[inline(always)]
    fn load(self) -> f32 {
        from_bf16(self)
    }
    #[inline(always)]
    fn store(x: f32) -> Self {
        to_bf16(x)
    }
}

kernel! {
    /// The tail of rows `first_row..` (bfloat16 in and out).
    fn tail_bf16(xs: &[u16], ys: &mut [u16], tail: &Tail, first_row: usize) {
        run_tail(xs, ys, tail, first_row)
    }
}

kernel! {
    /// The tail of rows `first_row..` (float32 in and out).
    fn tail_f32(xs: &[f32], ys: &mut [f32], tail: &Tail, first_row: usize) {
        run_tail(xs, ys, tail, first_row)
    }
}

#[inline(always)]
fn run_tail<E: Element>(xs: &[E], ys: &mut [E], tail: &Tail, first_row: usize) {
    let width = tail.width;
    let mut row = vec![0f32; width];
    for (index, (x, y)) in xs.chunks_exact(width).zip(ys.chunks_exact_mut(width)).enumerate() {
        let group = (first_row + index) / tail.rows_per_group;
        let span = group * width..(group + 1) * width;
        for ((v, &x), &b) in row.iter_mut().zip(x).zip(&tail.bias[span.clone()]) {
            *v = x.load() + b;
        }
        if let Some((gain, shift)) = &tail.norm {
            normalise(&mut row, &gain[span.clone()], &shift[span]);
        }
        match tail.activation {
            None => {}
            Some(Activation::Mish) => row.iter_mut().for_each(|v| *v = mish(*v)),
            Some(Activation::Tanh) => row.iter_mut().for_each(|v| *v = tanh(*v)),
            Some(Activation::Sigmoid) => row.iter_mut().for_each(|v| *v = sigmoid(*v)),
            Some(Activation::Elu) => row.iter_mut().for_each(|v| *v = elu(*v)),
        }
        for (y, &v) in y.iter_mut().zip(&row) {
            *y = E::store(v);
        }
    }
}

/// LayerNorm of one row (biased variance, ε = 1e-5) with its gain and shift, in place.
#[inline(always)]
fn normalise(row: &mut [f32], gain: &[f32], shift: &[f32]) {
    let n = row.len() as f32;
    let mean = lane_sum(row, |v| v) / n;
    let variance = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
    let scale = 1.0 / (variance + EPS).sqrt();
    for ((v, &g), &s) in row.iter_mut().zip(gain).zip(shift) {
        *v = (*v - mean) * scale * g + s;
    }
}

/// Σ f(v) over the row, in 16 lanes (so that the loop vectorises), then across the lanes.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = row.chunks_exact(16);
    for chunk in &mut chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f(v);
        }
    }
    let rest: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    lanes.iter().sum::<f32>() + rest
}

/// Below this |x|, tanh and eˣ − 1 use their Taylor series (the exp forms lose digits there).
const SMALL: f32 = 0.0625;

/// tanh(x) = 1 − 2 / (e²ˣ + 1); x − x³/3 + 2x⁵/15 near 0.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let far = 1.0 - 2.0 / (exp_clamped(2.0 * x) + 1.0);
    let x2 = x * x;
    let near = x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0)));
    if x.abs() < SMALL {
        near
    } else {
        far
    }
}

/// 1 / (1 + e⁻ˣ).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_clamped(-x))
}

/// x for x > 0, eˣ − 1 otherwise (x + x²/2 + x³/6 + x⁴/24 near 0).
#[inline(always)]
fn elu(x: f32) -> f32 {
    let near = x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0))));
    let negative = if x > -SMALL { near } else { exp_clamped(x) - 1.0 };
    if x > 0.0 {
        x
    } else {
        negative
    }
}

/// x · tanh(softplus(x)) = x − 2x / (n + 2) with n = eˣ (eˣ + 2).
#[inline(always)]
fn mish(x: f32) -> f32 {
    let e = exp_clamped(x);
    let n = e * (e + 2.0);
    x - 2.0 * x / (n + 2.0)
}
