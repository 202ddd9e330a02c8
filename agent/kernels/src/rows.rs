//! One pass for a layer's elementwise tail: `act(LayerNorm(x + bias) · gain + shift)` (or
//! `act(x + bias)` without the norm) over the rows of a matmul's product, in float32 or bfloat16
//! (computed in float32 and rounded once). libtorch runs the bias, the norm, its affine and the
//! activation as four or five passes, and its bfloat16 tanh and ELU are slow; here each row is
//! read once and written once.
//!
//! Rows belong to groups of equal size (the heads of an ensemble: `[heads, B, W]` with bias, gain
//! and shift `[heads, 1, W]`; one group for a plain MLP's `[B, W]` and `[W]`).

use crate::parallel::{parallel_parts, Shared, PARALLEL_MIN};
use crate::path::kernel;
use crate::{bf16, exp_clamped, Activation, Element};

/// LayerNorm's ε (libtorch's default, as the networks use).
const EPS: f32 = 1e-5;

/// A layer's tail: its parameters as float32, one row of `width` per group of `rows_per_group`
/// rows.
#[derive(Clone, Debug)]
pub struct Tail {
    pub width: usize,
    pub rows_per_group: usize,
    pub bias: Vec<f32>,
    /// LayerNorm's gain and shift, if the layer has one.
    pub norm: Option<(Vec<f32>, Vec<f32>)>,
    pub activation: Option<Activation>,
}

impl Tail {
    /// Panics unless the parameters fit `rows` rows of `self.width`.
    fn check(&self, rows: usize) {
        let groups = self.bias.len() / self.width.max(1);
        let fits = self.width > 0
            && self.bias.len() == groups * self.width
            && self
                .norm
                .as_ref()
                .is_none_or(|(g, s)| g.len() == self.bias.len() && s.len() == self.bias.len())
            && rows == groups * self.rows_per_group
            && (rows == 0 || self.rows_per_group > 0);
        assert!(
            fits,
            "row tails: {rows} rows do not fit {} parameters of width {} in groups of {}",
            self.bias.len(),
            self.width,
            self.rows_per_group
        );
    }
}

/// The tail of each row of `xs` into `ys` (float32), in parts of whole rows on libtorch's
/// threads when the work is large.
///
/// # Panics
/// If `xs` and `ys` differ in length or `tail`'s parameters do not fit their rows.
pub fn row_tails_f32(xs: &[f32], ys: &mut [f32], tail: &Tail) {
    run_parts(xs, ys, tail, tail_f32)
}

/// [`row_tails_f32`] in bfloat16.
pub fn row_tails_bf16(xs: &[bf16], ys: &mut [bf16], tail: &Tail) {
    run_parts(xs, ys, tail, tail_bf16)
}

fn run_parts<E: Lanes>(
    xs: &[E],
    ys: &mut [E],
    tail: &Tail,
    kernel: fn(&[E], &mut [E], &Tail, usize),
) {
    assert_eq!(xs.len(), ys.len(), "row tails: input and output of unequal length");
    let width = tail.width.max(1);
    assert!(
        xs.len().is_multiple_of(width),
        "row tails: {} values are not rows of {width}",
        xs.len()
    );
    let rows = xs.len() / width;
    tail.check(rows);
    let ys = Shared::new(ys);
    parallel_parts(rows, 1, xs.len() >= PARALLEL_MIN, &|part| {
        let elements = part.start * width..part.end * width;
        // SAFETY: the parts' row ranges are disjoint.
        kernel(&xs[elements.clone()], unsafe { ys.part(elements) }, tail, part.start)
    });
}

/// An element the tails load and store, with its view for the intrinsics.
trait Lanes: Element {
    #[cfg(target_arch = "x86_64")]
    fn avx512_in(xs: &[Self]) -> avx512::In<'_>;
    #[cfg(target_arch = "x86_64")]
    fn avx512_out(ys: &mut [Self]) -> avx512::Out<'_>;
}

impl Lanes for f32 {
    #[cfg(target_arch = "x86_64")]
    fn avx512_in(xs: &[Self]) -> avx512::In<'_> {
        avx512::In::F32(xs)
    }
    #[cfg(target_arch = "x86_64")]
    fn avx512_out(ys: &mut [Self]) -> avx512::Out<'_> {
        avx512::Out::F32(ys)
    }
}

