//! Layer and group normalisation as one fused kernel each way on the CPU training backend.
//!
//! burn 0.21's autodiff records `LayerNorm` and `GroupNorm` as the tensor operations they are
//! composed of (mean, subtract, square, mean, add, sqrt, divide, multiply, add): on the CPU that
//! is nine passes over the activation forward, about twice as many backward, and an allocation
//! for each, on every point of DP3's encoder and every feature map of the U-Net and of DP's
//! ResNet. Here, on `Autodiff<Flex>`, a normalisation is one autodiff node: the forward is one
//! kernel (each row's statistics, then the affine output, while the row is in cache) and so is
//! the backward (the statistics recomputed from the saved input instead of stored, then the
//! input, scale and shift gradients in one sweep). Inference on `Flex` gets the same forward
//! kernel for group norm (burn-flex fuses layer norm itself).
//!
//! Every other backend (the GPU ones) runs burn's modules unchanged (`specialize`). The
//! parameters are burn's own modules, so their names, initialisation and checkpoints are burn's;
//! `tests` pin the fused outputs and gradients against burn's composed ones.
//!
//! Determinism: rows are split into fixed-size chunks whatever the thread count, and the
//! per-chunk scale and shift gradients are summed in chunk order, so a seed gives the same
//! weights on one core or many.

use burn::backend::Flex;
use burn::nn::{GroupNorm, LayerNorm};
use burn::tensor::backend::Backend;
use burn::tensor::ops::FloatTensor;
use burn::tensor::{DType, Tensor};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::specialize::{flex_tensor, is, primitive, tensor, CpuAutodiff};

/// burn's `LayerNormConfig` default, which every `LayerNorm` of the crate is built with (burn
/// keeps a module's epsilon private; `tests` pin the two equal).
pub const LAYER_NORM_EPSILON: f64 = 1e-5;

/// Elements per parallel task: chunks are whole rows of about this size, fixed so that the
/// split, and with it the order of every floating-point sum, does not depend on the thread count.
const CHUNK_ELEMS: usize = 16 * 1024;

/// `norm.forward(x)`, fused on the CPU backends.
pub fn layer_norm<B: Backend, const D: usize>(
    norm: &LayerNorm<B>,
    x: Tensor<B, D>,
) -> Tensor<B, D> {
    layer_norm_with(norm, x, false)
}

/// `relu(norm.forward(x))`, the ReLU inside the fused kernels on the CPU backends: no pass of
/// its own either way, and the same values and gradients as the ReLU after [`layer_norm`], bit
/// for bit (the backward masks the output gradient by the recomputed output's sign).
pub fn layer_norm_relu<B: Backend, const D: usize>(
    norm: &LayerNorm<B>,
    x: Tensor<B, D>,
) -> Tensor<B, D> {
    layer_norm_with(norm, x, true)
}

fn layer_norm_with<B: Backend, const D: usize>(
    norm: &LayerNorm<B>,
    x: Tensor<B, D>,
    relu: bool,
) -> Tensor<B, D> {
    let composed = |x| relu_if(relu, norm.forward(x));
    let Some(beta) = norm.beta.as_ref() else {
        return composed(x);
    };
    if !is::<B, CpuAutodiff>() || x.dtype() != DType::F32 {
        return composed(x);
    }
    let d = x.dims()[D - 1];
    let geometry = Geometry {
        groups: 1,
        channels_per_group: d,
        inner: 1,
        epsilon: LAYER_NORM_EPSILON as f32,
        relu,
    };
    fused_autodiff(x, norm.gamma.val(), beta.val(), geometry)
}

/// burn's ReLU of `y` where `relu` asks for it (the composed paths).
fn relu_if<B: Backend, const D: usize>(relu: bool, y: Tensor<B, D>) -> Tensor<B, D> {
    if relu {
        burn::tensor::activation::relu(y)
    } else {
        y
    }
}

/// `norm.forward(x)` for `x` of shape `[batch, channels, ...]`, fused on the CPU backends.
pub fn group_norm<B: Backend, const D: usize>(
    norm: &GroupNorm<B>,
    x: Tensor<B, D>,
) -> Tensor<B, D> {
    group_norm_with(norm, x, false)
}

