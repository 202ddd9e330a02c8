//! One-pass CPU kernels for elementwise work that libtorch spreads over many passes: Mish with
//! its derivative, and the Adam step ([`adam_step`], [`sum_of_squares`] for the gradient norm).
//!
//! libtorch composes Mish of several elementwise kernels (or runs a slower fused one), each a full
//! pass over the activations, and its backward of as many again. Here one vectorised loop reads x
//! and writes, when gradients are needed, d = mish′(x) and c = mish(x) − x·d; the result is
//! `c + x·d` (one `addcmul`, whose value is mish(x) to float32 rounding and whose gradient is
//! exactly `d`), so the backward is one multiply. Without gradients the loop writes mish(x) alone.
//! Large loops are split over libtorch's own OpenMP threads ([`parallel_for`]): threads of our
//! own would compete with its workers, which spin between operations (measured slower on 2 cores).
//!
//! With n = eˣ(eˣ + 2): tanh(softplus(x)) = n / (n + 2), and
//! mish′(x) = tanh(softplus(x)) + 4·x·eˣ(eˣ + 1) / (n + 2)²; eˣ is clamped at e²⁰ (beyond which
//! mish(x) = x and mish′(x) = 1 in float32) and taken as 0 below e⁻⁸⁷, so that nothing overflows.

use std::ffi::{c_int, c_uint, c_void};
use std::ops::Range;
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
    if x.numel() == 0 {
        return Some(x.detach());
    }
    if track && x.kind() == Kind::BFloat16 {
        return None;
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
        let ys = Shared::new(ys);
        // SAFETY: the parts' ranges are disjoint.
        parallel_for(xs.len(), &|r| mish_bf16(&xs[r.clone()], unsafe { ys.part(r) }));
        return Some(y);
    }
    let xs = floats(&input).expect("a contiguous float32 CPU tensor");
    // SAFETY: `y` (and `slope` below) are freshly allocated here; nothing else sees them yet.
    let ys = unsafe { floats_mut(&y) }.expect("a contiguous float32 CPU tensor");
    if !track {
        let ys = Shared::new(ys);
        // SAFETY: the parts' ranges are disjoint.
        parallel_for(xs.len(), &|r| mish_values(&xs[r.clone()], unsafe { ys.part(r) }));
        return Some(y);
    }
    let slope = input.empty_like();
    // SAFETY: as above.
    let ds = unsafe { floats_mut(&slope) }.expect("a contiguous float32 CPU tensor");
    let (cs, ds) = (Shared::new(ys), Shared::new(ds));
    // SAFETY: the parts' ranges are disjoint.
    parallel_for(xs.len(), &|r| unsafe {
        mish_with_slope(&xs[r.clone()], cs.part(r.clone()), ds.part(r))
    });
    // `y` holds the offset c = mish(x) − x·d.
    Some(y.addcmul(&x, &slope))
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

/// Loops shorter than this run on the calling thread alone (libtorch's grain size).
pub(crate) const PARALLEL_MIN: usize = 32_768;

/// libtorch's OpenMP runtime (libgomp), looked up in the process: `None` if it has none.
struct OpenMp {
    parallel: unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, c_uint, c_uint),
    thread_num: unsafe extern "C" fn() -> c_int,
    num_threads: unsafe extern "C" fn() -> c_int,
}

fn openmp() -> Option<&'static OpenMp> {
    static RUNTIME: std::sync::OnceLock<Option<OpenMp>> = std::sync::OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            // SAFETY: dlsym only looks names up; each found symbol is libgomp's function of that
            // name, whose C signature the field's type states.
            unsafe {
                let find = |name: &std::ffi::CStr| libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr());
                let (parallel, thread_num, num_threads) = (
                    find(c"GOMP_parallel"),
                    find(c"omp_get_thread_num"),
                    find(c"omp_get_num_threads"),
                );
                (!parallel.is_null() && !thread_num.is_null() && !num_threads.is_null()).then(
                    || OpenMp {
                        parallel: std::mem::transmute::<
                            *mut c_void,
                            unsafe extern "C" fn(
                                extern "C" fn(*mut c_void),
                                *mut c_void,
                                c_uint,
                                c_uint,
                            ),
                        >(parallel),
                        thread_num: std::mem::transmute::<
                            *mut c_void,
                            unsafe extern "C" fn() -> c_int,
                        >(thread_num),
                        num_threads: std::mem::transmute::<
                            *mut c_void,
                            unsafe extern "C" fn() -> c_int,
                        >(num_threads),
                    },
                )
            }
        })
        .as_ref()
}

