//! The point encoders (iDP3's pyramid and its ablations, DP3's MLP) and the state MLP, in burn,
//! generic over the backend. Every size is a config value so the `paper` and `cpu` profiles share
//! one code path (`../shared/reference/idp3-reference.md` sections 1.2-1.4).

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use crate::policy::common::bias_relu::bias_relu;
use crate::policy::common::max_pool::max_over_groups;
use crate::policy::common::norm::{layer_norm, layer_norm_relu};

/// `linear` applied to the concatenation of `parts` along the last axis and max-pooled over each
/// cloud's `n` points, as a sum of one matrix product per part with the matching rows of the
/// weight (the same map and parameters). It keeps every gradient contiguous: the backward of a
/// concatenation hands each part a strided view, which burn's CPU backend then adds and masks
/// element by element. The bias is added after the pooling, to one row per cloud instead of
/// every point: the same values, since rounding `x + b` is monotonic in `x`.
fn pooled_linear_of_concat<B: Backend>(
    linear: &Linear<B>,
    parts: Vec<Tensor<B, 2>>,
    batch: usize,
    n: usize,
) -> Tensor<B, 2> {
    let weight = linear.weight.val();
    let mut row = 0;
    let mut sum: Option<Tensor<B, 2>> = None;
    for part in parts {
        let width = part.dims()[1];
        let rows = weight.clone().narrow(0, row, width);
        row += width;
        let product = part.matmul(rows);
        sum = Some(match sum {
            Some(s) => s + product,
            None => product,
        });
    }
    let pooled = max_over_points(sum.expect("at least one part"), batch, n);
    match &linear.bias {
        Some(bias) => pooled + bias.val().unsqueeze::<2>(),
        None => pooled,
    }
}

/// `relu(linear(x) + shift)`, with `shift` (`[clouds, h]`) added to each cloud's rows of `x`: the
/// bias, shift and ReLU in one pass on the CPU backends (`bias_relu`), bit-identical to burn's
/// composed operations.
fn linear_relu<B: Backend>(
    linear: &Linear<B>,
    x: Tensor<B, 2>,
    shift: Option<Tensor<B, 2>>,
) -> Tensor<B, 2> {
    let product = x.matmul(linear.weight.val());
    // A layer built without a bias (all of iDP3's have one) adds zeros: one path for both.
    let bias = match &linear.bias {
        Some(bias) => bias.val(),
        None => Tensor::zeros([product.dims()[1]], &product.device()),
    };
    bias_relu(product, bias, shift)
}

/// `[batch, n, c]` -> `[batch * n, c]`: the encoders' per-point layers run on one matrix of all
/// points, so each layer (and its weight gradient) is one large matrix product instead of a
/// batched one whose per-cloud weight gradients are summed afterwards.
fn points_as_rows<B: Backend>(points: Tensor<B, 3>) -> Tensor<B, 2> {
    let [b, n, c] = points.dims();
    points.reshape([b * n, c])
}

/// `[batch * n, c]` per-point features -> `[batch, c]`, the max over each cloud's points (one
/// fused pass each way on the CPU backends, burn's result bit for bit: `max_pool`).
fn max_over_points<B: Backend>(y: Tensor<B, 2>, batch: usize, n: usize) -> Tensor<B, 2> {
    debug_assert_eq!(y.dims()[0], batch * n);
    max_over_groups(y, batch)
}

/// iDP3's multi-stage ("pyramid") point encoder: per-point linear layers (the reference's 1x1
/// convolutions, same parameters), four stages of local features concatenated with their
/// max-pooled global feature, the four stage outputs concatenated, projected and max-pooled.
/// ReLU, no normalisation. All clouds' points form one [batch * n, channels] matrix, so every
/// layer is one matrix product (a 1x1 convolution through the generic convolution path is several
/// times slower).
///
/// With `pyramid` false (the "Conv" ablation) only the last stage reaches the projection.
#[derive(Module, Debug)]
pub struct PyramidPointEncoder<B: Backend> {
    conv_in: Linear<B>,
    layers: Vec<Linear<B>>,
    /// The reference's `global_layers[i]` (2h -> h on [local, global]) as its two halves: the
    /// local half with the bias, and the global half applied once per cloud and its output
    /// repeated per point, which is the same map without multiplying the expanded global feature
    /// (same parameters).
    global_local: Vec<Linear<B>>,
    global_global: Vec<Linear<B>>,
    conv_out: Linear<B>,
    pyramid: bool,
}

impl<B: Backend> PyramidPointEncoder<B> {
    pub fn new(hidden: usize, out: usize, stages: usize, device: &B::Device) -> Self {
        Self::with_pyramid(hidden, out, stages, true, device)
    }

