//! The planner's latent step in few passes. d, R and the Q heads all read [z, a]: their first
//! layers are one matmul (the weights side by side) and one pass over the rows for the biases,
//! norms and activations; their second layers one batched matmul and one pass, which also takes
//! R's and the Q heads' width-1 last layers as dot products; d's last layer is a matmul and a
//! pass. Forward only, on the CPU (float32 or bfloat16), for networks of TOLD's shape (three
//! layers, equal hidden widths); the composed ops do everything else.

use crate::fused::{self as rows, parameter_floats};
use crate::model::latent_action;
use crate::nets::{Activation, Ensemble, LayerView, Mlp};
use fowm_kernels::rows::{Segment, SegmentLayout};
use tch::{Kind, Tensor};

/// What one [`FusedStep::run`] gives: d's next latent [N, L] (in the model's precision), R's
/// reward [N, 1] and every Q head [heads, N, 1] (float32), each if the step computes it.
pub struct StepOutput {
    pub next: Option<Tensor>,
    pub reward: Option<Tensor>,
    pub qs: Option<Tensor>,
}

/// d's last layer: weight [W, L], bias, norm, activation.
struct LastLayer {
    weight: Tensor,
    bias: Tensor,
    norm: Option<(Tensor, Tensor)>,
    activation: Option<Activation>,
}

/// d and R (optionally) and the Q heads (optionally), prepared from a model's current weights.
pub struct FusedStep {
    /// The first layers' weights side by side: [in, members · W].
    first: Tensor,
    first_tails: Vec<Segment>,
    /// The second layers' weights: [members, W, W].
    second: Tensor,
    second_tails: Vec<Segment>,
    dynamics: Option<LastLayer>,
    reward: bool,
    q_heads: i64,
    width: usize,
    /// Zero columns after [z, a] (and zero rows under the first weights) that make the
    /// matmul's inner size a multiple of 4: oneDNN's bfloat16 matmul [563, K] · [K, 3584] takes
    /// ~0.3 ms at K = 52, 56 or 60 and ~0.38 ms at 54 or 58 here.
    padding: i64,
    /// Matmuls in bfloat16 of float32 weights (the networks' autocast).
    autocast: bool,
}

fn segment(layer: &LayerView, head: Option<(Vec<f32>, f32)>) -> Segment {
    Segment {
        bias: parameter_floats(&layer.bias),
        norm: layer.norm.as_ref().map(|(g, s)| (parameter_floats(g), parameter_floats(s))),
        activation: layer.activation,
        head,
    }
}

/// A width-1 last layer without norm or activation as (weights, bias), else `None`.
fn scalar_head(layer: &LayerView) -> Option<(Vec<f32>, f32)> {
    let plain = layer.weight.size()[1] == 1 && layer.norm.is_none() && layer.activation.is_none();
    plain.then(|| (parameter_floats(&layer.weight), parameter_floats(&layer.bias)[0]))
}

