//! The U-Net's 1-D convolutions as one fused autodiff node on the CPU backends.
//!
//! `conv::conv1d_concat` builds a convolution from burn's generic operations (a pad, one narrow
//! per tap, a stack, a GEMM, a bias add and a layout copy), which every backend runs. Under
//! burn's autodiff on the CPU, each of those is a graph node, and the backward pays for the
//! plumbing: every tap's narrow returns an input-sized zero tensor with its slice written
//! (`slice_write_impl`), the taps' gradients are summed one tensor at a time, and the strided
//! gradients of the transposes are copied by reshape backwards (`to_contiguous`: 5.1 % of a
//! 1024-point iDP3 training step by `perf`). Here the whole convolution is one node: the forward
//! unfolds the input once into the same matrix and runs the same GEMM; the backward runs the same
//! two GEMMs and folds the column gradient back onto the input in one pass.
//!
//! Each convolution is bit for bit the composed path's, forward and backward: the GEMMs are
//! called on the same operands in the same orientation (`conv::TRANSPOSED_MIN_COLUMNS`), the
//! bias gradient is burn's own `sum_dim` of the same matrix, and the fold adds each input
//! position's taps in the order burn's autodiff accumulates them (the last tap first, a `+0` for
//! a tap that does not reach it). `tests` compare both paths with `to_bits`. A whole network's
//! gradients can still differ in the last bits: burn sums the gradients of a tensor with three
//! or more consumers (the U-Net's conditioning feeds every block) in the order its tape visits
//! them, breadth first from the loss, and one node in place of a dozen changes that order.
//!
//! Every other backend (the GPU ones), and other element types, run the composed path.

use burn::backend::Flex;
use burn::nn::conv::Conv1d;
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

/// The sizes of one convolution call.
#[derive(Clone, Debug)]
struct Geometry {
    batch: usize,
    /// Channels of each input part, in concatenation order.
    parts: Vec<usize>,
    c_in: usize,
    length: usize,
    c_out: usize,
    taps: usize,
    stride: usize,
    /// Zeros before the input (those after it only bound the output length).
    pad_left: usize,
    out_len: usize,
    /// The product as `[columns, c_out]` (`colsᵀ Wᵀ`) rather than `[c_out, columns]`.
    transposed: bool,
}

impl Geometry {
    /// Rows of the unfolded matrix: one per (input channel, tap), the weights' own order.
    fn rows(&self) -> usize {
        self.c_in * self.taps
    }

    /// Columns of the unfolded matrix: every output position of the batch.
    fn columns(&self) -> usize {
        self.batch * self.out_len
    }

    /// The part holding global input channel `c`, its first channel, and its width.
    fn part_of(&self, c: usize) -> (usize, usize, usize) {
        let mut first = 0;
        for (p, &width) in self.parts.iter().enumerate() {
            if c < first + width {
                return (p, first, width);
            }
            first += width;
        }
        unreachable!("channel {c} of {}", self.c_in)
    }

