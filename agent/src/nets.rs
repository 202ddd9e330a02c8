//! Network building blocks: layer-normalised Mish MLPs, a batched ensemble of such MLPs (one
//! batched matmul per layer for all heads), and the convolutional image encoder. Weights are
//! orthogonally initialised; a last layer may start at zero.

use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

/// Mish, x · tanh(softplus(x)). On the CPU it is the one-pass kernel of [`crate::fused`];
/// elsewhere it is composed of elementwise ops (libtorch's own fused kernel is slower). The
/// exponent is clamped at 20, beyond which tanh(softplus(x)) is 1 in float32, so that large inputs
/// give no infinities (and no NaN gradients). In bfloat16 it uses the identity
/// tanh(ln(1 + e^x)) = n / (n + 2) with n = e^x (e^x + 2): one exp instead of three
/// transcendentals, the same function.
pub fn mish(x: &Tensor) -> Tensor {
    if let Some(y) = crate::fused::mish(x) {
        return y;
    }
    let e = x.clamp_max(20.0).exp();
    if x.kind() == Kind::BFloat16 {
        let n = &e * (&e + 2.0);
        return x - x * 2.0 / (n + 2.0);
    }
    x * e.log1p().tanh()
}

/// bfloat16, the precision of autocast matmuls.
const BF16: Kind = Kind::BFloat16;

/// `x · w` of bfloat16 copies of `x` and `w`, accumulated in float32 (AMX), as float32. Gradients
/// reach float32 inputs through the casts.
fn autocast_matmul(x: &Tensor, w: &Tensor) -> Tensor {
    x.to_kind(BF16).matmul(&w.to_kind(BF16)).to_kind(Kind::Float)
}

/// `x · Wᵀ + b`; with `autocast`, the product in bfloat16 ([`autocast_matmul`]) of float32 `W`,
/// then the float32 bias.
fn linear_forward(linear: &nn::Linear, x: &Tensor, autocast: bool) -> Tensor {
    if !(autocast && linear.ws.kind() == Kind::Float) {
        return linear.forward(x);
    }
    let product = autocast_matmul(x, &linear.ws.tr());
    match &linear.bs {
        Some(bias) => product + bias,
        None => product,
    }
}

/// Linear → LayerNorm → Mish for every hidden layer, then a linear output layer.
#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<(nn::Linear, nn::LayerNorm)>,
    out: nn::Linear,
    /// Matmuls in bfloat16 from float32 weights (see [`linear_forward`]).
    pub autocast: bool,
}

fn linear(p: nn::Path, input: i64, output: i64, zero: bool) -> nn::Linear {
    let ws_init = if zero { Init::Const(0.0) } else { Init::Orthogonal { gain: 1.0 } };
    nn::linear(
        p,
        input,
        output,
        nn::LinearConfig { ws_init, bs_init: Some(Init::Const(0.0)), bias: true },
    )
}

impl Mlp {
    /// An MLP `input → hidden[0] → … → output`; `zero_last` zero-initialises the output layer.
    pub fn new(p: &nn::Path, input: i64, hidden: &[i64], output: i64, zero_last: bool) -> Self {
        let mut layers = Vec::new();
        let mut width = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push((
                linear(p / format!("fc{i}"), width, h, false),
                nn::layer_norm(p / format!("ln{i}"), vec![h], Default::default()),
            ));
            width = h;
        }
        Self { hidden: layers, out: linear(p / "out", width, output, zero_last), autocast: false }
    }
}

impl Module for Mlp {
    /// Runs in the weights' precision (inputs are cast to it).
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = x.to_kind(self.out.ws.kind());
        let hidden = self
            .hidden
            .iter()
            .fold(x, |x, (fc, ln)| mish(&ln.forward(&linear_forward(fc, &x, self.autocast))));
        linear_forward(&self.out, &hidden, self.autocast)
    }
}

/// `heads` MLPs of one shape evaluated together: each layer is one batched matmul over the heads.
pub struct Ensemble {
    layers: Vec<EnsembleLayer>,
    /// Matmuls in bfloat16 from float32 weights (see [`linear_forward`]).
    pub autocast: bool,
}

struct EnsembleLayer {
    weight: Tensor,
    bias: Tensor,
    /// LayerNorm gain and shift per head (hidden layers only).
    norm: Option<(Tensor, Tensor)>,
}

