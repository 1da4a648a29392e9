//! The U-Net's transposed 1-D convolutions (its up-sampling) as one fused autodiff node on the
//! CPU backends.
//!
//! `conv::conv_transpose1d` composes one from burn's operations: a GEMM gives every (output
//! channel, tap) pair for every input position, and each output phase is a sum of shifted,
//! zero-padded tap rows, stacked, interleaved and cropped. Under autodiff the backward of that is
//! an input-sized zero tensor per tap and per crop with a slice written, and copies of strided
//! views. Here the GEMM is the same call, the overlap-add is one pass, and the backward spreads
//! the output gradient back onto the tap rows in one pass before the same two GEMMs.
//!
//! Each call is bit for bit the composed path's, forward and backward: the overlap-add adds each
//! phase's taps in the same order with the same `+0` for a tap outside the input, the bias
//! gradient is burn's own `sum_dim` of the same view, and a tap-row gradient is `v + 0`
//! wherever burn's accumulation of the taps' zero-padded slices adds one (it turns `-0` into
//! `+0`). `tests` compare both paths with `to_bits`.

use burn::backend::Flex;
use burn::nn::conv::ConvTranspose1d;
use burn::tensor::backend::Backend;
use burn::tensor::ops::{FloatTensor, FloatTensorOps};
use burn::tensor::{DType, Shape, Tensor};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::specialize::{flex_tensor, is, primitive, tensor, CpuAutodiff};

/// The sizes of one call.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    batch: usize,
    c_in: usize,
    length: usize,
    c_out: usize,
    taps: usize,
    stride: usize,
    pad: usize,
    out_len: usize,
}

impl Geometry {
    /// Columns of the GEMM: every input position of the batch.
    fn columns(&self) -> usize {
        self.batch * self.length
    }

    /// The input position tap `k` brings to output `q`, if any: output `q` is full-output
    /// position `q + pad`, which tap `k` of input `j` reaches when `j * stride + k` equals it.
    fn input_for(&self, q: usize, k: usize) -> Option<usize> {
        let f = (q + self.pad).checked_sub(k)?;
        (f.is_multiple_of(self.stride) && f / self.stride < self.length).then_some(f / self.stride)
    }
}

/// `conv`'s forward on `x` (`[batch, c_in, length]`) as one node on the CPU backends for f32;
/// otherwise `x` comes back. The caller has checked that the GEMM path covers `conv`
/// (`conv::transposed_gemm_covers`).
pub(super) fn fused<B: Backend>(
    conv: &ConvTranspose1d<B>,
    x: Tensor<B, 3>,
) -> Result<Tensor<B, 3>, Tensor<B, 3>> {
    let weight = conv.weight.val();
    let bias = conv.bias.as_ref().map(|b| b.val());
    let [batch, c_in, length] = x.dims();
    let [w_in, c_out, taps] = weight.dims();
    let (stride, pad) = (conv.stride, conv.padding);
    let full = length.saturating_sub(1) * stride + taps;
    let cpu = is::<B, CpuAutodiff>() || is::<B, Flex>();
    let f32s = x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && bias.as_ref().is_none_or(|b| b.dtype() == DType::F32);
    if !cpu
        || !f32s
        || w_in != c_in
        || batch * c_in * c_out * taps * length == 0
        || stride == 0
        || full <= 2 * pad
    {
        return Err(x);
    }
    let g = Geometry {
        batch,
        c_in,
        length,
        c_out,
        taps,
        stride,
        pad,
        out_len: full - 2 * pad,
    };
    if is::<B, Flex>() {
        let b = bias.map(primitive::<Flex, _, 1>);
        let (y, _) = forward(
            &primitive::<Flex, _, 3>(x),
            &primitive::<Flex, _, 3>(weight),
            b.as_ref(),
            &g,
        );
        return Ok(tensor::<Flex, _, 3>(y));
    }
    let x = primitive::<CpuAutodiff, _, 3>(x);
    let w = primitive::<CpuAutodiff, _, 3>(weight);
    let y = match bias.map(primitive::<CpuAutodiff, _, 1>) {
        Some(b) => tracked([x, w, b], g),
        None => tracked([x, w], g),
    };
    Ok(tensor::<CpuAutodiff, _, 3>(y))
}

fn matmul(a: FlexTensor, b: FlexTensor) -> FlexTensor {
    <Flex as FloatTensorOps<Flex>>::float_matmul(a, b)
}

/// The weights as `[c_in, c_out * taps]` (their own memory order).
fn weight_matrix(w: &FlexTensor, g: &Geometry) -> FlexTensor {
    w.to_contiguous()
        .reshape(Shape::from(vec![g.c_in, g.c_out * g.taps]))
}

