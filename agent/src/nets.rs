//! Network building blocks: MLPs described layer by layer (Linear, then optionally LayerNorm and an
//! activation), a batched ensemble of such MLPs (one batched matmul per layer for all heads), and
//! the convolutional image encoder. Weights are orthogonally initialised, biases zero; a last layer
//! may start at zero. The shapes of the authors' networks (helper.py) are [`mish_mlp`],
//! [`value_head`], [`state_encoder`] and [`ConvEncoder`].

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

/// An activation after a layer (fowm-kernels' enum, which the layer tails also take).
pub use fowm_kernels::Activation;

/// `activation` of `x` on a tensor (Mish through [`mish`]).
pub fn activate(activation: Activation, x: &Tensor) -> Tensor {
    match activation {
        Activation::Mish => mish(x),
        Activation::Tanh => x.tanh(),
        Activation::Elu => x.elu(),
        Activation::Sigmoid => x.sigmoid(),
    }
}

/// One layer: Linear to `width`, then LayerNorm if `norm`, then `activation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerSpec {
    pub width: i64,
    pub norm: bool,
    pub activation: Option<Activation>,
}

impl LayerSpec {
    pub const fn new(width: i64, norm: bool, activation: Option<Activation>) -> Self {
        Self { width, norm, activation }
    }
}

/// TD-MPC's MLP (helper.mlp): Linear → LayerNorm → Mish twice, then a linear output.
pub fn mish_mlp(hidden: i64, output: i64) -> Vec<LayerSpec> {
    let hidden_layer = LayerSpec::new(hidden, true, Some(Activation::Mish));
    vec![hidden_layer, hidden_layer, LayerSpec::new(output, false, None)]
}

/// The Q and V networks (helper.q, helper.v): Linear → LayerNorm → Tanh, Linear → ELU, Linear.
pub fn value_head(hidden: i64) -> Vec<LayerSpec> {
    vec![
        LayerSpec::new(hidden, true, Some(Activation::Tanh)),
        LayerSpec::new(hidden, false, Some(Activation::Elu)),
        LayerSpec::new(1, false, None),
    ]
}

/// The state encoder (helper.enc): Linear → ELU, Linear → LayerNorm → Sigmoid.
pub fn state_encoder(hidden: i64, latent: i64) -> Vec<LayerSpec> {
    vec![
        LayerSpec::new(hidden, false, Some(Activation::Elu)),
        LayerSpec::new(latent, true, Some(Activation::Sigmoid)),
    ]
}

/// A normalised latent (the end of the encoders and of the dynamics): LayerNorm → Sigmoid.
pub fn normalised(mut layers: Vec<LayerSpec>) -> Vec<LayerSpec> {
    let last = layers.last_mut().expect("a network has layers");
    (last.norm, last.activation) = (true, Some(Activation::Sigmoid));
    layers
}

/// An MLP of [`LayerSpec`]s.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<(nn::Linear, Option<nn::LayerNorm>, Option<Activation>)>,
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
    /// Layer i is `fc{i}` (and `ln{i}`); `zero_last` zero-initialises the last Linear.
    pub fn new(p: &nn::Path, input: i64, layers: &[LayerSpec], zero_last: bool) -> Self {
        let mut width = input;
        let layers = layers
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                let zero = zero_last && i + 1 == layers.len();
                let fc = linear(p / format!("fc{i}"), width, spec.width, zero);
                let norm = spec.norm.then(|| {
                    nn::layer_norm(p / format!("ln{i}"), vec![spec.width], Default::default())
                });
                width = spec.width;
                (fc, norm, spec.activation)
            })
            .collect();
        Self { layers, autocast: false }
    }
}

/// One layer's parameters, as views of the network's: `weight` [in, out], `bias` [out], the
/// LayerNorm's gain and shift [out].
pub(crate) struct LayerView {
    pub weight: Tensor,
    pub bias: Tensor,
    pub norm: Option<(Tensor, Tensor)>,
    pub activation: Option<Activation>,
}

impl Mlp {
    /// Its layers' parameters (`None` if a layer has no bias or a norm no gain and shift).
    pub(crate) fn layer_views(&self) -> Option<Vec<LayerView>> {
        self.layers
            .iter()
            .map(|(fc, norm, activation)| {
                let norm = match norm {
                    Some(n) => {
                        Some((n.ws.as_ref()?.shallow_clone(), n.bs.as_ref()?.shallow_clone()))
                    }
                    None => None,
                };
                Some(LayerView {
                    weight: fc.ws.tr(),
                    bias: fc.bs.as_ref()?.shallow_clone(),
                    norm,
                    activation: *activation,
                })
            })
            .collect()
    }
}

/// Whether ops on `t` record gradients now: it requires them and gradient mode is on (a view
/// made without gradient mode does not require them).
fn tracked(t: &Tensor) -> bool {
    t.alias().requires_grad()
}

impl Mlp {
    /// A layer without gradients in two passes: the matmul, then bias, norm and activation in
    /// one ([`crate::fused`]); `None` where that does not apply.
    fn untracked_layer(
        &self,
        x: &Tensor,
        (fc, norm, activation): &(nn::Linear, Option<nn::LayerNorm>, Option<Activation>),
    ) -> Option<Tensor> {
        // Elsewhere (CUDA) the product would be computed here and again by the composed path.
        if tracked(x) || tracked(&fc.ws) || !crate::fused::handles(x) {
            return None;
        }
        let norm = match norm {
            Some(norm) => Some((norm.ws.as_ref()?, norm.bs.as_ref()?)),
            None => None,
        };
        let autocast = self.autocast && fc.ws.kind() == Kind::Float;
        let product =
            if autocast { autocast_matmul(x, &fc.ws.tr()) } else { x.matmul(&fc.ws.tr()) };
        crate::fused::bias_norm_act(&product, fc.bs.as_ref()?, norm, *activation)
    }
}

