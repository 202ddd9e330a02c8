//! The tensor side of fowm-kernels' one-pass CPU kernels: each function here checks that a
//! tensor is one the kernels handle (CPU, float32 or bfloat16, dense, gradients as required),
//! hands its elements to the kernel as slices, and otherwise returns `None` (or the tensor back)
//! so that the caller composes libtorch's ops. The one place where tensors become slices.
//!
//! - [`mish`]: Mish with, when gradients are needed, its slope for the backward: the result is
//!   `c + x·d` (one `addcmul`, whose value is mish(x) to float32 rounding and whose gradient is
//!   exactly d = mish′(x)), so the backward is one multiply;
//! - [`relu_owned`]: ReLU in place of a tensor the caller hands over;
//! - [`bias_norm_act`], [`segment_tails`]: a layer's bias, LayerNorm and activation over the rows
//!   of a matmul's product;
//! - [`scaled_pixels_channels_last`], [`shift_bytes`]: the encoder's input, the replay's crops;
//! - [`floats`], [`floats_mut`]: a float32 tensor's elements (the Adam step).

use fowm_kernels::rows::{Segment, SegmentLayout, Tail};
use fowm_kernels::{bf16, Activation};
use tch::{Device, Kind, Tensor};

/// Mish of `x`, or `None` for tensors the kernel does not handle (other devices and dtypes,
/// bfloat16 that needs gradients): those take libtorch's ops. Float32 gets gradients when `x`
/// requires them and gradients are enabled; bfloat16 (the planner's copy of the model) is
/// computed in float32 and rounded once.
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
    let n = input.numel();
    if x.kind() == Kind::BFloat16 {
        // SAFETY: `input` is a contiguous bfloat16 CPU tensor of n elements, alive here; `y` is
        // freshly allocated like it, so nothing else sees its data.
        let (xs, ys) = unsafe { (elements::<bf16>(&input, n), elements_mut::<bf16>(&y, n)) };
        fowm_kernels::elementwise::mish(xs, ys);
        return Some(y);
    }
    // SAFETY: as above, float32.
    let (xs, ys) = unsafe { (elements::<f32>(&input, n), elements_mut::<f32>(&y, n)) };
    if !track {
        fowm_kernels::elementwise::mish(xs, ys);
        return Some(y);
    }
    let slope = input.empty_like();
    // SAFETY: `slope` is freshly allocated too.
    let ds = unsafe { elements_mut::<f32>(&slope, n) };
    fowm_kernels::elementwise::mish_with_slope(xs, ys, ds);
    // `y` holds the offset c = mish(x) − x·d.
    Some(y.addcmul(&x, &slope))
}

/// ReLU in place of `x`, a CPU float32 or bfloat16 tensor whose elements are dense in memory
/// (any order of strides: the encoder's channels-last activations), without gradients: one pass,
/// where libtorch's bfloat16 ReLU converts every element to float32 and back. NaN stays NaN; −0
/// and negatives become +0. Unlike libtorch's in-place ops it does not count as a modification
/// for autograd, so it takes the tensor by value: the caller's own fresh result, which nothing
/// saved for a backward. `Err(x)` gives back a tensor it does not handle.
pub fn relu_owned(x: Tensor) -> Result<Tensor, Tensor> {
    let handled = x.device() == Device::Cpu
        && matches!(x.kind(), Kind::Float | Kind::BFloat16)
        && !x.alias().requires_grad()
        && dense(&x);
    if !handled {
        return Err(x);
    }
    let n = x.numel();
    match x.kind() {
        Kind::BFloat16 => {
            // SAFETY: x is a dense CPU tensor of n elements of its kind from its data pointer
            // (checked); the caller handed it over, and no gradient records it.
            fowm_kernels::elementwise::relu(unsafe { elements_mut::<bf16>(&x, n) })
        }
        // SAFETY: as above.
        _ => fowm_kernels::elementwise::relu(unsafe { elements_mut::<f32>(&x, n) }),
    }
    Ok(x)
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
    let tail = Tail {
        width,
        rows_per_group: rows / groups,
        bias: parameter_floats(bias),
        norm: norm.map(|(gain, shift)| (parameter_floats(gain), parameter_floats(shift))),
        activation,
    };
    let input = product.contiguous();
    let output = input.empty_like();
    let n = input.numel();
    match input.kind() {
        Kind::BFloat16 => {
            // SAFETY: `input` and the freshly allocated `output` are distinct contiguous CPU
            // tensors of n elements of their kind, alive for this call.
            let (xs, ys) = unsafe { (elements::<bf16>(&input, n), elements_mut(&output, n)) };
            fowm_kernels::rows::row_tails_bf16(xs, ys, &tail)
        }
        _ => {
            // SAFETY: as above.
            let (xs, ys) = unsafe { (elements::<f32>(&input, n), elements_mut(&output, n)) };
            fowm_kernels::rows::row_tails_f32(xs, ys, &tail)
        }
    }
    Some(output)
}