impl Ensemble {
    pub fn new(
        p: &nn::Path,
        heads: i64,
        input: i64,
        hidden: &[i64],
        output: i64,
        zero_last: bool,
    ) -> Self {
        let widths: Vec<i64> =
            std::iter::once(input).chain(hidden.iter().copied()).chain([output]).collect();
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let last = i == widths.len() - 2;
                let init = if last && zero_last {
                    Tensor::zeros([heads, w[0], w[1]], (Kind::Float, p.device()))
                } else {
                    let per_head: Vec<Tensor> = (0..heads)
                        .map(|_| {
                            nn::init(Init::Orthogonal { gain: 1.0 }, &[w[1], w[0]], p.device()).tr()
                        })
                        .collect();
                    Tensor::stack(&per_head, 0)
                };
                let p = p / format!("layer{i}");
                EnsembleLayer {
                    weight: p.var_copy("weight", &init),
                    bias: p.zeros("bias", &[heads, 1, w[1]]),
                    norm: (!last).then(|| {
                        (
                            p.ones("norm_gain", &[heads, 1, w[1]]),
                            p.zeros("norm_shift", &[heads, 1, w[1]]),
                        )
                    }),
                }
            })
            .collect();
        Self { layers, autocast: false }
    }

    /// All heads on `x` ([B, input], shared by the heads, or [heads, B, input]): [heads, B, output].
    /// Runs in the weights' precision (inputs are cast to it).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_heads(x, None)
    }

    /// The heads `heads` (indices, in that order; all when `None`) on `x` ([B, input], or
    /// [heads, B, input]): [heads, B, output]. Only the chosen heads are computed.
    pub fn forward_heads(&self, x: &Tensor, heads: Option<&[i64]>) -> Tensor {
        let x = x.to_kind(self.layers[0].weight.kind());
        let mut x = if x.dim() == 2 { x.unsqueeze(0) } else { x };
        let autocast = self.autocast && self.layers[0].weight.kind() == Kind::Float;
        let index = heads.map(|h| Tensor::from_slice(h).to_device(x.device()));
        let pick = |t: &Tensor| match &index {
            Some(index) => t.index_select(0, index),
            None => t.shallow_clone(),
        };
        for layer in &self.layers {
            let weight = pick(&layer.weight);
            let product = if autocast { autocast_matmul(&x, &weight) } else { x.matmul(&weight) };
            x = product + pick(&layer.bias);
            if let Some((gain, shift)) = &layer.norm {
                let width = x.size()[2];
                let normalised = x.layer_norm([width], None::<Tensor>, None::<Tensor>, 1e-5, false);
                x = mish(&pick(shift).addcmul(&normalised, &pick(gain)));
            }
        }
        x
    }
}

/// The stride of every encoder convolution (no padding, no dilation, no groups).
const CONV_STRIDE: i64 = 2;

/// TD-MPC's image encoder: four stride-2 convolutions with ReLU, flattened, then a linear layer.
/// Pixels (uint8) are scaled to [−0.5, 0.5].
#[derive(Debug)]
pub struct ConvEncoder {
    convs: Vec<nn::Conv2D>,
    out: nn::Linear,
    /// Convolutions and the output matmul in bfloat16 from float32 weights.
    pub autocast: bool,
}

impl ConvEncoder {
    pub fn new(
        p: &nn::Path,
        channels_in: i64,
        image_size: i64,
        channels: i64,
        output: i64,
    ) -> anyhow::Result<Self> {
        let spec = [(channels_in, 7), (channels, 5), (channels, 3), (channels, 3)];
        let convs = spec
            .iter()
            .enumerate()
            .map(|(i, &(c_in, k))| {
                let config = nn::ConvConfig {
                    stride: CONV_STRIDE,
                    bs_init: Init::Const(0.0),
                    ..Default::default()
                };
                let mut conv = nn::conv2d(p / format!("conv{i}"), c_in, channels, k, config);
                // Orthogonal with ReLU gain, drawn on the flattened kernel (tch's own orthogonal
                // init returns the flattened matrix, not the kernel's shape).
                let orthogonal = nn::init(
                    Init::Orthogonal { gain: 2f64.sqrt() },
                    &[channels, c_in * k * k],
                    p.device(),
                );
                tch::no_grad(|| conv.ws.copy_(&orthogonal.reshape([channels, c_in, k, k])));
                conv
            })
            .collect();
        let side =
            spec.iter().fold(image_size, |s, &(_, k)| if s >= k { (s - k) / 2 + 1 } else { 0 });
        anyhow::ensure!(
            side >= 1,
            "images of {image_size} px are too small for the image encoder (at least 37 px)"
        );
        Ok(Self {
            convs,
            out: linear(p / "out", channels * side * side, output, false),
            autocast: false,
        })
    }
}

impl Module for ConvEncoder {
    fn forward(&self, pixels: &Tensor) -> Tensor {
        // Channels-last (NHWC strides, NCHW shape): oneDNN's convolutions then skip their layout
        // reorders, about 1.5× faster forward + backward here, with the same results. Elementwise
        // ops keep the layout, so it is set once, on the uint8 pixels.
        let pixels = pixels.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
        let autocast = self.autocast && self.out.ws.kind() == Kind::Float;
        let kind = if autocast { BF16 } else { self.out.ws.kind() };
        let x = pixels.to_kind(kind) / 255.0 - 0.5;
        let x = self.convs.iter().fold(x, |x, conv| {
            let ws = conv.ws.to_kind(kind);
            let bs = conv.bs.as_ref().map(|b| b.to_kind(kind));
            x.conv2d(&ws, bs.as_ref(), [CONV_STRIDE; 2], [0, 0], [1, 1], 1).relu()
        });
        let x = x.flatten(1, -1);
        linear_forward(&self.out, &if autocast { x.to_kind(Kind::Float) } else { x }, autocast)
    }
}
