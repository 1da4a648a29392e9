//! DP's 2-D convolutions (the ResNet image encoder) as one unfolded matrix and one GEMM per
//! pass on the CPU backends.
//!
//! burn-flex 0.21 convolves each batch element's output in tiles of 512 pixels, gathering every
//! tile's columns from a channels-last copy of the input pixel by pixel; for the ResNet's narrow
//! layers (3 to 128 channels) that gather, not the arithmetic, is most of the time (22 % of a DP
//! training step's samples, against 13 % in the GEMM kernel). Its backward runs the weight
//! gradient as a convolution with the output gradient as a huge kernel and the input gradient as
//! a transposed convolution. Here, on `Flex` and `Autodiff<Flex>`, the input is unfolded into
//! `[c_in * kh * kw, columns]` matrices (row by row: one kernel tap of one channel for a run of
//! output pixels, a strided copy of input rows), and the three products are GEMMs on them:
//! `y = W cols`, `dW = dy colsᵀ`, `dcols = Wᵀ dy`, the last folded back onto the input.
//!
//! The unfolding is done a block of output rows at a time, a block's matrix small enough to stay
//! in cache while it is multiplied (and, backward, while its gradient is folded back). Unfolded
//! whole, the batch's matrix went through memory on every pass (the stem's is 80 MB at batch 32),
//! and the unfold and fold were 18 % of a DP training step. The batch is cut into a fixed number
//! of tasks of whole images, run in parallel; sums run in an order fixed by the shapes alone, so
//! results do not depend on the thread count.
//!
//! One group, dilation 1, explicit or valid padding and no bias, which is every convolution of
//! the ResNet; anything else, and every other backend, runs burn's `Conv2d::forward`.

use std::borrow::Cow;
use std::ops::Range;

use burn::backend::Flex;
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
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

/// Unfolded columns per block, at most (48 K floats, 192 KiB: inside the core's L2 cache beside
/// the weights and the block's output). A block is a run of whole output rows.
const BLOCK_FLOATS: usize = 48 * 1024;

/// Columns per block, at least: narrower GEMMs (the deep stages' 3 x 3 maps under a wide
/// kernel) spend more on packing the weights than on multiplying.
const MIN_BLOCK_COLUMNS: usize = 256;

/// The batch is cut into this many tasks of whole images, whatever the thread count: tasks run
/// in parallel, and the weight gradient is the sum of the tasks' partial sums in task order, so
/// results do not depend on the threads.
const TASKS: usize = 8;

impl Geometry {
    /// Output rows over the batch (row `b * oh + o`).
    fn rows(&self) -> usize {
        self.batch * self.oh
    }

    /// Output rows per block.
    fn block_rows(&self) -> usize {
        let by_cache = BLOCK_FLOATS / (self.taps() * self.ow).max(1);
        let by_width = MIN_BLOCK_COLUMNS.div_ceil(self.ow.max(1));
        by_cache.max(by_width).clamp(1, self.rows().max(1))
    }

    /// Images per task.
    fn task_images(&self) -> usize {
        self.batch.div_ceil(TASKS).max(1)
    }

    /// The blocks (output-row ranges) of the task that starts at image `b0`, in order.
    fn blocks(&self, b0: usize) -> impl Iterator<Item = Range<usize>> {
        let end = ((b0 + self.task_images()).min(self.batch)) * self.oh;
        let step = self.block_rows();
        (b0 * self.oh..end)
            .step_by(step)
            .map(move |r| r..(r + step).min(end))
    }
}