/// A parameter tensor's values as float32, flattened.
pub fn parameter_floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).contiguous().view([-1]))
        .expect("float parameters")
}

/// Whether the row kernels run on tensors like `t`: float32 or bfloat16 on the CPU.
pub fn handles(t: &Tensor) -> bool {
    t.device() == Device::Cpu && matches!(t.kind(), Kind::Float | Kind::BFloat16)
}

/// The tails of several layers whose products share one tensor (`product`, CPU, float32 or
/// bfloat16, contiguous, laid out as `layout` says), each with its own parameters
/// (`segments`): in one pass over the rows. Segments without a head give their rows, stacked in
/// their order, as `[segments without a head, rows, width]` in `product`'s precision (`None`
/// if every segment has a head); segments with a head give `[segments with a head, rows]` float32.
pub fn segment_tails(
    product: &Tensor,
    layout: SegmentLayout,
    segments: &[Segment],
) -> (Option<Tensor>, Tensor) {
    assert!(handles(product) && product.is_contiguous(), "segment_tails: a contiguous CPU tensor");
    let reach = layout.reach(segments.len());
    assert!(reach <= product.numel(), "segment_tails: layout {layout:?} beyond the product");
    let with_heads = segments.iter().filter(|s| s.head.is_some()).count();
    let with_rows = segments.len() - with_heads;
    let (rows, width) = (layout.rows as i64, layout.width as i64);
    let row_out = (with_rows > 0)
        .then(|| Tensor::empty([with_rows as i64, rows, width], (product.kind(), Device::Cpu)));
    let heads_out = Tensor::empty([with_heads as i64, rows], (Kind::Float, Device::Cpu));
    let (row_len, head_len) = layout.output_lengths(segments);
    // The outputs are freshly allocated contiguous CPU tensors of these lengths, seen by nothing
    // else; the product holds at least `reach` elements of its kind (checked).
    // SAFETY: as just said.
    let heads = unsafe { elements_mut::<f32>(&heads_out, head_len) };
    match product.kind() {
        Kind::BFloat16 => {
            // SAFETY: as just said.
            let xs = unsafe { elements::<bf16>(product, reach) };
            // SAFETY: as just said.
            let ys = row_out.as_ref().map_or(&mut [][..], |t| unsafe { elements_mut(t, row_len) });
            fowm_kernels::rows::segment_tails_bf16(xs, layout, segments, ys, heads)
        }
        _ => {
            // SAFETY: as just said.
            let xs = unsafe { elements::<f32>(product, reach) };
            // SAFETY: as just said.
            let ys = row_out.as_ref().map_or(&mut [][..], |t| unsafe { elements_mut(t, row_len) });
            fowm_kernels::rows::segment_tails_f32(xs, layout, segments, ys, heads)
        }
    }
    (row_out, heads_out)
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
    let table = Vec::<f32>::try_from(table.to_kind(Kind::Float)).expect("256 values");
    let table: [f32; 256] = table.try_into().expect("256 values");
    let size = pixels.size();
    let [n, c, h, w] = [size[0], size[1], size[2], size[3]];
    let output = Tensor::empty([n, h, w, c], (kind, Device::Cpu)).permute([0, 3, 1, 2]);
    let input = pixels.contiguous();
    let total = input.numel();
    let shape = [c as usize, h as usize, w as usize];
    // SAFETY: `input` is a contiguous uint8 CPU tensor of `total` bytes, alive here.
    let bytes = unsafe { elements::<u8>(&input, total) };
    match kind {
        Kind::BFloat16 => {
            // Exact: the table's values are bfloat16 values.
            let table = table.map(bf16::from_f32);
            // SAFETY: `output` was just allocated dense with `total` bfloat16 elements.
            let out = unsafe { elements_mut::<bf16>(&output, total) };
            fowm_kernels::images::channels_last(bytes, out, &table, shape);
        }
        _ => {
            // SAFETY: as above, float32.
            let out = unsafe { elements_mut::<f32>(&output, total) };
            fowm_kernels::images::channels_last(bytes, out, &table, shape);
        }
    }
    Some(output)
}