    /// The outputs `lo..hi` whose input under tap `t` lies inside the sequence: output `o` reads
    /// position `o * stride + t - pad_left`.
    fn valid_outputs(&self, t: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.pad_left);
        let lo = p.saturating_sub(t).div_ceil(s);
        let hi = if self.length + p > t {
            (self.length + p - t).div_ceil(s).min(self.out_len)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// The output that reads input position `pos` under tap `t`, if any.
    fn output_reading(&self, pos: usize, t: usize) -> Option<usize> {
        let shifted = (pos + self.pad_left).checked_sub(t)?;
        (shifted.is_multiple_of(self.stride) && shifted / self.stride < self.out_len)
            .then_some(shifted / self.stride)
    }
}

/// `conv`'s forward on the channel-concatenation of `parts` (`[batch, c_i, length]` each) as one
/// node, when the backend is a CPU one and everything is f32; otherwise `parts` come back.
/// `pad`: the explicit padding, left and right (the caller has checked dilation and groups).
pub(super) fn fused<B: Backend>(
    conv: &Conv1d<B>,
    parts: Vec<Tensor<B, 3>>,
    pad: (usize, usize),
    transposed_from: usize,
) -> Result<Tensor<B, 3>, Vec<Tensor<B, 3>>> {
    let cpu = is::<B, CpuAutodiff>() || is::<B, Flex>();
    let weight = conv.weight.val();
    let bias = conv.bias.as_ref().map(|b| b.val());
    let all_f32 = parts.iter().all(|p| p.dtype() == DType::F32)
        && weight.dtype() == DType::F32
        && bias.as_ref().is_none_or(|b| b.dtype() == DType::F32);
    let Some(g) = geometry(&parts, &weight.dims(), conv.stride, pad, transposed_from) else {
        return Err(parts);
    };
    // Parts, weight and bias are the node's parents: 2 to 4 of them.
    let inputs = parts.len() + 1 + usize::from(bias.is_some());
    if !cpu || !all_f32 || !(2..=4).contains(&inputs) {
        return Err(parts);
    }
    if is::<B, Flex>() {
        let xs: Vec<FlexTensor> = parts.into_iter().map(primitive::<Flex, _, 3>).collect();
        let w = primitive::<Flex, _, 3>(weight);
        let b = bias.map(primitive::<Flex, _, 1>);
        let (y, _) = forward(&xs, &w, b.as_ref(), &g);
        return Ok(tensor::<Flex, _, 3>(y));
    }
    let mut all: Vec<FloatTensor<CpuAutodiff>> = parts
        .into_iter()
        .map(primitive::<CpuAutodiff, _, 3>)
        .collect();
    all.push(primitive::<CpuAutodiff, _, 3>(weight));
    all.extend(bias.map(primitive::<CpuAutodiff, _, 1>));
    let y = match inputs {
        2 => tracked::<2>(array(all), g),
        3 => tracked::<3>(array(all), g),
        _ => tracked::<4>(array(all), g),
    };
    Ok(tensor::<CpuAutodiff, _, 3>(y))
}

fn array<T, const N: usize>(v: Vec<T>) -> [T; N] {
    match v.try_into() {
        Ok(a) => a,
        Err(_) => unreachable!("the caller counted {N} inputs"),
    }
}

/// `None` where the parts disagree with each other or the weight, or the kernel is longer than
/// the padded input (the composed path reports those as burn does).
fn geometry(
    parts: &[Tensor<impl Backend, 3>],
    weight: &[usize; 3],
    stride: usize,
    pad: (usize, usize),
    transposed_from: usize,
) -> Option<Geometry> {
    let [batch, _, length] = parts.first()?.dims();
    if parts
        .iter()
        .any(|p| p.dims()[0] != batch || p.dims()[2] != length || p.dims()[1] == 0)
    {
        return None;
    }
    let widths: Vec<usize> = parts.iter().map(|p| p.dims()[1]).collect();
    let c_in: usize = widths.iter().sum();
    let [c_out, w_in, taps] = *weight;
    let padded = length + pad.0 + pad.1;
    if w_in != c_in || batch == 0 || c_out == 0 || taps == 0 || stride == 0 || padded < taps {
        return None;
    }
    let out_len = (padded - taps) / stride + 1;
    Some(Geometry {
        batch,
        parts: widths,
        c_in,
        length,
        c_out,
        taps,
        stride,
        pad_left: pad.0,
        out_len,
        transposed: batch * out_len >= transposed_from,
    })
}

/// `[c_in * taps, batch * out_len]`: row `c * taps + t` holds, for every output, the input
/// position tap `t` of channel `c` reads (zero in the padding).
fn unfold(parts: &[&[f32]], g: &Geometry) -> Vec<f32> {
    let n = g.columns();
    let mut cols = vec![0.0f32; g.rows() * n];
    cols.par_chunks_mut(n).enumerate().for_each(|(r, row)| {
        let (c, t) = (r / g.taps, r % g.taps);
        let (p, first, width) = g.part_of(c);
        let (lo, hi) = g.valid_outputs(t);
        if lo == hi {
            return;
        }
        let start = lo * g.stride + t - g.pad_left;
        for b in 0..g.batch {
            let src = &parts[p][(b * width + c - first) * g.length..][..g.length];
            let dst = &mut row[b * g.out_len..][lo..hi];
            if g.stride == 1 {
                dst.copy_from_slice(&src[start..start + (hi - lo)]);
            } else {
                for (d, s) in dst.iter_mut().zip(src[start..].iter().step_by(g.stride)) {
                    *d = *s;
                }
            }
        }
    });
    cols
}

/// The adjoint of [`unfold`] for part `p`: each input position's taps summed from the last to
/// the first, a `+0` for a tap that does not read it, as burn's autodiff sums the taps'
/// zero-padded slices.
/// `dcols(r, j)` is the gradient of row `r`, column `j` of the unfolded matrix.
fn fold(dcols: &[f32], (row_step, col_step): (usize, usize), g: &Geometry, p: usize) -> Vec<f32> {
    let width = g.parts[p];
    let first: usize = g.parts[..p].iter().sum();
    let at = |r: usize, j: usize| dcols[r * row_step + j * col_step];
    let mut dx = vec![0.0f32; g.batch * width * g.length];
    dx.par_chunks_mut(g.length)
        .enumerate()
        .for_each(|(bc, plane)| {
            let (b, c) = (bc / width, first + bc % width);
            for (pos, d) in plane.iter_mut().enumerate() {
                let term = |t: usize| {
                    g.output_reading(pos, t)
                        .map_or(0.0, |o| at(c * g.taps + t, b * g.out_len + o))
                };
                let mut sum = term(g.taps - 1);
                for t in (0..g.taps - 1).rev() {
                    sum += term(t);
                }
                *d = sum;
            }
        });
    dx
}

fn matmul(a: FlexTensor, b: FlexTensor) -> FlexTensor {
    <Flex as FloatTensorOps<Flex>>::float_matmul(a, b)
}

/// The weights as the GEMM's `[c_out, c_in * taps]` matrix (their own memory order).
fn weight_matrix(w: &FlexTensor, g: &Geometry) -> FlexTensor {
    w.to_contiguous()
        .reshape(Shape::from(vec![g.c_out, g.rows()]))
}

/// The output `[batch, c_out, out_len]` and the unfolded input (kept for the weight gradient).
fn forward(
    parts: &[FlexTensor],
    w: &FlexTensor,
    bias: Option<&FlexTensor>,
    g: &Geometry,
) -> (FlexTensor, FlexTensor) {
    let parts: Vec<FlexTensor> = parts.iter().map(FlexTensor::to_contiguous).collect();
    let slices: Vec<&[f32]> = parts.iter().map(|p| p.storage()).collect();
    let (rows, n) = (g.rows(), g.columns());
    let cols = flex_tensor(unfold(&slices, g), [rows, n]);
    let wm = weight_matrix(w, g);
    let product = if g.transposed {
        matmul(cols.transpose(0, 1), wm.transpose(0, 1))
    } else {
        matmul(wm, cols.clone())
    }
    .to_contiguous();
    let bias = bias.map(FlexTensor::to_contiguous);
    let bias: Option<&[f32]> = bias.as_ref().map(|b| b.storage());
    let p: &[f32] = product.storage();
    let mut y = vec![0.0f32; g.batch * g.c_out * g.out_len];
    y.par_chunks_mut(g.out_len)
        .enumerate()
        .for_each(|(bo, dst)| {
            let (b, o) = (bo / g.c_out, bo % g.c_out);
            for (i, d) in dst.iter_mut().enumerate() {
                let j = b * g.out_len + i;
                let v = if g.transposed {
                    p[j * g.c_out + o]
                } else {
                    p[o * n + j]
                };
                *d = match bias {
                    Some(bias) => v + bias[o],
                    None => v,
                };
            }
        });
    (flex_tensor(y, [g.batch, g.c_out, g.out_len]), cols)
}

/// The output gradient `[batch, c_out, out_len]` in the product's layout.
fn product_gradient(dy: &FlexTensor, g: &Geometry) -> FlexTensor {
    let dy = dy.to_contiguous();
    let dy: &[f32] = dy.storage();
    let n = g.columns();
    let mut dp = vec![0.0f32; dy.len()];
    if g.transposed {
        // [b * o, c_out]: one task per output position.
        dp.par_chunks_mut(g.c_out).enumerate().for_each(|(j, row)| {
            let (b, i) = (j / g.out_len, j % g.out_len);
            for (o, d) in row.iter_mut().enumerate() {
                *d = dy[(b * g.c_out + o) * g.out_len + i];
            }
        });
        flex_tensor(dp, [n, g.c_out])
    } else {
        // [c_out, b * o]: one task per output channel.
        dp.par_chunks_mut(n).enumerate().for_each(|(o, row)| {
            for (b, d) in row.chunks_exact_mut(g.out_len).enumerate() {
                d.copy_from_slice(&dy[(b * g.c_out + o) * g.out_len..][..g.out_len]);
            }
        });
        flex_tensor(dp, [g.c_out, n])
    }
}

/// The autodiff node: the unfolded input, the weights and the sizes. Its parents are the parts,
/// the weight and, when the layer has one, the bias.
#[derive(Debug)]
struct Conv1dBackward;

impl<const N: usize> Backward<Flex, N> for Conv1dBackward {
    type State = (FlexTensor, FlexTensor, Geometry);