/// `relu(norm.forward(x))` with the ReLU inside the fused kernels, as [`layer_norm_relu`].
pub fn group_norm_relu<B: Backend, const D: usize>(
    norm: &GroupNorm<B>,
    x: Tensor<B, D>,
) -> Tensor<B, D> {
    group_norm_with(norm, x, true)
}

fn group_norm_with<B: Backend, const D: usize>(
    norm: &GroupNorm<B>,
    x: Tensor<B, D>,
    relu: bool,
) -> Tensor<B, D> {
    let composed = |x| relu_if(relu, norm.forward(x));
    let (Some(gamma), Some(beta)) = (norm.gamma.as_ref(), norm.beta.as_ref()) else {
        return composed(x);
    };
    let dims = x.dims();
    if D < 2 || x.dtype() != DType::F32 || dims[1] != norm.num_channels || !norm.affine {
        // burn's module reports the shape error; other dtypes take the composed path.
        return composed(x);
    }
    let geometry = Geometry {
        groups: norm.num_groups,
        channels_per_group: norm.num_channels / norm.num_groups,
        inner: dims[2..].iter().product(),
        epsilon: norm.epsilon as f32,
        relu,
    };
    if is::<B, CpuAutodiff>() {
        fused_autodiff(x, gamma.val(), beta.val(), geometry)
    } else if is::<B, Flex>() {
        let out = forward(
            &primitive::<Flex, _, D>(x),
            &primitive::<Flex, _, 1>(gamma.val()),
            &primitive::<Flex, _, 1>(beta.val()),
            geometry,
        );
        tensor::<Flex, _, D>(out)
    } else {
        composed(x)
    }
}

fn fused_autodiff<B: Backend, const D: usize>(
    x: Tensor<B, D>,
    gamma: Tensor<B, 1>,
    beta: Tensor<B, 1>,
    geometry: Geometry,
) -> Tensor<B, D> {
    let out = normalize_tracked(
        primitive::<CpuAutodiff, _, D>(x),
        primitive::<CpuAutodiff, _, 1>(gamma),
        primitive::<CpuAutodiff, _, 1>(beta),
        geometry,
    );
    tensor::<CpuAutodiff, _, D>(out)
}

/// How a tensor's elements group into normalised rows: `groups` consecutive row kinds per batch
/// element, each row `channels_per_group` channels of `inner` consecutive elements; channel
/// `g * channels_per_group + c` has its own scale and shift. Layer norm is one group of `d`
/// channels of one element each. `relu`: the output goes through a ReLU.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    groups: usize,
    channels_per_group: usize,
    inner: usize,
    epsilon: f32,
    relu: bool,
}

impl Geometry {
    fn row_len(&self) -> usize {
        self.channels_per_group * self.inner
    }

    fn channels(&self) -> usize {
        self.groups * self.channels_per_group
    }

    /// Rows per parallel task: whole rows, about `CHUNK_ELEMS` elements, and whole batch
    /// elements (a multiple of `groups`) so that each chunk starts at group 0.
    fn chunk_rows(&self) -> usize {
        let rows = (CHUNK_ELEMS / self.row_len().max(1)).max(1);
        rows.div_ceil(self.groups) * self.groups
    }
}

/// The autodiff node: the input and scale are kept for the backward.
#[derive(Debug)]
struct FusedNormBackward;

impl Backward<Flex, 3> for FusedNormBackward {
    /// The input, the scale, the shift (kept only to recompute the ReLU's mask) and the geometry.
    type State = (FlexTensor, FlexTensor, Option<FlexTensor>, Geometry);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x, gamma, beta, geometry) = ops.state;
        let g = backward(&x, &gamma, beta.as_ref(), &grad, geometry, node_x.is_some());
        if let (Some(node), Some(dx)) = (node_x, g.dx) {
            grads.register::<Flex>(node.id, dx);
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, g.dgamma);
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, g.dbeta);
        }
    }
}