/// uint8 CPU images [N, C, H, W] shifted by `shifts` (one per image; see
/// `fowm_kernels::images::shift_images`) in one pass over the bytes.
pub fn shift_bytes(images: &Tensor, shifts: &[(i64, i64)]) -> Tensor {
    assert!(
        images.kind() == Kind::Uint8 && images.device() == Device::Cpu && images.dim() == 4,
        "shift_bytes: uint8 CPU images [N, C, H, W]"
    );
    let size = images.size();
    let shape = [size[1] as usize, size[2] as usize, size[3] as usize];
    let images = images.contiguous();
    let output = images.empty_like();
    let n = images.numel();
    // SAFETY: both are contiguous uint8 CPU tensors of n bytes, alive for this function; the
    // output is freshly allocated, so nothing else reads or writes it.
    let (input, out) = unsafe { (elements::<u8>(&images, n), elements_mut::<u8>(&output, n)) };
    fowm_kernels::images::shift_images(input, out, shape, shifts);
    output
}

/// The elements of a contiguous float32 CPU tensor (`None` for any other).
pub fn floats(t: &Tensor) -> Option<&[f32]> {
    let plain = t.defined()
        && t.kind() == Kind::Float
        && t.device() == Device::Cpu
        && t.is_contiguous()
        && t.numel() > 0;
    // SAFETY: checked above: numel() contiguous float32 values in CPU memory, kept alive by `t`.
    plain.then(|| unsafe { elements::<f32>(t, t.numel()) })
}

/// The elements of a contiguous float32 CPU tensor, writable (`None` for any other).
///
/// # Safety
/// Nothing else may read or write the tensor's data while the slice lives.
#[allow(clippy::mut_from_ref)] // a Tensor is a shared handle: exclusivity is the caller's contract
pub unsafe fn floats_mut(t: &Tensor) -> Option<&mut [f32]> {
    // SAFETY: as in `floats`; the caller guarantees exclusive access.
    floats(t).map(|xs| unsafe { std::slice::from_raw_parts_mut(xs.as_ptr() as *mut f32, xs.len()) })
}

/// The `len` elements of type `T` at a CPU tensor's data pointer (empty when `len` is 0, where
/// libtorch's pointer may be null).
///
/// # Safety
/// `t` holds at least `len` dense elements of `T` from its data pointer, alive as long as the
/// slice.
unsafe fn elements<T>(t: &Tensor, len: usize) -> &[T] {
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
unsafe fn elements_mut<T>(t: &Tensor, len: usize) -> &mut [T] {
    match len {
        0 => &mut [],
        // SAFETY: the caller's contract.
        _ => unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, len) },
    }
}
