//! The max over each cloud's points (`[clouds * n, c]` -> `[clouds, c]`) as one fused kernel each
//! way on the CPU backends.
//!
//! The point encoders max-pool every stage over each cloud's points. Through burn that is
//! `reshape([clouds, n, c]).max_dim(1)`: burn-flex walks each output channel's column with a
//! stride of `c` (one cache line per element) and, under autodiff, keeps the arg-max as an i64
//! tensor that the backward reshapes (a copy) and scatter-adds into a zero tensor. At 4096 points
//! that was 14 % of a training step (`perf`: the forward reduction 8.3 %, the index copy 3.4 %,
//! the scatter 2.3 %). Here the forward reads each cloud's rows once, front to back, keeping the
//! running maximum and its row for all channels at once; the backward writes each output
//! gradient to its row of a zero matrix.
//!
//! Bit for bit burn's result, forward and backward: the first row of the maximum wins a tie, a
//! NaN wins over numbers (the first NaN), and the gradient is `0 + g` at the arg-max (so a
//! gradient of -0 arrives as +0, as through burn's scatter-add). The maximum is exact, so how the
//! rows are split over threads changes nothing.
//!
//! Every other backend (the GPU ones) runs burn's operations (`specialize`).

use burn::backend::Flex;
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

/// Rows of one cloud that one parallel task scans (a training shard's 16 clouds of 4096 points
/// are 64 tasks; one cloud at inference still uses every core).
const TASK_ROWS: usize = 1024;

/// The maximum over each of `groups` consecutive blocks of rows of `y` (`[groups * n, c]`):
/// `[groups, c]`. `groups` must divide the rows (the caller's clouds of `n` points each).
pub fn max_over_groups<B: Backend>(y: Tensor<B, 2>, groups: usize) -> Tensor<B, 2> {
    let [rows, c] = y.dims();
    // (Zero channels or rows go to burn: the kernel's row chunks must not be empty.)
    let fused =
        y.dtype() == DType::F32 && c > 0 && groups > 0 && rows > 0 && rows.is_multiple_of(groups);
    if fused && is::<B, CpuAutodiff>() {
        let out = tracked(primitive::<CpuAutodiff, _, 2>(y), groups);
        return tensor::<CpuAutodiff, _, 2>(out);
    }
    if fused && is::<B, Flex>() {
        let (values, _) = forward(&primitive::<Flex, _, 2>(y), groups);
        return tensor::<Flex, _, 2>(flex_tensor(values, [groups, c]));
    }
    composed(y, groups)
}

/// The same map from burn's operations (the other backends, and the reference in `tests`).
pub fn composed<B: Backend>(y: Tensor<B, 2>, groups: usize) -> Tensor<B, 2> {
    let [rows, c] = y.dims();
    y.reshape([groups, rows / groups, c])
        .max_dim(1)
        .reshape([groups, c])
}

/// burn-flex's order on f32 for `max_dim`: `v` replaces the running best `b` when it is larger,
/// or NaN while `b` is not.
#[inline]
fn replaces(v: f32, b: f32) -> bool {
    (v > b) | (v.is_nan() & !b.is_nan())
}

/// The running maximum of rows `[start, end)` of one group (`rows`: that group's matrix) and the
/// row (within the group) where each channel's maximum first occurs.
fn scan(rows: &[f32], c: usize, start: usize, end: usize) -> (Vec<f32>, Vec<u32>) {
    let mut best = rows[start * c..][..c].to_vec();
    let mut at = vec![start as u32; c];
    for r in start + 1..end {
        let (row, r) = (&rows[r * c..][..c], r as u32);
        for ((b, a), &v) in best.iter_mut().zip(&mut at).zip(row) {
            // Selects, not a branch: the loop vectorises (1.4x on 4096 x 64, one core).
            let take = replaces(v, *b);
            *b = if take { v } else { *b };
            *a = if take { r } else { *a };
        }
    }
    (best, at)
}

