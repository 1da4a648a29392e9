//! DP's 2-D convolutions (the ResNet image encoder) as one unfolded matrix and one GEMM per
//! pass on the CPU backends.
//!
//! burn-flex 0.21 convolves each batch element's output in tiles of 512 pixels, gathering every
//! tile's columns from a channels-last copy of the input pixel by pixel; for the ResNet's narrow
//! layers (3 to 128 channels) that gather, not the arithmetic, is most of the time (22 % of a DP
//! training step's samples, against 13 % in the GEMM kernel). Its backward runs the weight
//! gradient as a convolution with the output gradient as a huge kernel and the input gradient as
//! a transposed convolution. Here, on `Flex` and `Autodiff<Flex>`, the input is unfolded once
//! into a `[c_in * kh * kw, batch * oh * ow]` matrix (row by row: one kernel tap of one channel
//! for every output pixel, a strided copy of input rows), and the three products are whole-batch
//! GEMMs: `y = W cols`, `dW = dy colsᵀ`, `dcols = Wᵀ dy`, the last folded back onto the input
//! (each input plane summed by one task, in a fixed order). The backward unfolds the input again
//! rather than keeping the matrix (the first layer's is 80 MB at batch 32).
//!
//! One group, dilation 1, explicit or valid padding and no bias, which is every convolution of
//! the ResNet; anything else, and every other backend, runs burn's `Conv2d::forward`.

use std::borrow::Cow;

use burn::backend::Flex;
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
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

/// `conv.forward(x)` for `x` of shape `[batch, c_in, h, w]`, one GEMM per pass on the CPU.
pub fn conv2d<B: Backend>(conv: &Conv2d<B>, x: Tensor<B, 4>) -> Tensor<B, 4> {
    let Some(geo) = Geometry::of(conv, x.dims()) else {
        return conv.forward(x);
    };
    if x.dtype() != DType::F32 {
        return conv.forward(x);
    }
    if is::<B, CpuAutodiff>() {
        let x = primitive::<CpuAutodiff, _, 4>(x);
        let w = primitive::<CpuAutodiff, _, 4>(conv.weight.val());
        tensor::<CpuAutodiff, _, 4>(conv_tracked(x, w, geo))
    } else if is::<B, Flex>() {
        let x = primitive::<Flex, _, 4>(x);
        let w = primitive::<Flex, _, 4>(conv.weight.val());
        tensor::<Flex, _, 4>(forward(&x, &w, geo))
    } else {
        conv.forward(x)
    }
}

/// The sizes of one convolution call.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: [usize; 2],
    /// Padding above and left of the input (below and right only shorten the output).
    pad: [usize; 2],
    oh: usize,
    ow: usize,
}

impl Geometry {
    /// `None` for what the fused path does not cover (burn's forward handles it).
    fn of<B: Backend>(conv: &Conv2d<B>, [batch, c_in, h, w]: [usize; 4]) -> Option<Self> {
        if conv.groups != 1 || conv.dilation != [1, 1] || conv.bias.is_some() {
            return None;
        }
        let (top, left, bottom, right) = match conv.padding {
            PaddingConfig2d::Explicit(top, left, bottom, right) => (top, left, bottom, right),
            PaddingConfig2d::Valid => (0, 0, 0, 0),
            PaddingConfig2d::Same => return None,
        };
        let [c_out, wc_in, kh, kw] = conv.weight.shape().dims();
        let [sh, sw] = conv.stride;
        if wc_in != c_in || sh == 0 || sw == 0 || h + top + bottom < kh || w + left + right < kw {
            // burn's forward reports the mismatch.
            return None;
        }
        Some(Self {
            batch,
            c_in,
            h,
            w,
            c_out,
            kh,
            kw,
            stride: [sh, sw],
            pad: [top, left],
            oh: (h + top + bottom - kh) / sh + 1,
            ow: (w + left + right - kw) / sw + 1,
        })
    }