    fn backward(
        self,
        ops: Ops<Self::State, N>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let dy = grads.consume::<Flex>(&ops.node);
        let (cols, w, g) = ops.state;
        let parts = g.parts.len();
        let dp = product_gradient(&dy, &g);
        let wm = weight_matrix(&w, &g);
        if let Some(Some(node)) = ops.parents.get(parts + 1) {
            let db = <Flex as FloatTensorOps<Flex>>::float_sum_dim(
                dp.clone(),
                usize::from(!g.transposed),
            );
            grads.register::<Flex>(node.id, db.reshape(Shape::from(vec![g.c_out])));
        }
        if let Some(node) = &ops.parents[parts] {
            let dw = if g.transposed {
                matmul(cols.clone(), dp.clone()).transpose(0, 1)
            } else {
                matmul(dp.clone(), cols.clone().transpose(0, 1))
            };
            let dw = dw
                .to_contiguous()
                .reshape(Shape::from(vec![g.c_out, g.c_in, g.taps]));
            grads.register::<Flex>(node.id, dw);
        }
        if ops.parents[..parts].iter().any(Option::is_some) {
            let (rows, n) = (g.rows(), g.columns());
            // The column gradient, and where element (row r, column j) lies in it.
            let (dcols, steps) = if g.transposed {
                (matmul(dp, wm), (1, rows))
            } else {
                (matmul(wm.transpose(0, 1), dp), (n, 1))
            };
            let dcols = dcols.to_contiguous();
            for (p, node) in ops.parents[..parts].iter().enumerate() {
                if let Some(node) = node {
                    let dx = fold(dcols.storage(), steps, &g, p);
                    grads.register::<Flex>(
                        node.id,
                        flex_tensor(dx, [g.batch, g.parts[p], g.length]),
                    );
                }
            }
        }
    }
}

/// `inputs`: the parts, the weight and, if the layer has one, the bias.
fn tracked<const N: usize>(
    inputs: [FloatTensor<CpuAutodiff>; N],
    g: Geometry,
) -> FloatTensor<CpuAutodiff> {
    let parts = g.parts.len();
    let xs: Vec<FlexTensor> = inputs[..parts]
        .iter()
        .map(|t| t.primitive.clone())
        .collect();
    let w = inputs[parts].primitive.clone();
    let bias = inputs.get(parts + 1).map(|t| t.primitive.clone());
    let (y, cols) = forward(&xs, &w, bias.as_ref(), &g);
    let nodes = inputs.each_ref().map(|t| t.node.clone());
    match Conv1dBackward
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((cols, w, g), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv::{conv1d_concat, conv1d_concat_composed};
    use super::super::specialize::testing::{bits, on_threads, random};
    use super::*;
    use burn::nn::conv::Conv1dConfig;
    use burn::nn::PaddingConfig1d;

    type Ad = CpuAutodiff;

    /// A convolution of `c_in` to `c_out` channels with the given kernel, stride and padding.
    fn layer(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: (usize, usize),
    ) -> Conv1d<Ad> {
        Ad::seed(&Default::default(), 31);
        Conv1dConfig::new(c_in, c_out, k)
            .with_stride(stride)
            .with_padding(PaddingConfig1d::Explicit(pad.0, pad.1))
            .init(&Default::default())
    }

    /// Output and every gradient (parts, weight, bias) of `f` on parts of the given widths.
    fn run(
        f: fn(&Conv1d<Ad>, Vec<Tensor<Ad, 3>>) -> Tensor<Ad, 3>,
        conv: &Conv1d<Ad>,
        batch: usize,
        widths: &[usize],
        length: usize,
    ) -> Vec<Vec<u32>> {
        let parts: Vec<Tensor<Ad, 3>> = widths
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                random::<Ad, 3>([batch, c, length], 40 + i as u64, 0.0, 1.0).require_grad()
            })
            .collect();
        let y = f(conv, parts.clone());
        let weights = random::<Ad, 3>(y.dims(), 9, 0.0, 1.0);
        let grads = (y.clone() * weights).sum().backward();
        let mut out = vec![bits(y.inner().into_data())];
        for p in &parts {
            out.push(bits(p.grad(&grads).unwrap().into_data()));
        }
        out.push(bits(conv.weight.grad(&grads).unwrap().into_data()));
        if let Some(b) = &conv.bias {
            out.push(bits(b.grad(&grads).unwrap().into_data()));
        }
        out
    }