/// The output `[batch, c_out, out_len]` and the input as the GEMM's `[c_in, batch * length]`
/// (kept for the weight gradient).
fn forward(
    x: &FlexTensor,
    w: &FlexTensor,
    bias: Option<&FlexTensor>,
    g: &Geometry,
) -> (FlexTensor, FlexTensor) {
    let x = x.to_contiguous();
    let xs: &[f32] = x.storage();
    let (n, l) = (g.columns(), g.length);
    let mut xm = vec![0.0f32; xs.len()];
    xm.par_chunks_mut(n).enumerate().for_each(|(c, row)| {
        for (b, dst) in row.chunks_exact_mut(l).enumerate() {
            dst.copy_from_slice(&xs[(b * g.c_in + c) * l..][..l]);
        }
    });
    let xm = flex_tensor(xm, [g.c_in, n]);
    // [c_out * taps, b * l]: row `o * taps + k` is tap `k` of output channel `o`.
    let taps_out = matmul(weight_matrix(w, g).transpose(0, 1), xm.clone()).to_contiguous();
    let t: &[f32] = taps_out.storage();
    let bias = bias.map(FlexTensor::to_contiguous);
    let bias: Option<&[f32]> = bias.as_ref().map(|b| b.storage());
    let mut y = vec![0.0f32; g.batch * g.c_out * g.out_len];
    y.par_chunks_mut(g.out_len)
        .enumerate()
        .for_each(|(bo, dst)| {
            let (b, o) = (bo / g.c_out, bo % g.c_out);
            for (q, d) in dst.iter_mut().enumerate() {
                let phase = (q + g.pad) % g.stride;
                let term = |k: usize| {
                    g.input_for(q, k)
                        .map_or(0.0, |j| t[(o * g.taps + k) * n + b * l + j])
                };
                // The phase's taps in order, as the composed sum adds their padded rows.
                let mut sum = if phase < g.taps { term(phase) } else { 0.0 };
                for k in (phase + g.stride..g.taps).step_by(g.stride) {
                    sum += term(k);
                }
                *d = match bias {
                    Some(bias) => sum + bias[o],
                    None => sum,
                };
            }
        });
    (flex_tensor(y, [g.batch, g.c_out, g.out_len]), xm)
}

/// The autodiff node: the input as the GEMM's matrix, the weights and the sizes.
#[derive(Debug)]
struct ConvTranspose1dBackward;

impl<const N: usize> Backward<Flex, N> for ConvTranspose1dBackward {
    type State = (FlexTensor, FlexTensor, Geometry);

    fn backward(
        self,
        ops: Ops<Self::State, N>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (xm, w, g) = ops.state;
        if let Some(Some(node)) = ops.parents.get(2) {
            // burn's broadcast backward of `out + bias[c_out, 1, 1]` on `[c_out, b, out]`.
            let view = dy.transpose(0, 1);
            let db = <Flex as FloatTensorOps<Flex>>::float_sum_dim(view, 1);
            let db = <Flex as FloatTensorOps<Flex>>::float_sum_dim(db, 2);
            grads.register::<Flex>(node.id, db.reshape(Shape::from(vec![g.c_out])));
        }
        let (node_x, node_w) = (&ops.parents[0], &ops.parents[1]);
        if node_x.is_none() && node_w.is_none() {
            return;
        }
        let dt = tap_gradient(&dy, &g);
        if let Some(node) = node_w {
            let dw = matmul(dt.clone(), xm.transpose(0, 1))
                .transpose(0, 1)
                .to_contiguous()
                .reshape(Shape::from(vec![g.c_in, g.c_out, g.taps]));
            grads.register::<Flex>(node.id, dw);
        }
        if let Some(node) = node_x {
            let dxm = matmul(weight_matrix(&w, &g), dt).to_contiguous();
            let d: &[f32] = dxm.storage();
            let (n, l) = (g.columns(), g.length);
            let mut dx = vec![0.0f32; g.batch * g.c_in * l];
            dx.par_chunks_mut(l).enumerate().for_each(|(bc, dst)| {
                let (b, c) = (bc / g.c_in, bc % g.c_in);
                dst.copy_from_slice(&d[c * n + b * l..][..l]);
            });
            grads.register::<Flex>(node.id, flex_tensor(dx, [g.batch, g.c_in, l]));
        }
    }
}

