//! `relu(x + bias + shift[group])` as one fused kernel each way on the CPU training backend.
//!
//! iDP3's point encoder ends every per-point layer with a bias and a ReLU, and each stage adds its
//! cloud's global feature to every point of the cloud. Composed from burn's operations that is,
//! per stage and on every point, a bias add, a copy of the global feature repeated per point,
//! an add and a ReLU forward (each a pass over a `[batch * points, channels]` tensor and a fresh
//! allocation), and the ReLU's mask, the add's and the repeat's gradients backward. Here it is
//! one autodiff node: the forward reads the matrix product once and writes the activation once;
//! the backward masks the gradient and sums the bias and shift gradients in the same sweep.
//!
//! The forward is bit-identical to the composed `relu((x + bias) + shift)`, so trained
//! checkpoints evaluate exactly as before; the gradient sums run in another order than burn's,
//! so training is not bit-identical to the composed path (but is deterministic: rows are split
//! into fixed blocks whatever the thread count, and partial sums are added in block order).
//!
//! Every other backend (the GPU ones) runs burn's operations (`specialize`).

use burn::backend::Flex;
use burn::tensor::activation::relu;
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

/// Rows per block are about this many elements, and never cross a group.
const BLOCK_ELEMS: usize = 16 * 1024;

/// `relu((x + bias) + shift[r / (rows / groups)])` for `x` of shape `[rows, h]`, `bias` `[h]` and
/// `shift` `[groups, h]` (`groups` divides `rows`): a linear layer's ReLU output, with one
/// shift row shared by each consecutive block of rows (a cloud's global feature, added to each
/// of its points). Without `shift`, `relu(x + bias)`.
pub fn bias_relu<B: Backend>(
    x: Tensor<B, 2>,
    bias: Tensor<B, 1>,
    shift: Option<Tensor<B, 2>>,
) -> Tensor<B, 2> {
    let [rows, h] = x.dims();
    let fused = x.dtype() == DType::F32
        && bias.dims() == [h]
        && shift.as_ref().is_none_or(|s| {
            let [g, sh] = s.dims();
            sh == h && g > 0 && rows.is_multiple_of(g)
        });
    if fused && is::<B, CpuAutodiff>() {
        let device = x.device();
        let shift = shift.unwrap_or_else(|| Tensor::zeros([1, h], &device));
        let out = tracked(
            primitive::<CpuAutodiff, _, 2>(x),
            primitive::<CpuAutodiff, _, 1>(bias),
            primitive::<CpuAutodiff, _, 2>(shift),
        );
        return tensor::<CpuAutodiff, _, 2>(out);
    }
    if fused && is::<B, Flex>() {
        let device = x.device();
        let shift = shift.unwrap_or_else(|| Tensor::zeros([1, h], &device));
        let out = forward(
            primitive::<Flex, _, 2>(x),
            &primitive::<Flex, _, 1>(bias),
            &primitive::<Flex, _, 2>(shift),
        );
        return tensor::<Flex, _, 2>(out);
    }
    composed(x, bias, shift)
}

/// The same map from burn's operations (the other backends, and the reference in `tests`).
pub fn composed<B: Backend>(
    x: Tensor<B, 2>,
    bias: Tensor<B, 1>,
    shift: Option<Tensor<B, 2>>,
) -> Tensor<B, 2> {
    let [rows, h] = x.dims();
    let y = x + bias.unsqueeze::<2>();
    match shift {
        Some(s) => {
            let g = s.dims()[0];
            relu((y.reshape([g, rows / g, h]) + s.unsqueeze_dim::<3>(1)).reshape([rows, h]))
        }
        None => relu(y),
    }
}

/// One parallel task's rows: `[start, end)`, all in group `group`.
#[derive(Clone, Copy, Debug)]
struct Block {
    start: usize,
    end: usize,
    group: usize,
}

/// Blocks of about `BLOCK_ELEMS` elements inside each group, in row order. Fixed by the shapes
/// alone, so every sum over them runs in the same order on any number of threads.
fn blocks(rows: usize, h: usize, groups: usize) -> Vec<Block> {
    let per_group = rows / groups;
    let block_rows = (BLOCK_ELEMS / h.max(1)).clamp(1, per_group.max(1));
    let mut out = Vec::new();
    for group in 0..groups {
        let (g0, g1) = (group * per_group, (group + 1) * per_group);
        let mut start = g0;
        while start < g1 {
            let end = (start + block_rows).min(g1);
            out.push(Block { start, end, group });
            start = end;
        }
    }
    out
}