    fn assert_same_as_composed(conv: &Conv1d<Ad>, batch: usize, widths: &[usize], length: usize) {
        let fused = run(conv1d_concat, conv, batch, widths, length);
        let composed = run(conv1d_concat_composed, conv, batch, widths, length);
        for (i, (a, b)) in fused.iter().zip(&composed).enumerate() {
            assert!(
                a == b,
                "batch {batch}, parts {widths:?}, length {length}: output/gradient {i} differs"
            );
        }
    }

    #[test]
    fn bit_for_bit_the_composed_convolution_forward_and_backward() {
        // The U-Net's blocks (kernel 5, padding 2), its downsampling (kernel 3, stride 2), its
        // pointwise residual and final layers, an asymmetric padding and a stride of 3; batch 2
        // takes the plain product, batch 9 the transposed one.
        for (c_in, c_out, k, stride, pad, length) in [
            (6, 8, 5, 1, (2, 2), 16),
            (8, 8, 3, 2, (1, 1), 16),
            (8, 8, 3, 2, (1, 1), 7),
            (8, 3, 1, 1, (0, 0), 8),
            (5, 4, 4, 3, (2, 0), 13),
            (4, 6, 5, 1, (0, 0), 9),
        ] {
            let conv = layer(c_in, c_out, k, stride, pad);
            for batch in [2, 9] {
                assert_same_as_composed(&conv, batch, &[c_in], length);
            }
        }
    }