fn normalize_tracked(
    x: FloatTensor<CpuAutodiff>,
    gamma: FloatTensor<CpuAutodiff>,
    beta: FloatTensor<CpuAutodiff>,
    geometry: Geometry,
) -> FloatTensor<CpuAutodiff> {
    let out = forward(&x.primitive, &gamma.primitive, &beta.primitive, geometry);
    match FusedNormBackward
        .prepare::<NoCheckpointing>([x.node.clone(), gamma.node.clone(), beta.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let beta = geometry.relu.then(|| beta.primitive.clone());
            prep.finish((x.primitive, gamma.primitive, beta, geometry), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

/// `(x - mean) / sqrt(var + eps) * gamma + beta` per row.
fn forward(x: &FlexTensor, gamma: &FlexTensor, beta: &FlexTensor, geo: Geometry) -> FlexTensor {
    let x = x.to_contiguous();
    let gamma = gamma.to_contiguous();
    let beta = beta.to_contiguous();
    let (xs, gs, bs): (&[f32], &[f32], &[f32]) = (x.storage(), gamma.storage(), beta.storage());
    assert_eq!(gs.len(), geo.channels(), "fused norm: scale length");
    assert_eq!(bs.len(), geo.channels(), "fused norm: shift length");
    let n = geo.row_len();
    let mut out = vec![0.0f32; xs.len()];
    if n > 0 {
        let chunk = geo.chunk_rows() * n;
        out.par_chunks_mut(chunk)
            .zip(xs.par_chunks(chunk))
            .for_each(|(o, i)| {
                for (r, (orow, xrow)) in o.chunks_exact_mut(n).zip(i.chunks_exact(n)).enumerate() {
                    let c0 = (r % geo.groups) * geo.channels_per_group;
                    let cs = c0..c0 + geo.channels_per_group;
                    forward_row(xrow, orow, &gs[cs.clone()], &bs[cs], geo);
                }
            });
    }
    flex_tensor(out, x.layout().shape().clone())
}

fn forward_row(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32], geo: Geometry) {
    let (mean, rstd) = row_stats(x, geo.epsilon);
    if geo.inner == 1 {
        for (((o, &v), &g), &b) in out.iter_mut().zip(x).zip(gamma).zip(beta) {
            *o = (v - mean) * rstd * g + b;
        }
        if geo.relu {
            relu_in_place(out);
        }
    } else {
        for (c, (orun, xrun)) in out
            .chunks_exact_mut(geo.inner)
            .zip(x.chunks_exact(geo.inner))
            .enumerate()
        {
            let scale = gamma[c] * rstd;
            let shift = beta[c] - mean * scale;
            for (o, &v) in orun.iter_mut().zip(xrun) {
                *o = v * scale + shift;
            }
        }
        if geo.relu {
            relu_in_place(out);
        }
    }
}

/// burn's ReLU, `max(v, 0)`, so the fused output is the composed one bit for bit.
fn relu_in_place(out: &mut [f32]) {
    for o in out {
        *o = o.max(0.0);
    }
}

/// Lane-parallel sum of `f(v)` over `xs`: eight independent accumulators, so the compiler keeps
/// them in one vector register (a plain `sum` is a serial chain under strict float semantics).
#[inline(always)]
fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] += f(c[k]);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    acc.iter().sum::<f32>() + tail
}

/// The row's mean and `1 / sqrt(biased variance + eps)`, the variance from centred values.
fn row_stats(x: &[f32], epsilon: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = lane_sum(x, |v| v) / n;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + epsilon).sqrt())
}

struct NormGrads {
    dx: Option<FlexTensor>,
    dgamma: FlexTensor,
    dbeta: FlexTensor,
}