/// `data` (`rows * h` elements) cut into the blocks' rows.
fn split_blocks<'a>(mut data: &'a mut [f32], blocks: &[Block], h: usize) -> Vec<&'a mut [f32]> {
    let mut parts = Vec::with_capacity(blocks.len());
    for b in blocks {
        let (part, rest) = data.split_at_mut((b.end - b.start) * h);
        parts.push(part);
        data = rest;
    }
    parts
}

/// `t` contiguous and, where nothing else holds its buffer, writable in place (a copy otherwise).
fn owned_contiguous(t: FlexTensor) -> FlexTensor {
    let c = t.to_contiguous();
    drop(t);
    c
}

/// The fused forward, written over the matrix product `x` (whose buffer is usually this op's
/// alone: no allocation).
fn forward(x: FlexTensor, bias: &FlexTensor, shift: &FlexTensor) -> FlexTensor {
    let (bias, shift) = (bias.to_contiguous(), shift.to_contiguous());
    let (bs, ss): (&[f32], &[f32]) = (bias.storage(), shift.storage());
    let h = bs.len();
    let groups = ss.len() / h.max(1);
    let mut out = owned_contiguous(x);
    let os: &mut [f32] = out.storage_mut();
    let rows = os.len().checked_div(h).unwrap_or(0);
    if rows > 0 {
        let blocks = blocks(rows, h, groups);
        split_blocks(os, &blocks, h)
            .into_par_iter()
            .zip(blocks.par_iter())
            .for_each(|(o, b)| {
                let s = &ss[b.group * h..][..h];
                for row in o.chunks_exact_mut(h) {
                    for ((o, &bv), &sv) in row.iter_mut().zip(bs).zip(s) {
                        // The composed path's roundings and ReLU, bit for bit.
                        *o = ((*o + bv) + sv).max(0.0);
                    }
                }
            });
    }
    out
}

/// The gradients of [`forward`] from its output `out` and the output gradient `grad`.
struct Grads {
    dx: FlexTensor,
    dbias: FlexTensor,
    dshift: FlexTensor,
}

/// The input gradient is the output gradient masked in place; the bias and shift gradients are
/// its column sums, over all rows and over each group's.
fn backward(out: &FlexTensor, grad: FlexTensor, groups: usize) -> Grads {
    let out = out.to_contiguous();
    let shape = out.layout().shape().clone();
    let (rows, h) = (shape[0], shape[1]);
    let os: &[f32] = out.storage();
    let mut dx = owned_contiguous(grad);
    let blocks = blocks(rows, h, groups);
    // Each block masks its rows and sums them per channel.
    let partials: Vec<Vec<f32>> = split_blocks(dx.storage_mut(), &blocks, h)
        .into_par_iter()
        .zip(blocks.par_iter())
        .map(|(d, b)| {
            let mut acc = vec![0.0f32; h];
            for (drow, orow) in d
                .chunks_exact_mut(h)
                .zip(os[b.start * h..b.end * h].chunks_exact(h))
            {
                for ((d, &o), a) in drow.iter_mut().zip(orow).zip(&mut acc) {
                    // burn's ReLU backward: the gradient where the output is positive.
                    *d = if o > 0.0 { *d } else { 0.0 };
                    *a += *d;
                }
            }
            acc
        })
        .collect();
    let mut dbias = vec![0.0f32; h];
    let mut dshift = vec![0.0f32; groups * h];
    for (p, b) in partials.iter().zip(&blocks) {
        for ((db, ds), &v) in dbias.iter_mut().zip(&mut dshift[b.group * h..][..h]).zip(p) {
            *db += v;
            *ds += v;
        }
    }
    Grads {
        dx,
        dbias: flex_tensor(dbias, [h]),
        dshift: flex_tensor(dshift, [groups, h]),
    }
}

/// The autodiff node: the output (its sign is the ReLU's mask) and the number of shift rows.
#[derive(Debug)]
struct BiasReluBackward;

impl Backward<Flex, 3> for BiasReluBackward {
    type State = (FlexTensor, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_bias, node_shift] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (out, groups) = ops.state;
        let g = backward(&out, grad, groups);
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, g.dx);
        }
        if let Some(node) = node_bias {
            grads.register::<Flex>(node.id, g.dbias);
        }
        if let Some(node) = node_shift {
            grads.register::<Flex>(node.id, g.dshift);
        }
    }
}