    pub fn with_pyramid(
        hidden: usize,
        out: usize,
        stages: usize,
        pyramid: bool,
        device: &B::Device,
    ) -> Self {
        let lin = |i: usize, o: usize| LinearConfig::new(i, o).init(device);
        Self {
            conv_in: lin(3, hidden),
            layers: (0..stages).map(|_| lin(hidden, hidden)).collect(),
            global_local: (0..stages).map(|_| lin(hidden, hidden)).collect(),
            global_global: (0..stages)
                .map(|_| {
                    LinearConfig::new(hidden, hidden)
                        .with_bias(false)
                        .init(device)
                })
                .collect(),
            conv_out: lin(if pyramid { stages } else { 1 } * hidden, out),
            pyramid,
        }
    }

    /// `points`: [batch, n, 3] (camera frame, metres) -> [batch, out].
    pub fn forward(&self, points: Tensor<B, 3>) -> Tensor<B, 2> {
        let [b, n, _] = points.dims();
        let mut y = linear_relu(&self.conv_in, points_as_rows(points), None);
        let mut stages = Vec::with_capacity(self.layers.len());
        for ((layer, local), global) in self
            .layers
            .iter()
            .zip(&self.global_local)
            .zip(&self.global_global)
        {
            y = linear_relu(layer, y, None);
            // Each cloud's global feature, added to every one of its points inside the fused
            // ReLU (no per-point copy of it).
            let g = global.forward(max_over_points(y.clone(), b, n));
            y = linear_relu(local, y, Some(g));
            if self.pyramid {
                stages.push(y.clone());
            }
        }
        if !self.pyramid {
            stages.push(y);
        }
        pooled_linear_of_concat(&self.conv_out, stages, b, n)
    }
}

/// DP3's point encoder ("Linear" in the ablation): per-point Linear -> LayerNorm -> ReLU layers
/// (64, 128, 256), max-pooled, then Linear -> LayerNorm to `out`. With `pyramid` ("Linear+Pyramid")
/// every layer's output is kept and concatenated before the max-pool and projection.
#[derive(Module, Debug)]
pub struct MlpPointEncoder<B: Backend> {
    layers: Vec<Linear<B>>,
    norms: Vec<LayerNorm<B>>,
    projection: Linear<B>,
    projection_norm: LayerNorm<B>,
    pyramid: bool,
}

impl<B: Backend> MlpPointEncoder<B> {
    pub fn new(dims: &[usize], out: usize, pyramid: bool, device: &B::Device) -> Self {
        let mut layers = Vec::new();
        let mut norms = Vec::new();
        let mut prev = 3;
        for &d in dims {
            layers.push(LinearConfig::new(prev, d).init(device));
            norms.push(LayerNormConfig::new(d).init(device));
            prev = d;
        }
        let width = if pyramid { dims.iter().sum() } else { prev };
        Self {
            layers,
            norms,
            projection: LinearConfig::new(width, out).init(device),
            projection_norm: LayerNormConfig::new(out).init(device),
            pyramid,
        }
    }

    pub fn forward(&self, points: Tensor<B, 3>) -> Tensor<B, 2> {
        let [b, n, _] = points.dims();
        let mut y = points_as_rows(points);
        let mut kept = Vec::new();
        for (layer, norm) in self.layers.iter().zip(&self.norms) {
            y = layer_norm_relu(norm, layer.forward(y));
            if self.pyramid {
                kept.push(y.clone());
            }
        }
        // Max-pooling commutes with concatenating channels: pool each kept layer, then concatenate
        // the small [b, c] features instead of the per-point ones.
        let pooled: Vec<Tensor<B, 2>> = if self.pyramid { kept } else { vec![y] }
            .into_iter()
            .map(|y| max_over_points(y, b, n))
            .collect();
        layer_norm(
            &self.projection_norm,
            self.projection.forward(Tensor::cat(pooled, 1)),
        )
    }
}

/// The four encoders of the paper's ablation behind one type.
#[derive(Module, Debug)]
pub enum PointEncoder<B: Backend> {
    /// iDP3's multi-stage encoder (Conv+Pyramid; Conv without the pyramid).
    MultiStage(PyramidPointEncoder<B>),
    /// DP3's MLP encoder (Linear; Linear+Pyramid).
    Mlp(MlpPointEncoder<B>),
}

impl<B: Backend> PointEncoder<B> {
    pub fn forward(&self, points: Tensor<B, 3>) -> Tensor<B, 2> {
        match self {
            PointEncoder::MultiStage(e) => e.forward(points),
            PointEncoder::Mlp(e) => e.forward(points),
        }
    }
}

/// The proprioception MLP: Linear -> ReLU -> Linear.
#[derive(Module, Debug)]
pub struct StateMlp<B: Backend> {
    fc1: Linear<B>,
    fc2: Linear<B>,
}

impl<B: Backend> StateMlp<B> {
    pub fn new(input: usize, hidden: usize, out: usize, device: &B::Device) -> Self {
        Self {
            fc1: LinearConfig::new(input, hidden).init(device),
            fc2: LinearConfig::new(hidden, out).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        self.fc2.forward(relu(self.fc1.forward(x)))
    }
}