/// The gradients of `forward` for the output gradient `dy`: with `xh` the normalised input and
/// `h = dy * gamma`, `dx = rstd * (h - mean(h) - xh * mean(h * xh))` per row, `dgamma = sum(dy *
/// xh)` and `dbeta = sum(dy)` per channel.
/// With `geo.relu`, `dy` is first masked where the recomputed output (from `beta`) is not
/// positive, exactly burn's ReLU backward.
fn backward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: Option<&FlexTensor>,
    dy: &FlexTensor,
    geo: Geometry,
    want_dx: bool,
) -> NormGrads {
    let x = x.to_contiguous();
    let gamma = gamma.to_contiguous();
    let dy = dy.to_contiguous();
    let beta = beta.filter(|_| geo.relu).map(FlexTensor::to_contiguous);
    let bs: Option<&[f32]> = beta.as_ref().map(|b| b.storage());
    let (xs, gs, dys): (&[f32], &[f32], &[f32]) = (x.storage(), gamma.storage(), dy.storage());
    assert_eq!(xs.len(), dys.len(), "fused norm: gradient shape");
    let n = geo.row_len();
    let channels = geo.channels();
    let mut dx = if want_dx {
        vec![0.0f32; xs.len()]
    } else {
        Vec::new()
    };
    let mut partials: Vec<Vec<f32>> = Vec::new();
    if n > 0 {
        let chunk = geo.chunk_rows() * n;
        let task = |(o, (i, g)): (&mut [f32], (&[f32], &[f32]))| {
            // [dgamma | dbeta] of this chunk's rows.
            let mut acc = vec![0.0f32; 2 * channels];
            let (dgamma, dbeta) = acc.split_at_mut(channels);
            let rows = i.len() / n;
            // The recomputed output and the masked gradient of one row (ReLU only).
            let (mut y, mut masked) = match bs {
                Some(_) => (vec![0.0f32; n], vec![0.0f32; n]),
                None => (Vec::new(), Vec::new()),
            };
            for r in 0..rows {
                let span = r * n..(r + 1) * n;
                let c0 = (r % geo.groups) * geo.channels_per_group;
                let cs = c0..c0 + geo.channels_per_group;
                let orow = if o.is_empty() {
                    None
                } else {
                    Some(&mut o[span.clone()])
                };
                let grow = match bs {
                    Some(bs) => {
                        forward_row(
                            &i[span.clone()],
                            &mut y,
                            &gs[cs.clone()],
                            &bs[cs.clone()],
                            geo,
                        );
                        for ((m, &out), &d) in masked.iter_mut().zip(&y).zip(&g[span.clone()]) {
                            *m = if out > 0.0 { d } else { 0.0 };
                        }
                        &masked[..]
                    }
                    None => &g[span.clone()],
                };
                backward_row(
                    &i[span],
                    grow,
                    &gs[cs.clone()],
                    orow,
                    &mut dgamma[cs.clone()],
                    &mut dbeta[cs],
                    geo,
                );
            }
            acc
        };
        partials = if want_dx {
            dx.par_chunks_mut(chunk)
                .zip(xs.par_chunks(chunk).zip(dys.par_chunks(chunk)))
                .map(task)
                .collect()
        } else {
            xs.par_chunks(chunk)
                .zip(dys.par_chunks(chunk))
                .map(|ig| task((&mut [][..], ig)))
                .collect()
        };
    }
    // Chunk order, in f64: the same sum whatever the thread count.
    let mut total = vec![0.0f64; 2 * channels];
    for p in &partials {
        for (t, &v) in total.iter_mut().zip(p) {
            *t += v as f64;
        }
    }
    let shape = [channels];
    let dgamma = total[..channels].iter().map(|&v| v as f32).collect();
    let dbeta = total[channels..].iter().map(|&v| v as f32).collect();
    NormGrads {
        dx: want_dx.then(|| flex_tensor(dx, x.layout().shape().clone())),
        dgamma: flex_tensor(dgamma, shape),
        dbeta: flex_tensor(dbeta, shape),
    }
}