    /// Rows of the unfolded matrix: one per (input channel, kernel row, kernel column).
    fn taps(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Output pixels of one image.
    fn pixels(&self) -> usize {
        self.oh * self.ow
    }

    /// Columns of the unfolded matrix: every output pixel of the batch.
    fn columns(&self) -> usize {
        self.batch * self.pixels()
    }

    /// Input row of output row `o` under kernel row `k`, if inside the image.
    fn input_row(&self, o: usize, k: usize) -> Option<usize> {
        (o * self.stride[0] + k)
            .checked_sub(self.pad[0])
            .filter(|&i| i < self.h)
    }

    /// The output columns `lo..hi` whose input column under kernel column `k` is inside the
    /// image; output column `o` reads input column `o * stride + k - pad`.
    fn valid_columns(&self, k: usize) -> (usize, usize) {
        let (s, p) = (self.stride[1], self.pad[1]);
        let lo = p.saturating_sub(k).div_ceil(s);
        let hi = if self.w + p > k {
            (self.w + p - k).div_ceil(s).min(self.ow)
        } else {
            0
        };
        (lo.min(hi), hi)
    }
}

/// Each input row split into its column-stride phases, `[phase 0 | phase 1 | ...]` (phase `p`
/// holds columns `p, p + s, p + 2s, ...`): output column `o` under kernel column `k` reads
/// column `o * s + k - pad`, so a tap's run of output columns reads one contiguous run of one
/// phase. With stride 1 it is the row itself.
struct Phases {
    stride: usize,
    /// Offset of each phase in a split row.
    offsets: Vec<usize>,
}

impl Phases {
    fn new(g: &Geometry) -> Self {
        let s = g.stride[1];
        let mut offsets = Vec::with_capacity(s);
        let mut at = 0;
        for p in 0..s {
            offsets.push(at);
            at += (g.w.saturating_sub(p)).div_ceil(s);
        }
        Self { stride: s, offsets }
    }

    /// Where input column `col` and the `len` columns `col + s, col + 2s, ...` after it lie in
    /// a split row.
    fn run(&self, col: usize, len: usize) -> std::ops::Range<usize> {
        let start = self.offsets[col % self.stride] + col / self.stride;
        start..start + len
    }

    /// Splits every row of `x` (rows of `w` values); with stride 1, `x` itself.
    fn split<'a>(&self, x: &'a [f32], w: usize) -> Cow<'a, [f32]> {
        if self.stride == 1 {
            return Cow::Borrowed(x);
        }
        let mut out = vec![0.0f32; x.len()];
        out.par_chunks_mut(w)
            .zip(x.par_chunks(w))
            .for_each(|(dst, src)| {
                for (p, &at) in self.offsets.iter().enumerate() {
                    for (d, v) in dst[at..]
                        .iter_mut()
                        .zip(src[p..].iter().step_by(self.stride))
                    {
                        *d = *v;
                    }
                }
            });
        Cow::Owned(out)
    }

    /// The inverse of [`Phases::split`].
    fn merge(&self, x: Vec<f32>, w: usize) -> Vec<f32> {
        if self.stride == 1 {
            return x;
        }
        let mut out = vec![0.0f32; x.len()];
        out.par_chunks_mut(w)
            .zip(x.par_chunks(w))
            .for_each(|(dst, src)| {
                for (p, &at) in self.offsets.iter().enumerate() {
                    for (d, v) in dst[p..].iter_mut().step_by(self.stride).zip(&src[at..]) {
                        *d = *v;
                    }
                }
            });
        out
    }
}

/// `[c_in * kh * kw, batch * oh * ow]`: row `(c, i, j)` holds, for every output pixel, the input
/// pixel kernel tap `(i, j)` of channel `c` reads (zero in the padding).
///
/// Every element is written once, the padding's zeros included, into uninitialised memory: a
/// zero-filled matrix then overwritten was one more pass over it, 3 % of a DP training step
/// (`memset` under `unfold`, `perf`; the first layer's matrix is 80 MB at batch 32).
fn unfold(x: &[f32], g: &Geometry) -> Vec<f32> {
    let n = g.columns();
    let phases = Phases::new(g);
    let x = phases.split(x, g.w);
    let len = g.taps() * n;
    let mut cols: Vec<f32> = Vec::with_capacity(len);
    cols.spare_capacity_mut()[..len]
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(r, row)| {
            let (c, i, j) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
            let (lo, hi) = g.valid_columns(j);
            // (`lo < hi` means output `lo` reads inside the image, so the start is not negative.)
            let run = (lo < hi).then(|| phases.run(lo * g.stride[1] + j - g.pad[1], hi - lo));
            for b in 0..g.batch {
                let plane = &x[(b * g.c_in + c) * g.h * g.w..][..g.h * g.w];
                for o in 0..g.oh {
                    let dst = &mut row[(b * g.oh + o) * g.ow..][..g.ow];
                    match (g.input_row(o, i), &run) {
                        (Some(ih), Some(run)) => {
                            let src = &plane[ih * g.w..][..g.w][run.clone()];
                            write_zeros(&mut dst[..lo]);
                            for (d, v) in dst[lo..hi].iter_mut().zip(src) {
                                d.write(*v);
                            }
                            write_zeros(&mut dst[hi..]);
                        }
                        _ => write_zeros(dst),
                    }
                }
            }
        });
    // SAFETY: the loop above wrote all `len` elements: each of the `taps` rows is `batch * oh`
    // runs of `ow` outputs, and every run is written whole (zeros where the tap reads padding).
    unsafe { cols.set_len(len) };
    cols
}