/// One parallel loop: its length and body, shared by the OpenMP threads.
struct Loop<'a> {
    len: usize,
    /// Parts start at multiples of this.
    align: usize,
    body: &'a (dyn Fn(Range<usize>) + Sync),
    openmp: &'static OpenMp,
}

/// Each OpenMP thread's part of a [`Loop`]: equal ranges, multiples of `align` items.
extern "C" fn run_part(data: *mut c_void) {
    // SAFETY: `data` is the `Loop` that `parallel_for` keeps alive until every thread returns.
    let job = unsafe { &*(data as *const Loop) };
    // SAFETY: called inside the parallel region, as OpenMP allows.
    let (thread, threads) = unsafe {
        ((job.openmp.thread_num)() as usize, ((job.openmp.num_threads)() as usize).max(1))
    };
    let part = job.len.div_ceil(threads).next_multiple_of(job.align);
    let start = (thread * part).min(job.len);
    let end = (start + part).min(job.len);
    if start < end {
        (job.body)(start..end);
    }
}

/// Runs `body` over `0..len` in disjoint parts, on libtorch's OpenMP threads (the calling thread
/// among them) when the loop is long, else on the calling thread.
fn parallel_for(len: usize, body: &(dyn Fn(Range<usize>) + Sync)) {
    parallel_parts(len, 16, len >= PARALLEL_MIN, body);
}

/// Runs `body` over `0..len` in disjoint parts starting at multiples of `align`, on libtorch's
/// OpenMP threads when `worth_it`, else on the calling thread.
pub(crate) fn parallel_parts(
    len: usize,
    align: usize,
    worth_it: bool,
    body: &(dyn Fn(Range<usize>) + Sync),
) {
    let threads = tch::get_num_threads().max(1) as c_uint;
    match openmp() {
        Some(openmp) if worth_it && threads > 1 => {
            let job = Loop { len, align, body, openmp };
            // SAFETY: GOMP_parallel runs run_part on `threads` threads and returns when all have
            // finished, so `job` outlives every use.
            unsafe { (openmp.parallel)(run_part, &job as *const Loop as *mut c_void, threads, 0) };
        }
        _ => body(0..len),
    }
}

/// A mutable slice that the parts of one parallel loop write disjoint ranges of.
pub(crate) struct Shared<T>(*mut T, usize);

// SAFETY: parts only touch disjoint ranges (the `part` contract).
unsafe impl<T: Send> Sync for Shared<T> {}

impl<T> Shared<T> {
    pub(crate) fn new(slice: &mut [T]) -> Self {
        Self(slice.as_mut_ptr(), slice.len())
    }

    /// # Safety
    /// Ranges used at the same time must be disjoint, and the slice `new` took must outlive them.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn part(&self, range: Range<usize>) -> &mut [T] {
        assert!(range.start <= range.end && range.end <= self.1, "part {range:?} of {}", self.1);
        // SAFETY: in bounds (checked), disjoint from other live parts (the caller's contract).
        unsafe { std::slice::from_raw_parts_mut(self.0.add(range.start), range.len()) }
    }
}

/// The `len` elements of type `T` at a CPU tensor's data pointer (empty when `len` is 0, where
/// libtorch's pointer may be null).
///
/// # Safety
/// `t` holds at least `len` dense elements of `T` from its data pointer, alive as long as the
/// slice.
pub(crate) unsafe fn elements<T>(t: &Tensor, len: usize) -> &[T] {
    match len {
        0 => &[],
        // SAFETY: the caller's contract.
        _ => unsafe { std::slice::from_raw_parts(t.data_ptr() as *const T, len) },
    }
}

/// [`elements`], writable.
///
/// # Safety
/// As for [`elements`]; besides, nothing else reads or writes those elements while the slice
/// lives.
#[allow(clippy::mut_from_ref)] // a Tensor is a shared handle: exclusivity is the caller's contract
pub(crate) unsafe fn elements_mut<T>(t: &Tensor, len: usize) -> &mut [T] {
    match len {
        0 => &mut [],
        // SAFETY: the caller's contract.
        _ => unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, len) },
    }
}