fn backward_row(
    x: &[f32],
    dy: &[f32],
    gamma: &[f32],
    dx: Option<&mut [f32]>,
    dgamma: &mut [f32],
    dbeta: &mut [f32],
    geo: Geometry,
) {
    let (mean, rstd) = row_stats(x, geo.epsilon);
    // sum(h) and sum(h * xh) over the row, h = dy * gamma.
    let (mut sum_h, mut sum_hx) = (0.0f32, 0.0f32);
    if geo.inner == 1 {
        let mut acc_h = [0.0f32; 8];
        let mut acc_hx = [0.0f32; 8];
        for (j, ((&v, &g), &w)) in x.iter().zip(dy).zip(gamma).enumerate() {
            let xh = (v - mean) * rstd;
            dgamma[j] += g * xh;
            dbeta[j] += g;
            acc_h[j % 8] += g * w;
            acc_hx[j % 8] += g * w * xh;
        }
        sum_h = acc_h.iter().sum();
        sum_hx = acc_hx.iter().sum();
    } else {
        for (c, (xrun, grun)) in x
            .chunks_exact(geo.inner)
            .zip(dy.chunks_exact(geo.inner))
            .enumerate()
        {
            let s_dy = lane_sum(grun, |g| g);
            let s_dyxh = rstd * centred_dot(grun, xrun, mean);
            dgamma[c] += s_dyxh;
            dbeta[c] += s_dy;
            sum_h += gamma[c] * s_dy;
            sum_hx += gamma[c] * s_dyxh;
        }
    }
    let Some(dx) = dx else { return };
    let n = x.len() as f32;
    let (mean_h, mean_hx) = (sum_h / n, sum_hx / n);
    if geo.inner == 1 {
        for (((o, &v), &g), &w) in dx.iter_mut().zip(x).zip(dy).zip(gamma) {
            let xh = (v - mean) * rstd;
            *o = rstd * (g * w - mean_h - xh * mean_hx);
        }
    } else {
        for (c, ((orun, xrun), grun)) in dx
            .chunks_exact_mut(geo.inner)
            .zip(x.chunks_exact(geo.inner))
            .zip(dy.chunks_exact(geo.inner))
            .enumerate()
        {
            let w = gamma[c];
            for ((o, &v), &g) in orun.iter_mut().zip(xrun).zip(grun) {
                let xh = (v - mean) * rstd;
                *o = rstd * (g * w - mean_h - xh * mean_hx);
            }
        }
    }
}

