//! fowm-kernels: the agent's one-pass CPU kernels, on slices, behind a safe API. Each kernel is
//! a plain loop written to vectorise, compiled twice (AVX-512, chosen at run time where the CPU
//! has it, and the baseline target); the layer tails also have hand-written AVX-512 intrinsics.
//! Long loops run on libtorch's OpenMP threads when the process has loaded libtorch (looked up,
//! not linked: this crate builds without it), else on the calling thread.
//!
//! - [`path`]: which code runs, and `FOWM_KERNELS=portable` to force the portable loops;
//! - [`elementwise`]: Mish (with its slope), ReLU, Σx², the Adam step;
//! - [`rows`]: a layer's tail (bias, LayerNorm, activation) over the rows of a product;
//! - [`images`]: uint8 pixels to scaled channels-last values, and random-shift crops.
//!
//! The unsafe code is in `parallel` (the OpenMP call and the disjoint parts of one output) and
//! in the intrinsics of [`rows`]; every public function is safe, checks its slices' lengths, and
//! panics (on the calling thread, also when a part on another thread panicked) when they do not
//! match.

pub mod elementwise;
pub mod images;
mod parallel;
pub mod path;
pub mod rows;

pub use half::bf16;

/// An activation a layer's tail applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Mish,
    Tanh,
    Elu,
    Sigmoid,
}

/// An element the kernels read and write: float32, or bfloat16 (computed in float32, rounded to
/// nearest even once).
pub trait Element: Copy + Send + Sync + private::Sealed {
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

impl Element for bf16 {
    #[inline(always)]
    fn load(self) -> f32 {
        self.to_f32()
    }
    #[inline(always)]
    fn store(x: f32) -> Self {
        bf16::from_f32(x)
    }
}

mod private {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for super::bf16 {}
}

/// eˣ for x in [−87, 20], 0 below, e²⁰ above; about 1 ulp: 2ᵏ · e^r with k = round(x / ln 2) and a
/// degree-6 polynomial for e^r, |r| ≤ ln 2 / 2. Branch-free, so loops over it vectorise.
#[inline(always)]
pub(crate) fn exp_clamped(x: f32) -> f32 {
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
    if underflow {
        0.0
    } else {
        e
    }
}