/// The elements of a contiguous float32 CPU tensor (`None` for any other).
pub(crate) fn floats(t: &Tensor) -> Option<&[f32]> {
    let plain = t.defined()
        && t.kind() == Kind::Float
        && t.device() == Device::Cpu
        && t.is_contiguous()
        && t.numel() > 0;
    // SAFETY: checked above: numel() contiguous float32 values in CPU memory, kept alive by `t`.
    plain.then(|| unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, t.numel()) })
}

/// The elements of a contiguous float32 CPU tensor, writable (`None` for any other).
///
/// # Safety
/// Nothing else may read or write the tensor's data while the slice lives.
#[allow(clippy::mut_from_ref)] // a Tensor is a shared handle: exclusivity is the caller's contract
pub(crate) unsafe fn floats_mut(t: &Tensor) -> Option<&mut [f32]> {
    // SAFETY: as in `floats`; the caller guarantees exclusive access.
    floats(t).map(|xs| unsafe { std::slice::from_raw_parts_mut(xs.as_ptr() as *mut f32, xs.len()) })
}

/// Defines `fn NAME(ARGS)` running the loop BODY, compiled for AVX-512 (and chosen at run time)
/// where the CPU has it, else for the baseline target: the loops are written so that they vectorise.
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub(crate) fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F.
                return unsafe { avx512($($arg),*) };
            }
            portable($($arg),*)
        }
    };
}
pub(crate) use kernel;

kernel! {
    /// mish(x) into `ys`.
    fn mish_values(xs: &[f32], ys: &mut [f32]) {
        for (y, &x) in ys.iter_mut().zip(xs) {
            let e = exp_clamped(x);
            let n = e * (e + 2.0);
            *y = x * (n / (n + 2.0));
        }
    }
}