/// The maxima (`[groups, c]`, row-major) and their rows within each group.
fn forward(y: &FlexTensor, groups: usize) -> (Vec<f32>, Vec<u32>) {
    let y = y.to_contiguous();
    let shape = y.layout().shape().clone();
    let (rows, c) = (shape[0], shape[1]);
    let n = rows / groups;
    let data: &[f32] = y.storage();
    // Every group is cut into the same row ranges, so the tasks of group `g` are the `g`-th run
    // of `per_group` in the list.
    let ranges: Vec<(usize, usize)> = (0..n)
        .step_by(TASK_ROWS)
        .map(|s| (s, (s + TASK_ROWS).min(n)))
        .collect();
    let per_group = ranges.len();
    let partial: Vec<(Vec<f32>, Vec<u32>)> = (0..groups * per_group)
        .into_par_iter()
        .map(|t| {
            let (s, e) = ranges[t % per_group];
            scan(&data[t / per_group * n * c..][..n * c], c, s, e)
        })
        .collect();
    let mut values = Vec::with_capacity(groups * c);
    let mut at = Vec::with_capacity(groups * c);
    for group in partial.chunks(per_group) {
        // The row ranges in order: a later range's maximum wins only where a sequential scan
        // would have taken it (strictly larger, or the first NaN).
        let (mut best, mut rows_at) = group[0].clone();
        for (next_best, next_at) in &group[1..] {
            for ((b, a), (&v, &r)) in best
                .iter_mut()
                .zip(&mut rows_at)
                .zip(next_best.iter().zip(next_at))
            {
                if replaces(v, *b) {
                    *b = v;
                    *a = r;
                }
            }
        }
        values.extend_from_slice(&best);
        at.extend_from_slice(&rows_at);
    }
    (values, at)
}

/// The input gradient: `0 + grad[g, ch]` at row `at[g, ch]` of group `g`, zero elsewhere.
fn backward(grad: FlexTensor, at: &[u32], groups: usize, n: usize) -> FlexTensor {
    let grad = grad.to_contiguous();
    let gs: &[f32] = grad.storage();
    let c = gs.len() / groups;
    let mut dx = vec![0.0f32; groups * n * c];
    dx.par_chunks_mut(n * c)
        .zip(gs.par_chunks(c).zip(at.par_chunks(c)))
        .for_each(|(block, (g, rows))| {
            for (ch, (&v, &r)) in g.iter().zip(rows).enumerate() {
                block[r as usize * c + ch] = 0.0 + v;
            }
        });
    flex_tensor(dx, [groups * n, c])
}

/// The autodiff node: each maximum's row, the number of groups and their rows.
#[derive(Debug)]
struct MaxOverGroupsBackward;

impl Backward<Flex, 1> for MaxOverGroupsBackward {
    type State = (Vec<u32>, usize, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_y] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (at, groups, n) = ops.state;
        if let Some(node) = node_y {
            grads.register::<Flex>(node.id, backward(grad, &at, groups, n));
        }
    }
}