fn tracked(
    x: FloatTensor<CpuAutodiff>,
    bias: FloatTensor<CpuAutodiff>,
    shift: FloatTensor<CpuAutodiff>,
) -> FloatTensor<CpuAutodiff> {
    let groups = shift.primitive.layout().shape()[0];
    let node_x = x.node.clone();
    let out = forward(x.primitive, &bias.primitive, &shift.primitive);
    match BiasReluBackward
        .prepare::<NoCheckpointing>([node_x, bias.node.clone(), shift.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((out.clone(), groups), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

#[cfg(test)]
mod tests {
    use super::super::specialize::testing::{max_abs_diff, on_threads, random};
    use super::*;

    type Ad = CpuAutodiff;

    /// Output and gradients of `f` on seeded inputs (x, bias, shift), with a sum of the output
    /// weighted by a fixed random tensor as the loss.
    #[allow(clippy::type_complexity)]
    fn run(
        f: fn(Tensor<Ad, 2>, Tensor<Ad, 1>, Option<Tensor<Ad, 2>>) -> Tensor<Ad, 2>,
        rows: usize,
        h: usize,
        groups: Option<usize>,
    ) -> (
        Tensor<Flex, 2>,
        Tensor<Flex, 2>,
        Tensor<Flex, 1>,
        Option<Tensor<Flex, 2>>,
    ) {
        let x = random::<Ad, 2>([rows, h], 1, 0.0, 1.0).require_grad();
        let bias = random::<Ad, 1>([h], 2, 0.1, 0.5).require_grad();
        let shift = groups.map(|g| random::<Ad, 2>([g, h], 3, -0.1, 0.5).require_grad());
        let weights = random::<Ad, 2>([rows, h], 4, 0.0, 1.0);
        let out = f(x.clone(), bias.clone(), shift.clone());
        let grads = (out.clone() * weights).sum().backward();
        (
            out.inner(),
            x.grad(&grads).unwrap(),
            bias.grad(&grads).unwrap(),
            shift.map(|s| s.grad(&grads).unwrap()),
        )
    }

    #[test]
    fn fused_forward_is_the_composed_one_bit_for_bit_and_gradients_agree() {
        for (rows, h, groups) in [
            (4096, 64, Some(4)),
            (300, 24, None),
            (2048, 16, Some(2048)),
            (7, 3, Some(7)),
        ] {
            let (o1, dx1, db1, ds1) = run(bias_relu, rows, h, groups);
            let (o2, dx2, db2, ds2) = run(composed, rows, h, groups);
            assert_eq!(o1.to_data(), o2.to_data(), "forward {rows}x{h}");
            assert_eq!(dx1.to_data(), dx2.to_data(), "masked gradient {rows}x{h}");
            assert!(max_abs_diff(db1, db2) < 1e-3, "bias gradient {rows}x{h}");
            if let (Some(a), Some(b)) = (ds1, ds2) {
                assert!(max_abs_diff(a, b) < 1e-3, "shift gradient {rows}x{h}");
            }
        }
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let one = on_threads(1, || run(bias_relu, 4096, 64, Some(8)));
        let four = on_threads(4, || run(bias_relu, 4096, 64, Some(8)));
        assert_eq!(one.2.to_data(), four.2.to_data());
        assert_eq!(one.3.unwrap().to_data(), four.3.unwrap().to_data());
    }

    /// Negative inputs are cut to 0 and pass no gradient: a case that must be all zeros.
    #[test]
    fn negative_preactivations_give_zero_output_and_gradient() {
        let x = Tensor::<Ad, 2>::full([8, 4], -5.0, &Default::default()).require_grad();
        let bias = Tensor::<Ad, 1>::full([4], 1.0, &Default::default()).require_grad();
        let out = bias_relu(x.clone(), bias.clone(), None);
        let grads = out.clone().sum().backward();
        assert_eq!(out.inner().sum().into_scalar(), 0.0);
        assert_eq!(x.grad(&grads).unwrap().abs().sum().into_scalar(), 0.0);
        assert_eq!(bias.grad(&grads).unwrap().abs().sum().into_scalar(), 0.0);
    }
}