kernel! {
    /// mish(x) − x·mish′(x) into `cs` and mish′(x) into `ds`.
    fn mish_with_slope(xs: &[f32], cs: &mut [f32], ds: &mut [f32]) {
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
    /// mish(x) into `ys`, both bfloat16 bits.
    fn mish_bf16(xs: &[u16], ys: &mut [u16]) {
        for (y, &x) in ys.iter_mut().zip(xs) {
            let x = from_bf16(x);
            let e = exp_clamped(x);
            let n = e * (e + 2.0);
            *y = to_bf16(x * (n / (n + 2.0)));
        }
    }
}

/// bfloat16 bits to float32 (exact).
#[inline(always)]
pub(crate) fn from_bf16(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// float32 to bfloat16 bits, rounding to nearest even (NaN stays NaN).
#[inline(always)]
pub(crate) fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = (bits.wrapping_add(0x7FFF + ((bits >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        0x7FC0
    } else {
        rounded
    }
}

/// The constants of one Adam step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AdamStep {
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

kernel! {
    /// Σ x², accumulated in float64 (sixteen running sums, so that it vectorises).
    fn sum_of_squares(xs: &[f32]) -> f64 {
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

/// One Adam step of the moments `first` and `second` from `grads` (clipped by `k.scale`); the
/// parameters' change goes to `deltas`, to be subtracted by the caller. All four are equally long.
pub(crate) fn adam_step(
    grads: &[f32],
    first: &mut [f32],
    second: &mut [f32],
    deltas: &mut [f32],
    k: AdamStep,
) {
    assert!(
        first.len() == grads.len() && second.len() == grads.len() && deltas.len() == grads.len(),
        "adam_step: slices of unequal length"
    );
    let (first, second, deltas) = (Shared::new(first), Shared::new(second), Shared::new(deltas));
    // SAFETY: the parts' ranges are disjoint.
    parallel_for(grads.len(), &|r| unsafe {
        adam_step_part(
            &grads[r.clone()],
            first.part(r.clone()),
            second.part(r.clone()),
            deltas.part(r),
            k,
        )
    });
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

/// ReLU in place of a CPU float32 or bfloat16 tensor whose elements are dense in memory (any
/// order of strides: the encoder's channels-last activations), without gradients: one pass,
/// where libtorch's bfloat16 ReLU converts every element to float32 and back. Returns whether it
/// did; otherwise the caller uses libtorch's. NaN stays NaN; −0 and negatives become +0. Unlike
/// libtorch's in-place ops it does not count as a modification for autograd: `x` must be the
/// caller's own fresh result, saved by nothing for a backward.
pub fn relu_in_place(x: &Tensor) -> bool {
    let handled = x.device() == Device::Cpu
        && matches!(x.kind(), Kind::Float | Kind::BFloat16)
        && !x.alias().requires_grad()
        && dense(x);
    if !handled {
        return false;
    }
    let n = x.numel();
    // SAFETY (both): x is a dense CPU tensor of n elements of its kind from its data pointer
    // (checked); the caller hands it over for writing, and no gradient records it. The parts'
    // ranges are disjoint.
    if x.kind() == Kind::BFloat16 {
        let xs = Shared::new(unsafe { elements_mut::<u16>(x, n) });
        parallel_for(n, &|r| relu_bf16(unsafe { xs.part(r) }));
    } else {
        let xs = Shared::new(unsafe { elements_mut::<f32>(x, n) });
        parallel_for(n, &|r| relu_f32(unsafe { xs.part(r) }));
    }
    true
}

/// Whether `t`'s elements fill `numel()` consecutive places from its data pointer (in some order
/// of its dimensions).
fn dense(t: &Tensor) -> bool {
    let (sizes, strides) = (t.size(), t.stride());
    let mut dims: Vec<(i64, i64)> =
        sizes.into_iter().zip(strides).filter(|&(size, _)| size != 1).collect();
    dims.sort_by_key(|&(_, stride)| stride);
    let mut expected = 1;
    for (size, stride) in dims {
        if stride != expected {
            return false;
        }
        expected *= size;
    }
    t.numel() > 0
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

/// uint8 pixels [N, C, H, W] (CPU) as `kind` (float32 or bfloat16) scaled to [0, 1), laid out
/// channels-last (NCHW shape, NHWC strides), in one pass: what `pixels.permute(NHWC)
/// .contiguous()`, `.to_kind(kind)` and `/ 255` give in three. Each of the 256 byte values maps
/// through a table that libtorch's own cast and division computed, so the values are libtorch's
/// bit for bit. `None` for other inputs (the caller composes libtorch's ops).
pub fn scaled_pixels_channels_last(pixels: &Tensor, kind: Kind) -> Option<Tensor> {
    let handled = pixels.device() == Device::Cpu
        && pixels.kind() == Kind::Uint8
        && pixels.dim() == 4
        && matches!(kind, Kind::Float | Kind::BFloat16)
        && pixels.numel() > 0;
    if !handled {
        return None;
    }
    let table = Tensor::arange(256, (Kind::Uint8, Device::Cpu)).to_kind(kind) / 255.0;
    let size = pixels.size();
    let [n, c, h, w] = [size[0], size[1], size[2], size[3]];
    let output = Tensor::empty([n, h, w, c], (kind, Device::Cpu)).permute([0, 3, 1, 2]);
    let input = pixels.contiguous();
    let total = input.numel();
    // SAFETY: `input` is a contiguous uint8 CPU tensor of `total` bytes, alive here.
    let bytes = unsafe { elements::<u8>(&input, total) };
    let shape = [c as usize, h as usize, w as usize];
    match kind {
        Kind::BFloat16 => {
            let table: Vec<u16> = Vec::<f32>::try_from(table.to_kind(Kind::Float))
                .expect("256 values")
                .into_iter()
                .map(to_bf16)
                .collect();
            // SAFETY: `output` was just allocated dense with `total` bfloat16 elements.
            to_channels_last(bytes, unsafe { elements_mut::<u16>(&output, total) }, &table, shape);
        }
        _ => {
            let table = Vec::<f32>::try_from(table).expect("256 values");
            // SAFETY: as above, float32.
            to_channels_last(bytes, unsafe { elements_mut::<f32>(&output, total) }, &table, shape);
        }
    }
    Some(output)
}

/// `out` (images of H·W·C, channels last) = `table[bytes]` (images of C·H·W), per image in
/// parallel on libtorch's threads.
fn to_channels_last<T: Copy + Send + Sync>(
    bytes: &[u8],
    out: &mut [T],
    table: &[T],
    [c, h, w]: [usize; 3],
) {
    let image = c * h * w;
    let out = Shared::new(out);
    parallel_parts(bytes.len() / image, 1, bytes.len() >= PARALLEL_MIN, &|images| {
        for i in images {
            // SAFETY: each part writes its own images.
            let target = unsafe { out.part(i * image..(i + 1) * image) };
            let source = &bytes[i * image..(i + 1) * image];
            for (pixel, values) in target.chunks_exact_mut(c).enumerate() {
                for (channel, value) in values.iter_mut().enumerate() {
                    *value = table[source[channel * h * w + pixel] as usize];
                }
            }
        }
    });
}