    #[test]
    fn parts_are_the_concatenation_bit_for_bit() {
        // The up levels' [x, skip] into kernel-5 blocks and the pointwise residual.
        for k in [1, 5] {
            let conv = layer(10, 6, k, 1, (k / 2, k / 2));
            for batch in [1, 8] {
                assert_same_as_composed(&conv, batch, &[4, 6], 8);
            }
        }
    }

    #[test]
    fn without_bias_bit_for_bit() {
        Ad::seed(&Default::default(), 32);
        let conv = Conv1dConfig::new(5, 7, 3)
            .with_padding(PaddingConfig1d::Explicit(1, 1))
            .with_bias(false)
            .init::<Ad>(&Default::default());
        for batch in [3, 10] {
            assert_same_as_composed(&conv, batch, &[5], 12);
        }
    }

    #[test]
    fn inference_on_flex_is_the_composed_forward() {
        Flex::seed(&Default::default(), 33);
        let conv = Conv1dConfig::new(6, 4, 5)
            .with_padding(PaddingConfig1d::Explicit(2, 2))
            .init::<Flex>(&Default::default());
        for batch in [1, 12] {
            let x = random::<Flex, 3>([batch, 6, 16], 34, 0.0, 1.0);
            let fused = conv1d_concat(&conv, vec![x.clone()]);
            let composed = conv1d_concat_composed(&conv, vec![x]);
            assert_eq!(bits(fused.into_data()), bits(composed.into_data()));
        }
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let conv = layer(12, 16, 5, 1, (2, 2));
        let grads = |threads| on_threads(threads, || run(conv1d_concat, &conv, 8, &[4, 8], 16));
        assert_eq!(grads(1), grads(3));
    }