/// Unfolds output rows `rows` into `cols` (`[taps, rows.len() * ow]`): row `(c, i, j)` holds,
/// for every output pixel of those rows, the input pixel kernel tap `(i, j)` of channel `c` reads
/// (zero in the padding). `x` is the batch's input, each row split into its stride phases.
fn unfold_rows(x: &[f32], g: &Geometry, phases: &Phases, rows: Range<usize>, cols: &mut [f32]) {
    let len = rows.len() * g.ow;
    for (t, row) in cols.chunks_exact_mut(len).take(g.taps()).enumerate() {
        let (c, i, j) = (t / (g.kh * g.kw), (t / g.kw) % g.kh, t % g.kw);
        let (lo, hi) = g.valid_columns(j);
        // (`lo < hi` means output `lo` reads inside the image, so the start is not negative.)
        let run = (lo < hi).then(|| phases.run(lo * g.stride[1] + j - g.pad[1], hi - lo));
        for (dst, r) in row.chunks_exact_mut(g.ow).zip(rows.clone()) {
            let (b, o) = (r / g.oh, r % g.oh);
            match (g.input_row(o, i), &run) {
                (Some(ih), Some(run)) => {
                    let line = &x[((b * g.c_in + c) * g.h + ih) * g.w..][..g.w];
                    dst[..lo].fill(0.0);
                    dst[lo..hi].copy_from_slice(&line[run.clone()]);
                    dst[hi..].fill(0.0);
                }
                _ => dst.fill(0.0),
            }
        }
    }
}

/// The adjoint of [`unfold_rows`]: adds each column of `cols` onto the input pixels it was read
/// from, in `dx` (the task's images from `b0` on, stride-phase split like the input).
fn fold_rows(
    cols: &[f32],
    g: &Geometry,
    phases: &Phases,
    rows: Range<usize>,
    b0: usize,
    dx: &mut [f32],
) {
    let len = rows.len() * g.ow;
    for (t, row) in cols.chunks_exact(len).take(g.taps()).enumerate() {
        let (c, i, j) = (t / (g.kh * g.kw), (t / g.kw) % g.kh, t % g.kw);
        let (lo, hi) = g.valid_columns(j);
        if lo == hi {
            continue;
        }
        let run = phases.run(lo * g.stride[1] + j - g.pad[1], hi - lo);
        for (src, r) in row.chunks_exact(g.ow).zip(rows.clone()) {
            let (b, o) = (r / g.oh, r % g.oh);
            let Some(ih) = g.input_row(o, i) else {
                continue;
            };
            let line = &mut dx[(((b - b0) * g.c_in + c) * g.h + ih) * g.w..][..g.w];
            for (d, s) in line[run.clone()].iter_mut().zip(&src[lo..hi]) {
                *d += *s;
            }
        }
    }
}

/// Where output row `r`'s `ow` values of channel `ch` lie in the NCHW output of the task's
/// images (from `b0` on).
fn nchw_run(g: &Geometry, b0: usize, ch: usize, r: usize) -> Range<usize> {
    let (b, o) = (r / g.oh, r % g.oh);
    let at = ((b - b0) * g.c_out + ch) * g.pixels() + o * g.ow;
    at..at + g.ow
}

/// Writes a block's `[c_out, rows.len() * ow]` matrix into the task's NCHW output.
fn scatter_block(block: &[f32], g: &Geometry, rows: Range<usize>, b0: usize, nchw: &mut [f32]) {
    let len = rows.len() * g.ow;
    for (ch, line) in block.chunks_exact(len).take(g.c_out).enumerate() {
        for (part, r) in line.chunks_exact(g.ow).zip(rows.clone()) {
            nchw[nchw_run(g, b0, ch, r)].copy_from_slice(part);
        }
    }
}

/// The inverse of [`scatter_block`]: a block's matrix from the task's NCHW values.
fn gather_block(nchw: &[f32], g: &Geometry, rows: Range<usize>, b0: usize, block: &mut [f32]) {
    let len = rows.len() * g.ow;
    for (ch, line) in block.chunks_exact_mut(len).take(g.c_out).enumerate() {
        for (part, r) in line.chunks_exact_mut(g.ow).zip(rows.clone()) {
            part.copy_from_slice(&nchw[nchw_run(g, b0, ch, r)]);
        }
    }
}

