//! Mish for CPU tensors in one pass over memory, with its derivative in the same pass.
//!
//! libtorch composes Mish of several elementwise kernels (or runs a slower fused one), each a full
//! pass over the activations, and its backward of as many again. Here one vectorised loop reads x
//! and writes, when gradients are needed, d = mish′(x) and c = mish(x) − x·d; the result is
//! `c + x·d` (one `addcmul`, whose value is mish(x) to float32 rounding and whose gradient is
//! exactly `d`), so the backward is one multiply. Without gradients the loop writes mish(x) alone.
//! The loop runs on the calling thread: a second thread would compete with libtorch's OpenMP
//! workers, which spin between operations (measured slower on 2 cores).
//!
//! With n = eˣ(eˣ + 2): tanh(softplus(x)) = n / (n + 2), and
//! mish′(x) = tanh(softplus(x)) + 4·x·eˣ(eˣ + 1) / (n + 2)²; eˣ is clamped at e²⁰ (beyond which
//! mish(x) = x and mish′(x) = 1 in float32) and taken as 0 below e⁻⁸⁷, so that nothing overflows.

use tch::{Device, Kind, Tensor};

/// Mish of `x` (see the module's doc), or `None` for tensors this does not handle (other devices
/// and dtypes, bfloat16 that needs gradients): those take libtorch's ops. Float32 gets gradients
/// when `x` requires them and gradients are enabled; bfloat16 (the planner's copy of the model)
/// is converted to float32 and back within the pass.
pub fn mish(x: &Tensor) -> Option<Tensor> {
    if x.device() != Device::Cpu || !matches!(x.kind(), Kind::Float | Kind::BFloat16) {
        return None;
    }
    let x = x.contiguous();
    // A view requires gradients exactly when x does and gradient mode is on.
    let track = x.view([-1]).requires_grad();
    if x.numel() == 0 || (track && x.kind() == Kind::BFloat16) {
        return (x.numel() == 0).then(|| x.detach());
    }
    let input = x.detach();
    let y = input.empty_like();
    if x.kind() == Kind::BFloat16 {
        // SAFETY: `input` and the freshly allocated `y` are distinct contiguous bfloat16 CPU
        // tensors of numel() elements (u16 bit patterns), alive for this function.
        let (xs, ys) = unsafe {
            (
                std::slice::from_raw_parts(input.data_ptr() as *const u16, input.numel()),
                std::slice::from_raw_parts_mut(y.data_ptr() as *mut u16, input.numel()),
            )
        };
        mish_bf16(xs, ys);
        return Some(y);
    }
    // SAFETY: `input` is a contiguous float32 CPU tensor of numel() elements, alive for this
    // function; `y` (and `slope` below) are freshly allocated alike, distinct from it.
    let xs = unsafe { std::slice::from_raw_parts(input.data_ptr() as *const f32, input.numel()) };
    let ys = unsafe { std::slice::from_raw_parts_mut(y.data_ptr() as *mut f32, xs.len()) };
    if !track {
        mish_values(xs, ys);
        return Some(y);
    }
    let slope = input.empty_like();
    // SAFETY: as above.
    let ds = unsafe { std::slice::from_raw_parts_mut(slope.data_ptr() as *mut f32, xs.len()) };
    mish_with_slope(xs, ys, ds);
    // `y` holds the offset c = mish(x) − x·d.
    Some(y.addcmul(&x, &slope))
}

/// eˣ for x in [−87, 20], 0 below, e²⁰ above; about 1 ulp: 2ᵏ · e^r with k = round(x / ln 2) and a
/// degree-6 polynomial for e^r, |r| ≤ ln 2 / 2. Branch-free, so loops over it vectorise.
#[inline(always)]
fn exp_clamped(x: f32) -> f32 {
    let underflow = x < -87.0;
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5·2²³ rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 20.0);
    let k = (x * LOG2E + ROUND) - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    // 2ᵏ from k's float bits (a float→int cast would not vectorise): 2²³ + 127 + k lies in
    // [2²³, 2²⁴), where the float's low mantissa bits are the integer 127 + k.
    let biased = (k + (8_388_608.0 + 127.0)).to_bits() - 0x4B00_0000;
    let e = p * f32::from_bits(biased << 23);
    if underflow { 0.0 } else { e }
}

#[inline(always)]
fn mish_values_portable(xs: &[f32], ys: &mut [f32]) {
    for (y, &x) in ys.iter_mut().zip(xs) {
        let e = exp_clamped(x);
        let n = e * (e + 2.0);
        *y = x * (n / (n + 2.0));
    }
}

#[inline(always)]
fn mish_with_slope_portable(xs: &[f32], cs: &mut [f32], ds: &mut [f32]) {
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

/// bfloat16 bits to float32 (exact).
#[inline(always)]
fn from_bf16(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// float32 to bfloat16 bits, rounding to nearest even (NaN stays NaN).
#[inline(always)]
fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = (bits.wrapping_add(0x7FFF + ((bits >> 16) & 1)) >> 16) as u16;
    if x.is_nan() { 0x7FC0 } else { rounded }
}

#[inline(always)]
fn mish_bf16_portable(xs: &[u16], ys: &mut [u16]) {
    for (y, &x) in ys.iter_mut().zip(xs) {
        let x = from_bf16(x);
        let e = exp_clamped(x);
        let n = e * (e + 2.0);
        *y = to_bf16(x * (n / (n + 2.0)));
    }
}

/// mish(x) into `ys`, both bfloat16 bits.
fn mish_bf16(xs: &[u16], ys: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { mish_bf16_avx512(xs, ys) };
    }
    mish_bf16_portable(xs, ys)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mish_bf16_avx512(xs: &[u16], ys: &mut [u16]) {
    mish_bf16_portable(xs, ys)
}

/// mish(x) into `ys`.
fn mish_values(xs: &[f32], ys: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { mish_values_avx512(xs, ys) };
    }
    mish_values_portable(xs, ys)
}

/// mish(x) − x·mish′(x) into `c` and mish′(x) into `d`.
fn mish_with_slope(xs: &[f32], cs: &mut [f32], ds: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { mish_with_slope_avx512(xs, cs, ds) };
    }
    mish_with_slope_portable(xs, cs, ds)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mish_values_avx512(xs: &[f32], ys: &mut [f32]) {
    mish_values_portable(xs, ys)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mish_with_slope_avx512(xs: &[f32], cs: &mut [f32], ds: &mut [f32]) {
    mish_with_slope_portable(xs, cs, ds)
}