/// The gradient of the GEMM's `[c_out * taps, b * l]` output: each tap row's entry is the output
/// gradient where that tap lands inside the crop, else `+0`; with two or more taps burn adds the
/// taps' zero-padded slices, so every entry has had a `+0` added.
fn tap_gradient(dy: &FlexTensor, g: &Geometry) -> FlexTensor {
    let d: &[f32] = dy.storage();
    let (n, l) = (g.columns(), g.length);
    let added = g.taps >= 2;
    let mut dt = vec![0.0f32; g.c_out * g.taps * n];
    dt.par_chunks_mut(n).enumerate().for_each(|(ok, row)| {
        let (o, k) = (ok / g.taps, ok % g.taps);
        for b in 0..g.batch {
            for (j, v) in row[b * l..][..l].iter_mut().enumerate() {
                let q = (j * g.stride + k)
                    .checked_sub(g.pad)
                    .filter(|&q| q < g.out_len);
                let value = q.map_or(0.0, |q| d[(b * g.c_out + o) * g.out_len + q]);
                *v = if added { value + 0.0 } else { value };
            }
        }
    });
    flex_tensor(dt, [g.c_out * g.taps, n])
}

/// `inputs`: the input, the weight and (if present) the bias.
fn tracked<const N: usize>(
    inputs: [FloatTensor<CpuAutodiff>; N],
    g: Geometry,
) -> FloatTensor<CpuAutodiff> {
    let bias = inputs.get(2).map(|t| t.primitive.clone());
    let w = inputs[1].primitive.clone();
    let (y, xm) = forward(&inputs[0].primitive, &w, bias.as_ref(), &g);
    let nodes = inputs.each_ref().map(|t| t.node.clone());
    match ConvTranspose1dBackward
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((xm, w, g), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv::{conv_transpose1d, conv_transpose1d_composed};
    use super::super::specialize::testing::{bits, on_threads, random};
    use super::*;
    use burn::nn::conv::ConvTranspose1dConfig;

    type Ad = CpuAutodiff;

    fn layer(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: bool,
    ) -> ConvTranspose1d<Ad> {
        Ad::seed(&Default::default(), 41);
        ConvTranspose1dConfig::new([c_in, c_out], k)
            .with_stride(stride)
            .with_padding(pad)
            .with_bias(bias)
            .init(&Default::default())
    }

    /// Output and every gradient of `f` on a random input.
    fn run(
        f: fn(&ConvTranspose1d<Ad>, Tensor<Ad, 3>) -> Tensor<Ad, 3>,
        conv: &ConvTranspose1d<Ad>,
        dims: [usize; 3],
    ) -> Vec<Vec<u32>> {
        let x = random::<Ad, 3>(dims, 42, 0.0, 1.0).require_grad();
        let y = f(conv, x.clone());
        let weights = random::<Ad, 3>(y.dims(), 43, 0.0, 1.0);
        let grads = (y.clone() * weights).sum().backward();
        let mut out = vec![
            bits(y.inner().into_data()),
            bits(x.grad(&grads).unwrap().into_data()),
            bits(conv.weight.grad(&grads).unwrap().into_data()),
        ];
        if let Some(b) = &conv.bias {
            out.push(bits(b.grad(&grads).unwrap().into_data()));
        }
        out
    }

    #[test]
    fn bit_for_bit_the_composed_transposed_convolution() {
        // The U-Net's up-sampling (kernel 4, stride 2, padding 1), odd lengths, a stride of 3,
        // no padding, one tap, no bias.
        for (c_in, c_out, k, stride, pad, length, bias) in [
            (8, 8, 4, 2, 1, 4, true),
            (8, 5, 4, 2, 1, 7, true),
            (6, 4, 3, 1, 1, 5, true),
            (6, 4, 5, 3, 0, 5, true),
            (4, 3, 1, 2, 0, 6, true),
            (5, 6, 4, 2, 1, 8, false),
        ] {
            let conv = layer(c_in, c_out, k, stride, pad, bias);
            for batch in [1, 5] {
                let dims = [batch, c_in, length];
                let fused = run(conv_transpose1d, &conv, dims);
                let composed = run(conv_transpose1d_composed, &conv, dims);
                for (i, (a, b)) in fused.iter().zip(&composed).enumerate() {
                    assert!(
                        a == b,
                        "k{k} s{stride} p{pad} l{length} b{batch}: output/gradient {i}"
                    );
                }
            }
        }
    }

    #[test]
    fn inference_on_flex_is_the_composed_forward() {
        Flex::seed(&Default::default(), 44);
        let conv = ConvTranspose1dConfig::new([6, 4], 4)
            .with_stride(2)
            .with_padding(1)
            .init::<Flex>(&Default::default());
        let x = random::<Flex, 3>([3, 6, 8], 45, 0.0, 1.0);
        assert_eq!(
            bits(conv_transpose1d(&conv, x.clone()).into_data()),
            bits(conv_transpose1d_composed(&conv, x).into_data())
        );
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let conv = layer(16, 16, 4, 2, 1, true);
        let grads = |threads| on_threads(threads, || run(conv_transpose1d, &conv, [8, 16, 8]));
        assert_eq!(grads(1), grads(3));
    }
}