/// A matrix operand: its values and the strides of its rows and columns.
#[derive(Clone, Copy)]
struct Operand<'a> {
    values: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Operand<'a> {
    fn row_major(values: &'a [f32], cols: usize) -> Self {
        Self {
            values,
            row_stride: cols,
            col_stride: 1,
        }
    }

    fn transposed(self) -> Self {
        Self {
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    /// Panics unless element `(rows - 1, cols - 1)` is inside the values.
    fn check(&self, rows: usize, cols: usize) {
        if rows > 0 && cols > 0 {
            let last = (rows - 1) * self.row_stride + (cols - 1) * self.col_stride;
            assert!(last < self.values.len(), "GEMM operand out of bounds");
        }
    }
}

/// `dst = a b` (`m x k` times `k x n`, `dst` row-major `m x n`), or `dst += a b` with
/// `accumulate`; single-threaded (the convolution parallelises over its tasks).
fn gemm_into(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: Operand,
    b: Operand,
) {
    assert!(dst.len() >= m * n, "GEMM output out of bounds");
    a.check(m, k);
    b.check(k, n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the checks above keep every element gemm reads (`a`: m x k, `b`: k x n, by their
    // strides) and writes (`dst`: m x n, row-major) inside the slices; `dst` is borrowed mutably,
    // so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.values.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.values.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The buffers one task reuses across its blocks: the unfolded columns (backward, also their
/// gradient) and the block's `[c_out, columns]` output (backward, its output gradient).
struct Scratch {
    cols: Vec<f32>,
    block: Vec<f32>,
}

impl Scratch {
    fn new(g: &Geometry) -> Self {
        let len = g.block_rows() * g.ow;
        Self {
            cols: vec![0.0; g.taps() * len],
            block: vec![0.0; g.c_out * len],
        }
    }
}

/// `y = W * x`, block by block: each block's unfolded columns are built, multiplied and written
/// to the NCHW output while they are in cache (the whole batch's matrix, 80 MB for the stem at
/// batch 32, went through memory twice per pass: 18 % of a DP training step with the fold).
fn forward(x: &FlexTensor, w: &FlexTensor, g: Geometry) -> FlexTensor {
    let x = x.to_contiguous();
    let w = w.to_contiguous();
    let phases = Phases::new(&g);
    let xs = phases.split(x.storage(), g.w);
    let weights = Operand::row_major(w.storage(), g.taps());
    let mut y = vec![0.0f32; g.batch * g.c_out * g.pixels()];
    y.par_chunks_mut(g.task_images() * g.c_out * g.pixels())
        .enumerate()
        .for_each(|(task, out)| {
            let b0 = task * g.task_images();
            let mut s = Scratch::new(&g);
            for rows in g.blocks(b0) {
                let len = rows.len() * g.ow;
                let cols = &mut s.cols[..g.taps() * len];
                unfold_rows(&xs, &g, &phases, rows.clone(), cols);
                let block = &mut s.block[..g.c_out * len];
                gemm_into(
                    g.c_out,
                    len,
                    g.taps(),
                    block,
                    false,
                    weights,
                    Operand::row_major(cols, len),
                );
                scatter_block(block, &g, rows, b0, out);
            }
        });
    flex_tensor(y, [g.batch, g.c_out, g.oh, g.ow])
}

/// The gradients of [`forward`] for the output gradient `dy` (NCHW): the weight's
/// (`dW = sum over blocks of dy cols^T`, each task's blocks in order, then the tasks in order)
/// and the input's (`dcols = W^T dy` per block, folded onto the input), each when asked for.
fn backward(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
    g: Geometry,
    want_dw: bool,
    want_dx: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    // The input is read only for the weight gradient (unfolded again).
    let x = want_dw.then(|| x.to_contiguous());
    let w = w.to_contiguous();
    let phases = Phases::new(&g);
    let xs = x.as_ref().map(|x| phases.split(x.storage(), g.w));
    let weights = Operand::row_major(w.storage(), g.taps());
    let dw_len = g.c_out * g.taps();
    let plane = g.c_in * g.h * g.w;
    let mut dx = vec![0.0f32; if want_dx { g.batch * plane } else { 0 }];
    let tasks = g.batch.div_ceil(g.task_images());
    let dx_chunks: Vec<&mut [f32]> = if want_dx {
        dx.chunks_mut(g.task_images() * plane).collect()
    } else {
        std::iter::repeat_with(<&mut [f32]>::default)
            .take(tasks)
            .collect()
    };
    let partials: Vec<Vec<f32>> = dx_chunks
        .into_par_iter()
        .zip(
            dy.storage()
                .par_chunks(g.task_images() * g.c_out * g.pixels()),
        )
        .enumerate()
        .map(|(task, (dx, dy))| {
            let b0 = task * g.task_images();
            let mut s = Scratch::new(&g);
            let mut dw = vec![0.0f32; if want_dw { dw_len } else { 0 }];
            for (n, rows) in g.blocks(b0).enumerate() {
                let len = rows.len() * g.ow;
                gather_block(dy, &g, rows.clone(), b0, &mut s.block[..g.c_out * len]);
                let block = &s.block[..g.c_out * len];
                if let Some(xs) = &xs {
                    let cols = &mut s.cols[..g.taps() * len];
                    unfold_rows(xs, &g, &phases, rows.clone(), cols);
                    let cols = Operand::row_major(cols, len).transposed();
                    gemm_into(
                        g.c_out,
                        g.taps(),
                        len,
                        &mut dw,
                        n > 0,
                        Operand::row_major(block, len),
                        cols,
                    );
                }
                if want_dx {
                    let dcols = &mut s.cols[..g.taps() * len];
                    gemm_into(
                        g.taps(),
                        len,
                        g.c_out,
                        dcols,
                        false,
                        weights.transposed(),
                        Operand::row_major(block, len),
                    );
                    fold_rows(dcols, &g, &phases, rows, b0, dx);
                }
            }
            dw
        })
        .collect();
    let dw = want_dw.then(|| {
        let mut sum = vec![0.0f32; dw_len];
        for p in &partials {
            for (s, v) in sum.iter_mut().zip(p) {
                *s += *v;
            }
        }
        sum
    });
    let dx = want_dx.then(|| phases.merge(dx, g.w));
    (dw, dx)
}

/// The autodiff node: the input and weight are kept; the unfolded blocks are rebuilt.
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
        let (dw, dx) = backward(&x, &w, &dy, g, node_w.is_some(), node_x.is_some());
        if let (Some(node), Some(dw)) = (node_w, dw) {
            grads.register::<Flex>(node.id, flex_tensor(dw, [g.c_out, g.c_in, g.kh, g.kw]));
        }
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, flex_tensor(dx, [g.batch, g.c_in, g.h, g.w]));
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
    fn blocks_that_split_images_and_tasks_of_several_images() {
        // The stem on 60 x 50 images: 30 output rows per image, blocks of 13 rows, so blocks
        // start inside images and end in the next; 10 images in 5 tasks of 2.
        let stem = layer(3, 8, 7, 2, [3, 3, 3, 3]);
        let g = Geometry::of(&stem, [10, 3, 60, 50]).unwrap();
        let blocks: Vec<_> = g.blocks(0).collect();
        assert!(blocks.len() > 2 && blocks.iter().any(|r| r.start % g.oh != 0));
        assert_eq!((g.task_images(), blocks.last().unwrap().end), (2, 2 * g.oh));
        check(&stem, random([10, 3, 60, 50], 11));
        // A deep stage's 3 x 3 maps: one block per task, 20 images in 7 tasks (the last of 2).
        let deep = layer(32, 16, 3, 1, [1, 1, 1, 1]);
        let g = Geometry::of(&deep, [20, 32, 3, 3]).unwrap();
        assert_eq!((g.task_images(), g.blocks(18).count()), (3, 1));
        check(&deep, random([20, 32, 3, 3], 12));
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