    /// The U-Net's output and every parameter's gradient, with the fused or composed convolutions.
    fn unet_run(
        unet: &super::super::unet::ConditionalUnet1d<Ad>,
        composed: bool,
    ) -> (Vec<u32>, Vec<Vec<f32>>) {
        use super::super::conv::tests::COMPOSED_ONLY;
        use burn::module::{Module, ModuleVisitor, Param};
        use burn::tensor::Int;

        /// Collects every float parameter's gradient, in the module's order.
        struct Collect<'a>(
            &'a <Ad as burn::tensor::backend::AutodiffBackend>::Gradients,
            Vec<Vec<f32>>,
        );
        impl ModuleVisitor<Ad> for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<Ad, D>>) {
                let g = param
                    .val()
                    .grad(self.0)
                    .expect("a gradient for every parameter");
                self.1.push(g.into_data().to_vec::<f32>().unwrap());
            }
        }

        COMPOSED_ONLY.set(composed);
        let sample = random::<Ad, 3>([6, 16, 3], 37, 0.0, 1.0);
        let t = Tensor::<Ad, 1, Int>::from_ints([1, 5, 9, 13, 17, 21], &Default::default()).float();
        let cond = random::<Ad, 2>([6, 10], 38, 0.0, 1.0).require_grad();
        let y = unet.forward(sample, t, cond);
        let grads = (y.clone() * random::<Ad, 3>([6, 16, 3], 39, 0.0, 1.0))
            .sum()
            .backward();
        let mut collect = Collect(&grads, Vec::new());
        unet.visit(&mut collect);
        COMPOSED_ONLY.set(false);
        (bits(y.inner().into_data()), collect.1)
    }

    #[test]
    fn the_unet_is_the_composed_one_forward_bit_for_bit_and_backward_to_rounding() {
        // Three levels (downsampling, the up levels' concatenations, upsampling), kernel 5.
        let unet = super::super::unet::ConditionalUnet1d::<Ad>::new(
            3,
            10,
            8,
            &[8, 16, 32],
            5,
            4,
            &Default::default(),
        );
        let (y_fused, g_fused) = unet_run(&unet, false);
        let (y_composed, g_composed) = unet_run(&unet, true);
        assert_eq!(y_fused, y_composed);
        assert_eq!(g_fused.len(), g_composed.len());
        for (i, (a, b)) in g_fused.iter().zip(&g_composed).enumerate() {
            let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
            let diff = a
                .iter()
                .zip(b)
                .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff <= 1e-5 * scale, "parameter {i}: {diff} of {scale}");
        }
    }

    #[test]
    fn a_kernel_longer_than_the_padded_input_is_left_to_burn() {
        let conv = layer(2, 2, 5, 1, (0, 0));
        let x = random::<Ad, 3>([1, 2, 3], 35, 0.0, 1.0);
        assert!(fused(&conv, vec![x], (0, 0), 64).is_err());
    }
}