fn write_zeros(dst: &mut [std::mem::MaybeUninit<f32>]) {
    for d in dst {
        d.write(0.0);
    }
}

/// The adjoint of [`unfold`]: each input pixel summed over the taps that read it. One task per
/// input plane, taps in order, so the sums do not depend on the thread count.
fn fold(cols: &[f32], g: &Geometry) -> Vec<f32> {
    let n = g.columns();
    let plane_len = g.h * g.w;
    let phases = Phases::new(g);
    let mut x = vec![0.0f32; g.batch * g.c_in * plane_len];
    x.par_chunks_mut(plane_len)
        .enumerate()
        .for_each(|(bc, plane)| {
            let (b, c) = (bc / g.c_in, bc % g.c_in);
            for i in 0..g.kh {
                for j in 0..g.kw {
                    let (lo, hi) = g.valid_columns(j);
                    if lo == hi {
                        continue;
                    }
                    let run = phases.run(lo * g.stride[1] + j - g.pad[1], hi - lo);
                    let row = &cols[((c * g.kh + i) * g.kw + j) * n..][..n];
                    for o in 0..g.oh {
                        let Some(ih) = g.input_row(o, i) else {
                            continue;
                        };
                        let src = &row[(b * g.oh + o) * g.ow..][lo..hi];
                        let dst = &mut plane[ih * g.w..][run.clone()];
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d += *s;
                        }
                    }
                }
            }
        });
    phases.merge(x, g.w)
}

/// `[c_out, batch * pixels]` (the GEMM's layout) <-> `[batch, c_out, pixels]` (NCHW).
fn channels_to_batch_major(y: &[f32], g: &Geometry) -> Vec<f32> {
    let p = g.pixels();
    let mut out = vec![0.0f32; y.len()];
    out.par_chunks_mut(p).enumerate().for_each(|(bo, dst)| {
        let (b, o) = (bo / g.c_out, bo % g.c_out);
        dst.copy_from_slice(&y[o * g.columns() + b * p..][..p]);
    });
    out
}

fn batch_to_channels_major(y: &[f32], g: &Geometry) -> Vec<f32> {
    let p = g.pixels();
    let mut out = vec![0.0f32; y.len()];
    out.par_chunks_mut(g.columns())
        .enumerate()
        .for_each(|(o, dst)| {
            for (b, d) in dst.chunks_exact_mut(p).enumerate() {
                d.copy_from_slice(&y[(b * g.c_out + o) * p..][..p]);
            }
        });
    out
}

fn matmul(a: FlexTensor, b: FlexTensor) -> FlexTensor {
    <Flex as FloatTensorOps<Flex>>::float_matmul(a, b)
}

fn weight_matrix(w: &FlexTensor, g: &Geometry) -> FlexTensor {
    w.to_contiguous()
        .reshape(Shape::from(vec![g.c_out, g.taps()]))
}

fn forward(x: &FlexTensor, w: &FlexTensor, g: Geometry) -> FlexTensor {
    let x = x.to_contiguous();
    let cols = flex_tensor(unfold(x.storage(), &g), [g.taps(), g.columns()]);
    let y = matmul(weight_matrix(w, &g), cols).to_contiguous();
    flex_tensor(
        channels_to_batch_major(y.storage(), &g),
        [g.batch, g.c_out, g.oh, g.ow],
    )
}

/// The autodiff node: the input and weight are kept; the unfolded matrix is rebuilt.
#[derive(Debug)]
struct Conv2dBackward;

impl Backward<Flex, 2> for Conv2dBackward {
    type State = (FlexTensor, FlexTensor, Geometry);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, w, g) = ops.state;
        let dy = flex_tensor(
            batch_to_channels_major(dy.storage(), &g),
            [g.c_out, g.columns()],
        );
        if let Some(node) = node_w {
            let x = x.to_contiguous();
            let cols = flex_tensor(unfold(x.storage(), &g), [g.taps(), g.columns()]);
            let dw = matmul(dy.clone(), cols.transpose(0, 1))
                .to_contiguous()
                .reshape(Shape::from(vec![g.c_out, g.c_in, g.kh, g.kw]));
            grads.register::<Flex>(node.id, dw);
        }
        if let Some(node) = node_x {
            let dcols = matmul(weight_matrix(&w, &g).transpose(0, 1), dy).to_contiguous();
            let dx = flex_tensor(fold(dcols.storage(), &g), [g.batch, g.c_in, g.h, g.w]);
            grads.register::<Flex>(node.id, dx);
        }
    }
}