impl Module for Mlp {
    /// Runs in the weights' precision (inputs are cast to it).
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = x.to_kind(self.layers[0].0.ws.kind());
        self.layers.iter().fold(x, |x, layer| {
            if let Some(y) = self.untracked_layer(&x, layer) {
                return y;
            }
            let (fc, norm, activation) = layer;
            let x = linear_forward(fc, &x, self.autocast);
            let x = match norm {
                Some(norm) => norm.forward(&x),
                None => x,
            };
            match activation {
                Some(activation) => activate(*activation, &x),
                None => x,
            }
        })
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
    /// LayerNorm gain and shift per head.
    norm: Option<(Tensor, Tensor)>,
    activation: Option<Activation>,
}

impl Ensemble {
    /// `heads` MLPs of `layers` (layer i is `layer{i}`); `zero_last` zero-initialises the last.
    pub fn new(
        p: &nn::Path,
        heads: i64,
        input: i64,
        layers: &[LayerSpec],
        zero_last: bool,
    ) -> Self {
        let widths: Vec<i64> =
            std::iter::once(input).chain(layers.iter().map(|l| l.width)).collect();
        let layers = widths
            .windows(2)
            .zip(layers)
            .enumerate()
            .map(|(i, (w, spec))| {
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
                    norm: spec.norm.then(|| {
                        (
                            p.ones("norm_gain", &[heads, 1, w[1]]),
                            p.zeros("norm_shift", &[heads, 1, w[1]]),
                        )
                    }),
                    activation: spec.activation,
                }
            })
            .collect();
        Self { layers, autocast: false }
    }

    /// The number of heads.
    pub(crate) fn heads(&self) -> i64 {
        self.layers[0].weight.size()[0]
    }

    /// The layers' parameters of head `head`.
    pub(crate) fn head_views(&self, head: i64) -> Vec<LayerView> {
        let flat = |t: &Tensor| t.get(head).view([-1]);
        self.layers
            .iter()
            .map(|layer| LayerView {
                weight: layer.weight.get(head),
                bias: flat(&layer.bias),
                norm: layer.norm.as_ref().map(|(g, s)| (flat(g), flat(s))),
                activation: layer.activation,
            })
            .collect()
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
            if !tracked(&product) {
                let norm = layer.norm.as_ref().map(|(gain, shift)| (pick(gain), pick(shift)));
                let norm = norm.as_ref().map(|(gain, shift)| (gain, shift));
                let bias = pick(&layer.bias);
                if let Some(y) =
                    crate::fused::bias_norm_act(&product, &bias, norm, layer.activation)
                {
                    x = y;
                    continue;
                }
            }
            x = product + pick(&layer.bias);
            if let Some((gain, shift)) = &layer.norm {
                let width = x.size()[2];
                let normalised = x.layer_norm([width], None::<Tensor>, None::<Tensor>, 1e-5, false);
                x = pick(shift).addcmul(&normalised, &pick(gain));
            }
            if let Some(activation) = layer.activation {
                x = activate(activation, &x);
            }
        }
        x
    }
}

/// The stride of every encoder convolution (no padding, no dilation, no groups).
const CONV_STRIDE: i64 = 2;

/// TD-MPC's image encoder (helper.enc): pixels (uint8) scaled to [0, 1), four stride-2
/// convolutions with ReLU, flattened, then Linear → LayerNorm → Sigmoid.
#[derive(Debug)]
pub struct ConvEncoder {
    convs: Vec<nn::Conv2D>,
    out: nn::Linear,
    norm: nn::LayerNorm,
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
            norm: nn::layer_norm(p / "ln", vec![output], Default::default()),
            autocast: false,
        })
    }
}

impl Module for ConvEncoder {
    fn forward(&self, pixels: &Tensor) -> Tensor {
        // Channels-last (NHWC strides, NCHW shape): oneDNN's convolutions then skip their layout
        // reorders, about 1.5× faster forward + backward here, with the same results. Elementwise
        // ops keep the layout, so it is set once, on the uint8 pixels.
        let autocast = self.autocast && self.out.ws.kind() == Kind::Float;
        let kind = if autocast { BF16 } else { self.out.ws.kind() };
        let x = crate::fused::scaled_pixels_channels_last(pixels, kind).unwrap_or_else(|| {
            let pixels = pixels.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
            pixels.to_kind(kind) / 255.0
        });
        // The convolutions' ReLU in place where autograd allows (a convolution's backward needs
        // its input, not its output): those of an rgb update are over 100 MB each.
        let x = self.convs.iter().fold(x, |x, conv| {
            let ws = conv.ws.to_kind(kind);
            let bs = conv.bs.as_ref().map(|b| b.to_kind(kind));
            let y = x.conv2d(&ws, bs.as_ref(), [CONV_STRIDE; 2], [0, 0], [1, 1], 1);
            crate::fused::relu_owned(y).unwrap_or_else(|mut y| y.relu_())
        });
        let x = x.flatten(1, -1);
        let x =
            linear_forward(&self.out, &if autocast { x.to_kind(Kind::Float) } else { x }, autocast);
        self.norm.forward(&x).sigmoid()
    }
}