/// `sum(dy * (x - mean))` in eight lanes (centred before the product: no cancellation when the
/// mean is large against the spread).
#[inline(always)]
fn centred_dot(dy: &[f32], x: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut cd = dy.chunks_exact(8);
    let mut cx = x.chunks_exact(8);
    for (g, v) in (&mut cd).zip(&mut cx) {
        for k in 0..8 {
            acc[k] += g[k] * (v[k] - mean);
        }
    }
    let tail: f32 = cd
        .remainder()
        .iter()
        .zip(cx.remainder())
        .map(|(g, v)| g * (v - mean))
        .sum();
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::common::specialize::testing::{self, max_abs_diff, on_threads};
    use burn::backend::Autodiff;
    use burn::module::{Module, Param};
    use burn::nn::{GroupNormConfig, LayerNormConfig};
    use burn::tensor::ElementConversion;

    type A = Autodiff<Flex>;

    fn random<B: Backend, const D: usize>(shape: [usize; D], seed: u64) -> Tensor<B, D> {
        testing::random(shape, seed, 0.3, 1.7)
    }

    /// Randomised scale and shift so that their gradients and effect are not trivially 1 and 0.
    fn perturbed_layer_norm(d: usize) -> LayerNorm<A> {
        let mut norm = LayerNormConfig::new(d).init::<A>(&Default::default());
        norm.gamma = Param::from_tensor(random::<A, 1>([d], 7) + 1.0);
        norm.beta = Some(Param::from_tensor(random::<A, 1>([d], 8)));
        norm
    }

    fn perturbed_group_norm(groups: usize, channels: usize) -> GroupNorm<A> {
        let mut norm = GroupNormConfig::new(groups, channels).init::<A>(&Default::default());
        norm.gamma = Some(Param::from_tensor(random::<A, 1>([channels], 9) + 1.0));
        norm.beta = Some(Param::from_tensor(random::<A, 1>([channels], 10)));
        norm
    }

    #[test]
    fn epsilon_is_burns_default() {
        assert_eq!(LayerNormConfig::new(8).epsilon, LAYER_NORM_EPSILON);
    }

    #[test]
    fn layer_norm_matches_burn_forward_and_gradients() {
        // 37 rows of 70: a row length that is not a multiple of the lane width, and more rows
        // than one chunk at d = 700 below.
        for (rows, d) in [(37, 70), (50, 700), (3, 5)] {
            let norm = perturbed_layer_norm(d);
            // A transposed view: the fused path must read it in logical order.
            let x0 = random::<A, 2>([d, rows], 11).transpose().require_grad();
            let w = random::<A, 2>([rows, d], 12);
            let fused = layer_norm(&norm, x0.clone());
            let composed = norm.forward(x0.clone());
            assert!(max_abs_diff(fused.clone(), composed.clone()) < 1e-4);
            let gf = (fused * w.clone()).sum().backward();
            let gc = (composed * w).sum().backward();
            let dx = max_abs_diff(x0.grad(&gf).unwrap(), x0.grad(&gc).unwrap());
            let dg = max_abs_diff(norm.gamma.grad(&gf).unwrap(), norm.gamma.grad(&gc).unwrap());
            let beta = norm.beta.as_ref().unwrap();
            let db = max_abs_diff(beta.grad(&gf).unwrap(), beta.grad(&gc).unwrap());
            assert!(
                dx < 1e-3 && dg < 1e-3 && db < 1e-3,
                "{rows}x{d}: {dx} {dg} {db}"
            );
        }
    }

    #[test]
    fn layer_norm_of_a_constant_row_is_its_shift() {
        // Variance zero: the epsilon decides, and must be burn's.
        let norm = perturbed_layer_norm(16);
        let x = Tensor::<A, 2>::ones([4, 16], &Default::default()) * 3.0;
        let fused = layer_norm(&norm, x.clone());
        assert!(max_abs_diff(fused.clone(), norm.forward(x)) < 1e-5);
        let beta = norm
            .beta
            .as_ref()
            .unwrap()
            .val()
            .unsqueeze::<2>()
            .repeat_dim(0, 4);
        assert!(max_abs_diff(fused, beta) < 1e-5);
    }

    #[test]
    fn group_norm_matches_burn_forward_and_gradients() {
        // 1-D (the U-Net's [b, c, t]) and 2-D (the ResNet's [b, c, h, w]) feature maps, with
        // inner runs shorter and longer than a lane.
        let norm = perturbed_group_norm(4, 12);
        let x = random::<A, 3>([5, 12, 6], 13).require_grad();
        check_group_norm(&norm, x);
        let norm = perturbed_group_norm(8, 32);
        let x = random::<A, 4>([3, 32, 9, 11], 14).require_grad();
        check_group_norm(&norm, x);
    }

    fn check_group_norm<const D: usize>(norm: &GroupNorm<A>, x: Tensor<A, D>) {
        let w = random::<A, D>(x.dims(), 15);
        let fused = group_norm(norm, x.clone());
        let composed = norm.forward(x.clone());
        assert!(max_abs_diff(fused.clone(), composed.clone()) < 1e-4);
        let gf = (fused * w.clone()).sum().backward();
        let gc = (composed * w).sum().backward();
        let dx = max_abs_diff(x.grad(&gf).unwrap(), x.grad(&gc).unwrap());
        let (gamma, beta) = (norm.gamma.as_ref().unwrap(), norm.beta.as_ref().unwrap());
        let dg = max_abs_diff(gamma.grad(&gf).unwrap(), gamma.grad(&gc).unwrap());
        let db = max_abs_diff(beta.grad(&gf).unwrap(), beta.grad(&gc).unwrap());
        assert!(
            dx < 1e-3 && dg < 1e-3 && db < 1e-3,
            "{:?}: {dx} {dg} {db}",
            x.dims()
        );
    }

    /// The ReLU inside the kernels gives exactly the ReLU after them: output and every gradient,
    /// bit for bit, with a shift that sends about half the outputs below zero.
    #[test]
    fn fused_relu_is_the_relu_after_the_norm_bit_for_bit() {
        use burn::tensor::activation::relu;
        let bits = |t: Tensor<Flex, 1>| -> Vec<u32> {
            t.into_data()
                .to_vec::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        let flat = |t: Tensor<A, 2>| bits(t.inner().flatten(0, 1));
        let mut ln = perturbed_layer_norm(40);
        ln.beta = Some(Param::from_tensor(random::<A, 1>([40], 20) - 0.3));
        let x = random::<A, 2>([33, 40], 21).require_grad();
        let w = random::<A, 2>([33, 40], 22);
        let fused = layer_norm_relu(&ln, x.clone());
        let after = relu(layer_norm(&ln, x.clone()));
        assert_eq!(flat(fused.clone()), flat(after.clone()));
        let zeros = flat(fused.clone()).iter().filter(|&&b| b == 0).count();
        assert!(
            zeros > 33 * 40 / 5,
            "the test's ReLU cuts too little: {zeros} zeros"
        );
        let gf = (fused * w.clone()).sum().backward();
        let ga = (after * w).sum().backward();
        assert_eq!(
            bits(x.grad(&gf).unwrap().flatten(0, 1)),
            bits(x.grad(&ga).unwrap().flatten(0, 1))
        );
        let beta = ln.beta.as_ref().unwrap();
        assert_eq!(bits(beta.grad(&gf).unwrap()), bits(beta.grad(&ga).unwrap()));
        assert_eq!(
            bits(ln.gamma.grad(&gf).unwrap()),
            bits(ln.gamma.grad(&ga).unwrap())
        );

        let gn = perturbed_group_norm(4, 16);
        let x = random::<A, 4>([3, 16, 5, 7], 23).require_grad();
        let w = random::<A, 4>([3, 16, 5, 7], 24);
        let fused = group_norm_relu(&gn, x.clone());
        let after = relu(group_norm(&gn, x.clone()));
        let flat4 = |t: Tensor<A, 4>| bits(t.inner().flatten(0, 3));
        assert_eq!(flat4(fused.clone()), flat4(after.clone()));
        let gf = (fused * w.clone()).sum().backward();
        let ga = (after * w).sum().backward();
        let gx = |g| bits(x.grad(g).unwrap().flatten(0, 3));
        assert_eq!(gx(&gf), gx(&ga));
        let (gamma, beta) = (gn.gamma.as_ref().unwrap(), gn.beta.as_ref().unwrap());
        assert_eq!(
            bits(gamma.grad(&gf).unwrap()),
            bits(gamma.grad(&ga).unwrap())
        );
        assert_eq!(bits(beta.grad(&gf).unwrap()), bits(beta.grad(&ga).unwrap()));
        // Inference on the CPU backend takes the fused forward too.
        let gi = GroupNormConfig::new(2, 6).init::<Flex>(&Default::default());
        let xi = random::<Flex, 3>([3, 6, 10], 25);
        assert_eq!(
            bits(group_norm_relu(&gi, xi.clone()).flatten(0, 2)),
            bits(relu(group_norm(&gi, xi)).flatten(0, 2))
        );
    }

    #[test]
    fn group_norm_inference_on_flex_matches_burn() {
        let norm = GroupNormConfig::new(2, 6).init::<Flex>(&Default::default());
        let x = random::<Flex, 3>([3, 6, 10], 16);
        assert!(max_abs_diff(group_norm(&norm, x.clone()), norm.forward(x)) < 1e-5);
    }

    #[test]
    fn frozen_parameters_get_no_gradient_and_the_input_still_does() {
        // A module whose scale and shift do not require gradients (a frozen encoder).
        let norm = perturbed_layer_norm(9).no_grad();
        let x = random::<A, 2>([6, 9], 17).require_grad();
        let g = layer_norm(&norm, x.clone()).sum().backward();
        assert!(norm.gamma.grad(&g).is_none());
        let dx = x.grad(&g).unwrap();
        // d/dx of sum(layer_norm(x)) with gamma: sum over a row of dx is zero (a mean-free
        // direction), a property the composed gradient has too.
        let row_sums = dx.sum_dim(1).abs().max().into_scalar().elem::<f32>();
        assert!(row_sums < 1e-4, "{row_sums}");
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let norm = perturbed_group_norm(4, 64);
        let run = |threads: usize| {
            on_threads(threads, || {
                let x = random::<A, 3>([64, 64, 16], 18).require_grad();
                let w = random::<A, 3>([64, 64, 16], 19);
                let g = (group_norm(&norm, x.clone()) * w).sum().backward();
                let gamma = norm.gamma.as_ref().unwrap();
                (
                    x.grad(&g).unwrap().into_data(),
                    gamma.grad(&g).unwrap().into_data(),
                )
            })
        };
        assert_eq!(run(1), run(3));
    }
}