fn conv_tracked(
    x: FloatTensor<CpuAutodiff>,
    w: FloatTensor<CpuAutodiff>,
    g: Geometry,
) -> FloatTensor<CpuAutodiff> {
    let out = forward(&x.primitive, &w.primitive, g);
    match Conv2dBackward
        .prepare::<NoCheckpointing>([x.node.clone(), w.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((x.primitive, w.primitive, g), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::common::specialize::testing::{self, max_abs_diff, on_threads};
    use burn::backend::Autodiff;
    use burn::nn::conv::Conv2dConfig;

    type A = Autodiff<Flex>;

    fn random<B: Backend, const D: usize>(shape: [usize; D], seed: u64) -> Tensor<B, D> {
        testing::random(shape, seed, 0.2, 1.3)
    }

    fn layer(cin: usize, cout: usize, k: usize, stride: usize, pad: [usize; 4]) -> Conv2d<A> {
        A::seed(&Default::default(), 21);
        Conv2dConfig::new([cin, cout], [k, k])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[2], pad[3]))
            .with_bias(false)
            .init(&Default::default())
    }

    /// Output, input gradient and weight gradient against burn's own convolution.
    fn check(conv: &Conv2d<A>, x: Tensor<A, 4>) {
        let x = x.require_grad();
        let fused = conv2d(conv, x.clone());
        let reference = conv.forward(x.clone());
        assert_eq!(fused.dims(), reference.dims());
        let dy = max_abs_diff(fused.clone(), reference.clone());
        let w = random::<A, 4>(reference.dims(), 22);
        let gf = (fused * w.clone()).sum().backward();
        let gr = (reference * w).sum().backward();
        let dx = max_abs_diff(x.grad(&gf).unwrap(), x.grad(&gr).unwrap());
        let dw = max_abs_diff(
            conv.weight.grad(&gf).unwrap(),
            conv.weight.grad(&gr).unwrap(),
        );
        assert!(
            dy < 1e-3 && dx < 1e-3 && dw < 1e-2,
            "{:?}: {dy} {dx} {dw}",
            x.dims()
        );
    }

    #[test]
    fn matches_burn_for_every_resnet_layer_shape() {
        // The stem (7x7, stride 2, 3 channels), 3x3 blocks at strides 1 and 2, the 1x1
        // stride-2 projection, odd sizes (the cpu profile's 91-pixel crops).
        check(&layer(3, 8, 7, 2, [3, 3, 3, 3]), random([2, 3, 19, 17], 1));
        check(&layer(8, 8, 3, 1, [1, 1, 1, 1]), random([3, 8, 9, 11], 2));
        check(&layer(8, 16, 3, 2, [1, 1, 1, 1]), random([2, 8, 9, 10], 3));
        check(&layer(8, 16, 1, 2, [0, 0, 0, 0]), random([2, 8, 7, 7], 4));
    }

    #[test]
    fn asymmetric_padding_and_a_kernel_wider_than_the_padded_border() {
        check(&layer(2, 3, 3, 2, [0, 2, 1, 0]), random([1, 2, 6, 5], 5));
        check(&layer(2, 3, 5, 3, [2, 0, 0, 2]), random([2, 2, 8, 9], 6));
    }

    #[test]
    fn inference_on_flex_matches_burn() {
        Flex::seed(&Default::default(), 7);
        let conv = Conv2dConfig::new([4, 6], [3, 3])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init::<Flex>(&Default::default());
        let x = random::<Flex, 4>([2, 4, 13, 12], 8);
        assert!(max_abs_diff(conv2d(&conv, x.clone()), conv.forward(x)) < 1e-4);
    }

    #[test]
    fn a_convolution_with_bias_takes_burns_path_and_agrees() {
        let conv = Conv2dConfig::new([2, 3], [3, 3]).init::<A>(&Default::default());
        assert!(Geometry::of(&conv, [1, 2, 5, 5]).is_none());
        let x = random::<A, 4>([1, 2, 5, 5], 9);
        assert!(max_abs_diff(conv2d(&conv, x.clone()), conv.forward(x)) < 1e-6);
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let conv = layer(4, 8, 3, 2, [1, 1, 1, 1]);
        let run = |threads: usize| {
            on_threads(threads, || {
                let x = random::<A, 4>([4, 4, 21, 21], 10).require_grad();
                let g = conv2d(&conv, x.clone()).powf_scalar(2.0).sum().backward();
                (
                    x.grad(&g).unwrap().into_data(),
                    conv.weight.grad(&g).unwrap().into_data(),
                )
            })
        };
        assert_eq!(run(1), run(3));
    }
}