impl FusedStep {
    /// The step of `dynamics` with `reward` (both or neither) and of the `q` heads, from their
    /// weights now (prepare it again after they change); `None` where it does not apply
    /// (another device or precision, other shapes, nothing to compute).
    pub(crate) fn new(
        dynamics_and_reward: Option<(&Mlp, &Mlp)>,
        q: Option<&Ensemble>,
    ) -> Option<Self> {
        // Members: (layers, whether the last layer is a scalar head).
        let mut members: Vec<(Vec<LayerView>, bool)> = Vec::new();
        let mut autocast = None;
        if let Some((d, r)) = dynamics_and_reward {
            members.push((d.layer_views()?, false));
            members.push((r.layer_views()?, true));
            autocast = Some(d.autocast && r.autocast);
        }
        if let Some(q) = q {
            members.extend((0..q.heads()).map(|h| (q.head_views(h), true)));
            autocast = Some(autocast.unwrap_or(true) && q.autocast);
        }
        let first_layer = &members.first()?.0.first()?.weight;
        let (input, width) = (first_layer.size()[0], first_layer.size()[1]);
        let kind = first_layer.kind();
        let shaped = members.iter().all(|(layers, _)| {
            layers.len() == 3
                && layers.iter().all(|l| l.weight.kind() == kind && rows::handles(&l.weight))
                && layers[0].weight.size() == [input, width]
                && layers[1].weight.size() == [width, width]
                && layers[2].weight.size()[0] == width
        });
        if !shaped {
            return None;
        }
        let mut second_tails = Vec::new();
        for (layers, scalar) in &members {
            let head = match scalar {
                true => Some(scalar_head(&layers[2])?),
                false => None,
            };
            second_tails.push(segment(&layers[1], head));
        }
        let autocast = autocast.unwrap_or(false) && kind == Kind::Float;
        let matmul_kind = if autocast { Kind::BFloat16 } else { kind };
        let stack = |i: usize| -> Vec<Tensor> {
            members.iter().map(|(layers, _)| layers[i].weight.detach()).collect()
        };
        let dynamics = dynamics_and_reward.map(|_| {
            let last = &members[0].0[2];
            LastLayer {
                weight: last.weight.detach().to_kind(matmul_kind),
                bias: last.bias.detach(),
                norm: last.norm.as_ref().map(|(g, s)| (g.detach(), s.detach())),
                activation: last.activation,
            }
        });
        let first = Tensor::cat(&stack(0), 1);
        let padding = (4 - input % 4) % 4;
        let zero_rows = Tensor::zeros([padding, first.size()[1]], (kind, first.device()));
        let first = Tensor::cat(&[first, zero_rows], 0);
        Some(Self {
            first: first.to_kind(matmul_kind).contiguous(),
            first_tails: members.iter().map(|(layers, _)| segment(&layers[0], None)).collect(),
            second: Tensor::stack(&stack(1), 0).to_kind(matmul_kind).contiguous(),
            second_tails,
            dynamics,
            reward: dynamics_and_reward.is_some(),
            q_heads: q.map_or(0, |q| q.heads()),
            width: width as usize,
            padding,
            autocast,
        })
    }

    /// The step at latents `z` [N, L] and actions `a` [N, A].
    pub fn run(&self, z: &Tensor, a: &Tensor) -> StepOutput {
        tch::no_grad(|| self.run_untracked(z, a))
    }

    fn run_untracked(&self, z: &Tensor, a: &Tensor) -> StepOutput {
        // Under autocast the products are bfloat16 and so are the hidden rows the tails write
        // (the next matmul's input): the same values as the composed ops' float32 products and
        // their casts, without the conversion passes.
        let x = latent_action(z, a).to_kind(self.first.kind());
        let x = match self.padding {
            0 => x,
            p => Tensor::cat(&[&x, &Tensor::zeros([x.size()[0], p], (x.kind(), x.device()))], 1),
        };
        let (n, w, members) = (x.size()[0] as usize, self.width, self.first_tails.len());
        let first = x.matmul(&self.first);
        let layout =
            SegmentLayout { rows: n, width: w, segment_stride: w, row_stride: members * w };
        let (hidden, _) = rows::segment_tails(&first, layout, &self.first_tails);
        let second = hidden.expect("first layers give rows").bmm(&self.second);
        let layout = SegmentLayout { rows: n, width: w, segment_stride: n * w, row_stride: w };
        let (rows_out, scalars) = rows::segment_tails(&second, layout, &self.second_tails);
        let next = self.dynamics.as_ref().map(|last| {
            let hidden = rows_out.as_ref().expect("the dynamics' rows").get(0);
            let product = hidden.matmul(&last.weight);
            let product = if self.autocast { product.to_kind(Kind::Float) } else { product };
            let norm = last.norm.as_ref().map(|(g, s)| (g, s));
            rows::bias_norm_act(&product, &last.bias, norm, last.activation)
                .expect("a CPU float tensor without gradients")
        });
        let reward = self.reward.then(|| scalars.get(0).unsqueeze(1));
        let q_start = self.reward as i64;
        let qs = (self.q_heads > 0).then(|| scalars.narrow(0, q_start, self.q_heads).unsqueeze(-1));
        StepOutput { next, reward, qs }
    }
}