fn tracked(y: FloatTensor<CpuAutodiff>, groups: usize) -> FloatTensor<CpuAutodiff> {
    let [rows, c] = [
        y.primitive.layout().shape()[0],
        y.primitive.layout().shape()[1],
    ];
    let (values, at) = forward(&y.primitive, groups);
    let out = flex_tensor(values, [groups, c]);
    match MaxOverGroupsBackward
        .prepare::<NoCheckpointing>([y.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((at, groups, rows / groups), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

#[cfg(test)]
mod tests {
    use super::super::specialize::testing::{on_threads, random};
    use super::*;
    use burn::tensor::TensorData;

    type Ad = CpuAutodiff;

    /// Output and input gradient of `f` on `y`, the loss a fixed random weighting of the output.
    fn run(
        f: fn(Tensor<Ad, 2>, usize) -> Tensor<Ad, 2>,
        y: Tensor<Flex, 2>,
        groups: usize,
    ) -> (TensorData, TensorData) {
        let y = Tensor::<Ad, 2>::from_inner(y).require_grad();
        let c = y.dims()[1];
        let weights = random::<Ad, 2>([groups, c], 9, 0.0, 1.0);
        let out = f(y.clone(), groups);
        let grads = (out.clone() * weights).sum().backward();
        (out.inner().to_data(), y.grad(&grads).unwrap().to_data())
    }

    fn assert_same_as_burn(y: Tensor<Flex, 2>, groups: usize) {
        let ours = run(max_over_groups, y.clone(), groups);
        let burns = run(composed, y.clone(), groups);
        let dims = y.dims();
        assert_eq!(ours.0, burns.0, "maxima of {dims:?} in {groups} groups");
        assert_eq!(ours.1, burns.1, "gradient of {dims:?} in {groups} groups");
        let inference = max_over_groups(y.clone(), groups).to_data();
        assert_eq!(inference, composed(y, groups).to_data(), "inference");
    }

    #[test]
    fn maxima_and_gradients_are_burns_bit_for_bit() {
        // Several tasks per group (4096 rows), one short group, one row per group, odd widths.
        for (rows, c, groups) in [(8192, 64, 2), (300, 24, 3), (7, 5, 7), (2500, 3, 1)] {
            assert_same_as_burn(random::<Flex, 2>([rows, c], 1, 0.0, 1.0), groups);
        }
    }

    /// ReLU outputs tie at zero everywhere; rounded values tie across task boundaries. The first
    /// row of a maximum must take the gradient, as in burn.
    #[test]
    fn ties_send_the_gradient_to_the_first_row() {
        let y = random::<Flex, 2>([4096, 16], 2, 0.0, 1.0);
        assert_same_as_burn(burn::tensor::activation::relu(y.clone() - 1.5), 2);
        assert_same_as_burn((y * 2.0).round(), 2);
        let constant = Tensor::<Flex, 2>::full([3000, 4], 0.25, &Default::default());
        assert_same_as_burn(constant.clone(), 1);
        let (_, grad) = run(max_over_groups, constant, 1);
        let grad = grad.to_vec::<f32>().unwrap();
        assert!(grad[..4].iter().all(|&g| g != 0.0), "row 0 takes it");
        assert!(grad[4..].iter().all(|&g| g == 0.0), "no other row does");
    }

    #[test]
    fn a_nan_wins_as_in_burn() {
        let mut v: Vec<f32> = (0..2048 * 3).map(|i| (i % 97) as f32).collect();
        v[1500 * 3 + 1] = f32::NAN; // in the second task of the only group
        v[1800 * 3 + 1] = f32::NAN;
        let y = Tensor::<Flex, 2>::from_data(TensorData::new(v, [2048, 3]), &Default::default());
        let out = max_over_groups(y.clone(), 1)
            .to_data()
            .to_vec::<f32>()
            .unwrap();
        assert!(out[1].is_nan() && !out[0].is_nan() && !out[2].is_nan());
        let ours = run(max_over_groups, y.clone(), 1);
        let burns = run(composed, y, 1);
        assert_eq!(ours.1, burns.1, "the gradient goes to the first NaN");
    }

    /// A known maximum: the largest value planted in each group is found at its row, and a
    /// group without it does not report it.
    #[test]
    fn planted_maxima_are_found() {
        let mut v = vec![0.0f32; 4 * 1500 * 2];
        v[(1500 + 1234) * 2] = 9.0; // group 1, row 1234, channel 0
        let y = Tensor::<Flex, 2>::from_data(TensorData::new(v, [6000, 2]), &Default::default());
        let out = max_over_groups(y, 4).to_data().to_vec::<f32>().unwrap();
        assert_eq!(out, vec![0.0, 0.0, 9.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let y = random::<Flex, 2>([8192, 8], 3, 0.0, 1.0);
        let one = on_threads(1, || run(max_over_groups, y.clone(), 2));
        let four = on_threads(4, || run(max_over_groups, y.clone(), 2));
        assert_eq!(one, four);
    }
}