impl Lanes for bf16 {
    #[cfg(target_arch = "x86_64")]
    fn avx512_in(xs: &[Self]) -> avx512::In<'_> {
        avx512::In::Bf16(bytemuck::cast_slice(xs))
    }
    #[cfg(target_arch = "x86_64")]
    fn avx512_out(ys: &mut [Self]) -> avx512::Out<'_> {
        avx512::Out::Bf16(bytemuck::cast_slice_mut(ys))
    }
}

kernel! {
    /// The tail of rows `first_row..` (bfloat16 in and out).
    fn tail_bf16(xs: &[bf16], ys: &mut [bf16], tail: &Tail, first_row: usize) {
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
fn run_tail<E: Lanes>(xs: &[E], ys: &mut [E], tail: &Tail, first_row: usize) {
    let width = tail.width;
    let mut buffer = vec![0f32; width];
    for (index, (x, y)) in xs.chunks_exact(width).zip(ys.chunks_exact_mut(width)).enumerate() {
        let group = (first_row + index) / tail.rows_per_group;
        let span = group * width..(group + 1) * width;
        let norm = tail.norm.as_ref().map(|(g, s)| (&g[span.clone()], &s[span.clone()]));
        row_tail(x, &tail.bias[span], norm, tail.activation, &mut buffer, Sink::Row(y));
    }
}

/// Where [`row_tail`] puts a row's results.
enum Sink<'a, E> {
    Row(&'a mut [E]),
    /// Only the dot product of the row with these weights (returned).
    Dot(&'a [f32]),
}

/// One row's tail (`act(LayerNorm(x + bias) · gain + shift)`) into `sink`, through `buffer`
/// (the row's width): with [`avx512`]'s intrinsics where the path and the width allow, else the
/// portable loops. Returns the dot product for [`Sink::Dot`], else 0.
#[inline(always)]
fn row_tail<E: Lanes>(
    x: &[E],
    bias: &[f32],
    norm: Option<(&[f32], &[f32])>,
    activation: Option<Activation>,
    buffer: &mut [f32],
    sink: Sink<E>,
) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if buffer.len().is_multiple_of(16) && crate::path::tail_intrinsics() {
        let out = match sink {
            Sink::Row(y) => E::avx512_out(y),
            Sink::Dot(w) => avx512::Out::Dot(w),
        };
        // SAFETY: the path has the CPU's AVX-512F and AVX512-BF16 (`tail_intrinsics`).
        return unsafe { avx512::row(E::avx512_in(x), bias, norm, activation, buffer, out) };
    }
    tail_row(x, bias, norm, activation, buffer);
    match sink {
        Sink::Row(y) => {
            for (y, &v) in y.iter_mut().zip(buffer.iter()) {
                *y = E::store(v);
            }
            0.0
        }
        Sink::Dot(weights) => lane_sum_of_products(buffer, weights),
    }
}

/// One row's tail into `row` (float32): `act(LayerNorm(x + bias) · gain + shift)`.
#[inline(always)]
fn tail_row<E: Element>(
    x: &[E],
    bias: &[f32],
    norm: Option<(&[f32], &[f32])>,
    activation: Option<Activation>,
    row: &mut [f32],
) {
    for ((v, &x), &b) in row.iter_mut().zip(x).zip(bias) {
        *v = x.load() + b;
    }
    if let Some((gain, shift)) = norm {
        normalise(row, gain, shift);
    }
    match activation {
        None => {}
        Some(Activation::Mish) => row.iter_mut().for_each(|v| *v = mish(*v)),
        Some(Activation::Tanh) => row.iter_mut().for_each(|v| *v = tanh(*v)),
        Some(Activation::Sigmoid) => row.iter_mut().for_each(|v| *v = sigmoid(*v)),
        Some(Activation::Elu) => row.iter_mut().for_each(|v| *v = elu(*v)),
    }
}

/// The tail of one segment of a [`segment_tails_f32`] product, as float32 parameters.
#[derive(Clone, Debug)]
pub struct Segment {
    pub bias: Vec<f32>,
    pub norm: Option<(Vec<f32>, Vec<f32>)>,
    pub activation: Option<Activation>,
    /// A last layer of width 1 (weights, bias) after the tail: the segment then gives one number
    /// a row (its dot product) instead of the row.
    pub head: Option<(Vec<f32>, f32)>,
}

/// Where a segmented product's elements are: segment `s`, row `n`, column `i` at
/// `s · segment_stride + n · row_stride + i`.
#[derive(Clone, Copy, Debug)]
pub struct SegmentLayout {
    pub rows: usize,
    pub width: usize,
    pub segment_stride: usize,
    pub row_stride: usize,
}

impl SegmentLayout {
    /// The number of the product's elements the layout reaches with `segments` segments.
    pub fn reach(&self, segments: usize) -> usize {
        if self.rows == 0 || segments == 0 {
            return 0;
        }
        (segments - 1) * self.segment_stride + (self.rows - 1) * self.row_stride + self.width
    }

    /// The lengths of the outputs of `segments`: the rows of those without a head, stacked
    /// (`[segments without a head, rows, width]`), and the heads' values (`[segments with a
    /// head, rows]`).
    pub fn output_lengths(&self, segments: &[Segment]) -> (usize, usize) {
        let with_heads = segments.iter().filter(|s| s.head.is_some()).count();
        let with_rows = segments.len() - with_heads;
        (with_rows * self.rows * self.width, with_heads * self.rows)
    }
}

/// The tails of several layers whose products share one slice (`xs`, laid out as `layout`
/// says), each with its own parameters: in one pass over the rows. Segments without a head write
/// their rows, stacked in their order, into `rows_out`; segments with a head write their values
/// into `heads_out` (lengths: [`SegmentLayout::output_lengths`]).
///
/// # Panics
/// If `xs` is shorter than the layout reaches, the outputs are not as long as they must be, or
/// a segment's parameters are not `layout.width` wide.
pub fn segment_tails_f32(
    xs: &[f32],
    layout: SegmentLayout,
    segments: &[Segment],
    rows_out: &mut [f32],
    heads_out: &mut [f32],
) {
    run_segment_parts(xs, layout, segments, rows_out, heads_out, segments_f32)
}

/// [`segment_tails_f32`] of a bfloat16 product (rows out in bfloat16, heads in float32).
pub fn segment_tails_bf16(
    xs: &[bf16],
    layout: SegmentLayout,
    segments: &[Segment],
    rows_out: &mut [bf16],
    heads_out: &mut [f32],
) {
    run_segment_parts(xs, layout, segments, rows_out, heads_out, segments_bf16)
}

/// What the parts of one segmented pass share.
pub(crate) struct SegmentJob<'a> {
    layout: SegmentLayout,
    segments: &'a [Segment],
}

/// The parts' kernel of a segmented pass over products and rows of `E`.
type SegmentKernel<E> = fn(&[E], &Shared<E>, &Shared<f32>, &SegmentJob, std::ops::Range<usize>);

fn run_segment_parts<E: Lanes>(
    xs: &[E],
    layout: SegmentLayout,
    segments: &[Segment],
    rows_out: &mut [E],
    heads_out: &mut [f32],
    kernel: SegmentKernel<E>,
) {
    let SegmentLayout { rows, width, .. } = layout;
    assert!(
        xs.len() >= layout.reach(segments.len()),
        "segment tails: layout {layout:?} beyond the product's {} values",
        xs.len()
    );
    assert!(
        segments.iter().all(|s| {
            let sized = |v: &Vec<f32>| v.len() == width;
            sized(&s.bias)
                && s.norm.as_ref().is_none_or(|(g, h)| sized(g) && sized(h))
                && s.head.as_ref().is_none_or(|(w, _)| sized(w))
        }),
        "segment tails: parameters of width {width}"
    );
    assert_eq!(
        (rows_out.len(), heads_out.len()),
        layout.output_lengths(segments),
        "segment tails: output lengths"
    );
    let job = SegmentJob { layout, segments };
    let (ys, heads) = (Shared::new(rows_out), Shared::new(heads_out));
    let parallel = rows * width * segments.len() >= PARALLEL_MIN;
    parallel_parts(rows, 1, parallel, &|part| kernel(xs, &ys, &heads, &job, part));
}

kernel! {
    /// The segmented tails of rows `part` (bfloat16 product and rows).
    fn segments_bf16(xs: &[bf16], ys: &Shared<bf16>, heads: &Shared<f32>, job: &SegmentJob, part: std::ops::Range<usize>) {
        run_segments(xs, ys, heads, job, part)
    }
}

kernel! {
    /// The segmented tails of rows `part` (float32 product and rows).
    fn segments_f32(xs: &[f32], ys: &Shared<f32>, heads: &Shared<f32>, job: &SegmentJob, part: std::ops::Range<usize>) {
        run_segments(xs, ys, heads, job, part)
    }
}

#[inline(always)]
fn run_segments<E: Lanes>(
    xs: &[E],
    ys: &Shared<E>,
    heads: &Shared<f32>,
    job: &SegmentJob,
    part: std::ops::Range<usize>,
) {
    let SegmentLayout { rows, width, segment_stride, row_stride } = job.layout;
    let mut buffer = vec![0f32; width];
    let (mut with_rows, mut with_heads) = (0, 0);
    for (s, segment) in job.segments.iter().enumerate() {
        let norm = segment.norm.as_ref().map(|(g, h)| (&g[..], &h[..]));
        for n in part.clone() {
            let start = s * segment_stride + n * row_stride;
            let x = &xs[start..start + width];
            let (bias, activation) = (&segment.bias, segment.activation);
            match &segment.head {
                Some((weights, head_bias)) => {
                    let index = with_heads * rows + n;
                    // SAFETY: each part writes its own rows' elements only.
                    let out = unsafe { heads.part(index..index + 1) };
                    let dot = row_tail(x, bias, norm, activation, &mut buffer, Sink::Dot(weights));
                    out[0] = dot + head_bias;
                }
                None => {
                    let start = (with_rows * rows + n) * width;
                    // SAFETY: as above.
                    let y = unsafe { ys.part(start..start + width) };
                    row_tail(x, bias, norm, activation, &mut buffer, Sink::Row(y));
                }
            }
        }
        match segment.head {
            Some(_) => with_heads += 1,
            None => with_rows += 1,
        }
    }
}

/// Σ a·b over two rows, in 16 lanes (see [`lane_sum`]).
#[inline(always)]
fn lane_sum_of_products(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let (mut xs, mut ys) = (a.chunks_exact(16), b.chunks_exact(16));
    for (x, y) in (&mut xs).zip(&mut ys) {
        for ((lane, &x), &y) in lanes.iter_mut().zip(x).zip(y) {
            *lane += x * y;
        }
    }
    let rest: f32 = xs.remainder().iter().zip(ys.remainder()).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + rest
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

/// The row tails written with AVX-512 intrinsics (and AVX512-BF16's rounding conversion): a
/// reciprocal estimate refined by one Newton step instead of each division (about one float32
/// ulp; the division is most of the portable loop's time), `scalef` for 2ᵏ, and bfloat16 stores
/// in one instruction. The same functions as the portable code above, to float32 rounding.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{EPS, SMALL};
    use crate::Activation;
    use std::arch::x86_64::*;

    /// Where a row's results go.
    pub(super) enum Out<'a> {
        Bf16(&'a mut [u16]),
        F32(&'a mut [f32]),
        /// Only the dot product of the row with these weights (returned).
        Dot(&'a [f32]),
    }

    impl Out<'_> {
        /// The row's width, for the outputs that are rows.
        pub(super) fn len(&self) -> Option<usize> {
            match self {
                Out::Bf16(y) => Some(y.len()),
                Out::F32(y) => Some(y.len()),
                Out::Dot(w) => Some(w.len()),
            }
        }
    }

    /// A row's elements as loaded: bfloat16 bits or float32.
    pub(super) enum In<'a> {
        Bf16(&'a [u16]),
        F32(&'a [f32]),
    }

    impl In<'_> {
        pub(super) fn len(&self) -> usize {
            match self {
                In::Bf16(x) => x.len(),
                In::F32(x) => x.len(),
            }
        }
    }

    /// The tail of one row (see `tail_row`) into `out`, through `buffer` (the row's width);
    /// returns the dot product for [`Out::Dot`], else 0.
    ///
    /// Every slice must be the row's width, a multiple of 16 (checked: a row of another width
    /// panics). Callable only where the CPU has AVX-512F and AVX512-BF16.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) fn row(
        x: In,
        bias: &[f32],
        norm: Option<(&[f32], &[f32])>,
        activation: Option<Activation>,
        buffer: &mut [f32],
        out: Out,
    ) -> f32 {
        // Every choice is made here, outside the loops, so that each loop is straight-line
        // code (one copy of it per input, activation and output). Every load and store below
        // reads or writes 16 values at offset 16·i, i < width / 16, of a slice checked here to
        // be the row's width.
        let width = buffer.len();
        assert!(width.is_multiple_of(16), "AVX-512 row tails: width {width}");
        let widths = [bias.len(), x.len(), out.len().unwrap_or(width)];
        let norms = norm.map_or([width; 2], |(g, s)| [g.len(), s.len()]);
        assert!(
            widths.iter().chain(&norms).all(|&n| n == width),
            "AVX-512 row tails: slices {widths:?} {norms:?} for width {width}"
        );
        match x {
            In::Bf16(x) => with_activation(
                |i| {
                    let at = x.as_ptr().wrapping_add(16 * i) as *const __m256i;
                    // SAFETY: 16 values within the row (checked above).
                    let bits = unsafe { _mm256_loadu_si256(at) };
                    _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(bits)))
                },
                bias,
                norm,
                activation,
                buffer,
                out,
            ),
            In::F32(x) => with_activation(
                // SAFETY: 16 values within the row (checked above).
                |i| unsafe { _mm512_loadu_ps(x.as_ptr().wrapping_add(16 * i)) },
                bias,
                norm,
                activation,
                buffer,
                out,
            ),
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    fn with_activation(
        load: impl Fn(usize) -> __m512,
        bias: &[f32],
        norm: Option<(&[f32], &[f32])>,
        activation: Option<Activation>,
        buffer: &mut [f32],
        out: Out,
    ) -> f32 {
        match activation {
            None => with_output(load, |v| v, bias, norm, buffer, out),
            Some(Activation::Mish) => with_output(load, |v| mish(v), bias, norm, buffer, out),
            Some(Activation::Tanh) => with_output(load, |v| tanh(v), bias, norm, buffer, out),
            Some(Activation::Sigmoid) => with_output(load, |v| sigmoid(v), bias, norm, buffer, out),
            Some(Activation::Elu) => with_output(load, |v| elu(v), bias, norm, buffer, out),
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    fn with_output(
        load: impl Fn(usize) -> __m512,
        activate: impl Fn(__m512) -> __m512,
        bias: &[f32],
        norm: Option<(&[f32], &[f32])>,
        buffer: &mut [f32],
        out: Out,
    ) -> f32 {
        match out {
            Out::Bf16(y) => tail(load, activate, bias, norm, buffer, |i, v| {
                // SAFETY: __m256bh and __m256i are both 256 plain bits.
                let bits =
                    unsafe { std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(v)) };
                let at = y.as_mut_ptr().wrapping_add(16 * i) as *mut __m256i;
                // SAFETY: 16 values within the row (checked in `row`).
                unsafe { _mm256_storeu_si256(at, bits) }
            }),
            Out::F32(y) => tail(load, activate, bias, norm, buffer, |i, v| {
                // SAFETY: as above.
                unsafe { _mm512_storeu_ps(y.as_mut_ptr().wrapping_add(16 * i), v) }
            }),
            Out::Dot(w) => {
                let mut dot = _mm512_setzero_ps();
                tail(load, activate, bias, norm, buffer, |i, v| {
                    // SAFETY: as above.
                    let weights = unsafe { _mm512_loadu_ps(w.as_ptr().wrapping_add(16 * i)) };
                    dot = _mm512_fmadd_ps(v, weights, dot)
                });
                _mm512_reduce_add_ps(dot)
            }
        }
    }

    /// The passes over one row: bias (and the norm's sums), the norm's variance, then norm,
    /// activation and `emit` of each 16 results.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    fn tail(
        load: impl Fn(usize) -> __m512,
        activate: impl Fn(__m512) -> __m512,
        bias: &[f32],
        norm: Option<(&[f32], &[f32])>,
        buffer: &mut [f32],
        mut emit: impl FnMut(usize, __m512),
    ) -> f32 {
        let width = buffer.len();
        let chunks = width / 16;
        // SAFETY: 16 values within the row (checked in `row`).
        let at = |s: &[f32], i: usize| unsafe { _mm512_loadu_ps(s.as_ptr().wrapping_add(16 * i)) };
        match norm {
            None => {
                for i in 0..chunks {
                    emit(i, activate(_mm512_add_ps(load(i), at(bias, i))));
                }
            }
            Some((gain, shift)) => {
                let mut sum = _mm512_setzero_ps();
                for i in 0..chunks {
                    let v = _mm512_add_ps(load(i), at(bias, i));
                    // SAFETY: as above.
                    unsafe { _mm512_storeu_ps(buffer.as_mut_ptr().wrapping_add(16 * i), v) };
                    sum = _mm512_add_ps(sum, v);
                }
                let n = width as f32;
                let mean = _mm512_set1_ps(_mm512_reduce_add_ps(sum) / n);
                let mut squares = _mm512_setzero_ps();
                for i in 0..chunks {
                    let d = _mm512_sub_ps(at(buffer, i), mean);
                    squares = _mm512_fmadd_ps(d, d, squares);
                }
                let variance = _mm512_reduce_add_ps(squares) / n;
                let scale = _mm512_set1_ps(1.0 / (variance + EPS).sqrt());
                for i in 0..chunks {
                    let normalised = _mm512_mul_ps(_mm512_sub_ps(at(buffer, i), mean), scale);
                    emit(i, activate(_mm512_fmadd_ps(normalised, at(gain, i), at(shift, i))));
                }
            }
        }
        0.0
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }

    /// 1 / d for d ≥ 1: the 14-bit estimate and one Newton step.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn recip(d: __m512) -> __m512 {
        let r = _mm512_rcp14_ps(d);
        _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, splat(2.0)))
    }

    /// `exp_clamped`: eˣ for x in [−87, 20], 0 below, e²⁰ above (NaN stays NaN).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp(x: __m512) -> __m512 {
        let underflow = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, splat(-87.0));
        // The constant first: max and min then return x when it is NaN.
        let x = _mm512_min_ps(splat(20.0), _mm512_max_ps(splat(-87.0), x));
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, splat(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(k, splat(0.693_145_75), x);
        let r = _mm512_fnmadd_ps(k, splat(1.428_606_8e-6), r);
        let mut p = splat(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, splat(c));
        }
        _mm512_maskz_mov_ps(!underflow, _mm512_scalef_ps(p, k))
    }

    /// tanh(x) = 1 − 2 / (e²ˣ + 1); its Taylor series near 0.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn tanh(x: __m512) -> __m512 {
        let e = exp(_mm512_add_ps(x, x));
        let far = _mm512_fnmadd_ps(splat(2.0), recip(_mm512_add_ps(e, splat(1.0))), splat(1.0));
        let x2 = _mm512_mul_ps(x, x);
        let inner = _mm512_fmadd_ps(x2, splat(2.0 / 15.0), splat(-1.0 / 3.0));
        let near = _mm512_mul_ps(x, _mm512_fmadd_ps(x2, inner, splat(1.0)));
        let small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(_mm512_abs_ps(x), splat(SMALL));
        _mm512_mask_blend_ps(small, far, near)
    }

    /// 1 / (1 + e⁻ˣ).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn sigmoid(x: __m512) -> __m512 {
        recip(_mm512_add_ps(splat(1.0), exp(_mm512_sub_ps(_mm512_setzero_ps(), x))))
    }

    /// x for x > 0, eˣ − 1 otherwise (its Taylor series near 0).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn elu(x: __m512) -> __m512 {
        let mut p = splat(1.0 / 24.0);
        for c in [1.0 / 6.0, 0.5, 1.0] {
            p = _mm512_fmadd_ps(p, x, splat(c));
        }
        let near = _mm512_mul_ps(x, p);
        let far = _mm512_sub_ps(exp(x), splat(1.0));
        let close = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, splat(-SMALL));
        let negative = _mm512_mask_blend_ps(close, far, near);
        let positive = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, _mm512_setzero_ps());
        _mm512_mask_blend_ps(positive, negative, x)
    }

    /// x · n / (n + 2) with n = eˣ (eˣ + 2) (this form stays exact where n is 0).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn mish(x: __m512) -> __m512 {
        let e = exp(x);
        let n = _mm512_mul_ps(e, _mm512_add_ps(e, splat(2.0)));
        _mm512_mul_ps(x, _mm512_mul_ps(n, recip(_mm512_add_ps(n, splat(2.0)))))
    }
}
