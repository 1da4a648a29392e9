//! 1-D convolutions of the U-Net as one matrix product each (im2col, then GEMM).
//!
//! burn 0.21's `flex` backend re-lays out the whole weight tensor on every convolution call (a
//! strided transpose of `[c_out, c_in, k]` to `[c_out, k, c_in]`) and then runs one GEMM per
//! batch element and output tile. For the U-Net's short sequences (horizon 16 and less) that
//! re-layout dominates: a 1024-channel kernel-5 convolution at batch 1 spends most of its time
//! copying 21 MB of weights. Here the input is unfolded instead, in the order the weights are
//! already stored (`[c_in, k]` rows), and the whole batch goes through a single GEMM against the
//! untouched weight matrix. Only generic tensor operations are used (pad, narrow, stack, reshape,
//! matmul), so every backend and autodiff get it for free.
//!
//! The functions take burn's own `Conv1d` / `ConvTranspose1d` modules, so parameters, their
//! initialisation, names and checkpoints are exactly burn's; only the forward pass differs.
//! `tests` pin both against burn's forward on random inputs.

use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::PaddingConfig1d;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

/// `x`: `[batch, c_in, length]` in any memory layout. Returns `[c_in * taps, batch * out_len]`
/// where row `c * taps + k` holds tap `k` of channel `c` (the weights' own order) for every
/// output position: `x_padded[c, b, o * stride + k]`.
fn unfold<B: Backend>(
    x: Tensor<B, 3>,
    taps: usize,
    stride: usize,
    pad: (usize, usize),
    out_len: usize,
) -> Tensor<B, 2> {
    let [batch, channels, length] = x.dims();
    // [c, b, l]: channel-major, so the unfolded rows are channels and the columns (b, o).
    let x = gradient_barrier(x).swap_dims(0, 1);
    // Phase layout: position p = q * stride + r lives at [.., q, r], so tap k of output o is
    // phase k % stride at row o + k / stride. Pad so every needed row exists.
    let rows = out_len + (taps - 1) / stride;
    let padded_len = rows * stride;
    let right = padded_len as isize - (length + pad.0) as isize;
    let x = if right >= 0 {
        x.pad([(pad.0, right as usize)], 0.0)
    } else {
        x.pad([(pad.0, 0)], 0.0).narrow(2, 0, padded_len)
    };
    let columns: Vec<Tensor<B, 3>> = if stride == 1 {
        (0..taps).map(|k| x.clone().narrow(2, k, out_len)).collect()
    } else {
        let phased = x.reshape([channels, batch, rows, stride]);
        (0..taps)
            .map(|k| {
                phased
                    .clone()
                    .narrow(3, k % stride, 1)
                    .narrow(2, k / stride, out_len)
                    .reshape([channels, batch, out_len])
            })
            .collect()
    };
    // [c, k, b, o] is contiguous after the stack, so the reshape is free.
    Tensor::stack::<4>(columns, 1).reshape([channels * taps, batch * out_len])
}

/// From this many output columns (batch x output length) on, the product is computed transposed.
/// The GEMM (the `gemm` crate, column-major) then streams the weights as they are stored instead
/// of packing them, which made full-size training 1.55 times faster (25.6 to 16.5 s per batch of
/// 32, `idp3 bench policy --profile paper`); at batch 1 (a few columns) the plain orientation is
/// faster (58 against 64 ms per chunk, `--profile cpu`).
const TRANSPOSED_MIN_COLUMNS: usize = 64;

/// Identity in the forward pass; in the backward pass it makes the incoming gradient contiguous.
/// The gradient that reaches a convolution's input is a strided view (of the swaps, pads and
/// slices above), and burn's CPU backend adds and masks strided tensors element by element; one
/// tiled copy here is cheaper. (A reshape of a strided tensor copies it; of a contiguous one, it
/// is free.)
fn gradient_barrier<B: Backend>(x: Tensor<B, 3>) -> Tensor<B, 3> {
    let dims = x.dims();
    x.reshape(dims)
}

/// `Conv1d::forward` as one GEMM for what the U-Net uses: any kernel and stride, explicit or
/// valid padding, dilation 1, one group. Anything else goes to burn's own forward.
/// `x`: `[batch, c_in, length]` -> `[batch, c_out, out]`.
pub fn conv1d<B: Backend>(conv: &Conv1d<B>, x: Tensor<B, 3>) -> Tensor<B, 3> {
    conv1d_concat(conv, vec![x])
}

/// [`conv1d`] of the channel-concatenation of `parts` (all `[batch, c_i, length]`), without
/// materialising it: the parts' unfolded rows are stacked, which is the same matrix.
/// On the CPU backends the whole convolution is one fused autodiff node (`conv1d`, the same
/// numbers bit for bit); elsewhere it is composed from burn's operations.
pub fn conv1d_concat<B: Backend>(conv: &Conv1d<B>, parts: Vec<Tensor<B, 3>>) -> Tensor<B, 3> {
    let Some(pad) = gemm_padding(conv) else {
        return conv.forward(concat_channels(parts));
    };
    #[cfg(test)]
    if tests::COMPOSED_ONLY.get() {
        return composed(conv, parts, pad);
    }
    match super::conv1d::fused(conv, parts, pad, TRANSPOSED_MIN_COLUMNS) {
        Ok(y) => y,
        Err(parts) => composed(conv, parts, pad),
    }
}

/// [`conv1d_concat`] from burn's generic operations only, on every backend (the fused node's
/// reference in its tests).
pub fn conv1d_concat_composed<B: Backend>(
    conv: &Conv1d<B>,
    parts: Vec<Tensor<B, 3>>,
) -> Tensor<B, 3> {
    match gemm_padding(conv) {
        Some(pad) => composed(conv, parts, pad),
        None => conv.forward(concat_channels(parts)),
    }
}

/// The left and right padding of a convolution the GEMM path covers: explicit or valid
/// padding, dilation 1, one group. `Same` padding (it depends on the length), dilation and
/// groups go to burn's own forward.
fn gemm_padding<B: Backend>(conv: &Conv1d<B>) -> Option<(usize, usize)> {
    match &conv.padding {
        PaddingConfig1d::Explicit(left, right) if conv.dilation == 1 && conv.groups == 1 => {
            Some((*left, *right))
        }
        PaddingConfig1d::Valid if conv.dilation == 1 && conv.groups == 1 => Some((0, 0)),
        _ => None,
    }
}

fn composed<B: Backend>(
    conv: &Conv1d<B>,
    parts: Vec<Tensor<B, 3>>,
    pad: (usize, usize),
) -> Tensor<B, 3> {
    let [batch, _, length] = parts[0].dims();
    let weight = conv.weight.val();
    let [c_out, c_in, taps] = weight.dims();
    let stride = conv.stride;
    let out_len = (length + pad.0 + pad.1 - taps) / stride + 1;
    let columns: Vec<Tensor<B, 2>> = parts
        .into_iter()
        .map(|x| {
            if taps == 1 && stride == 1 && pad == (0, 0) {
                // A pointwise convolution needs no unfolding: [c, b * l] directly.
                let c = x.dims()[1];
                gradient_barrier(x)
                    .swap_dims(0, 1)
                    .reshape([c, batch * length])
            } else {
                unfold(x, taps, stride, pad, out_len)
            }
        })
        .collect();
    let columns = if columns.len() == 1 {
        columns.into_iter().next().expect("one part")
    } else {
        Tensor::cat(columns, 0)
    };
    let weight = weight.reshape([c_out, c_in * taps]);
    if batch * out_len < TRANSPOSED_MIN_COLUMNS {
        let product = weight.matmul(columns);
        let product = match &conv.bias {
            Some(bias) => product + bias.val().reshape([c_out, 1]),
            None => product,
        };
        return contiguous_batch_major(product.reshape([c_out, batch, out_len]));
    }
    // Transposed, [b * o, c_in * k] x [c_in * k, c_out]: both operands are column-major views.
    let product = columns.transpose().matmul(weight.transpose());
    let product = match &conv.bias {
        Some(bias) => product + bias.val().reshape([1, c_out]),
        None => product,
    };
    product
        .reshape([batch, out_len, c_out])
        .swap_dims(1, 2)
        .reshape([batch, c_out, out_len])
}

/// The channel-concatenation of `parts` (no copy for a single part).
pub fn concat_channels<B: Backend>(parts: Vec<Tensor<B, 3>>) -> Tensor<B, 3> {
    if parts.len() == 1 {
        parts.into_iter().next().expect("one part")
    } else {
        Tensor::cat(parts, 1)
    }
}

/// `[c, b, l]` -> `[b, c, l]`, materialised: the next layers add and normalise it, and burn's CPU
/// backend adds two non-contiguous tensors element by element through a generic strided iterator
/// (several times slower than one tiled transpose copy here).
fn contiguous_batch_major<B: Backend>(x: Tensor<B, 3>) -> Tensor<B, 3> {
    let [c, b, l] = x.dims();
    // A reshape of a non-contiguous tensor copies it into row-major order.
    x.swap_dims(0, 1).reshape([b, c, l])
}

/// `ConvTranspose1d::forward` as one GEMM and an overlap-add, for one group, dilation 1 and no
/// output padding (anything else goes to burn's own forward). The GEMM gives every (output channel, tap) pair for every input position;
/// tap `k` of input `l` lands on full-output position `l * stride + k`, which is phase
/// `k % stride` at row `l + k / stride`. Each phase is a sum of shifted tap rows; interleaving the
/// phases and cropping the padding gives burn's (and PyTorch's) output.
/// On the CPU backends it is one fused autodiff node (`conv_transpose1d`, the same numbers bit
/// for bit).
pub fn conv_transpose1d<B: Backend>(conv: &ConvTranspose1d<B>, x: Tensor<B, 3>) -> Tensor<B, 3> {
    if !transposed_gemm_covers(conv) {
        return conv.forward(x);
    }
    match super::conv_transpose1d::fused(conv, x) {
        Ok(y) => y,
        Err(x) => transposed_composed(conv, x),
    }
}

/// [`conv_transpose1d`] from burn's generic operations only (the fused node's reference).
pub fn conv_transpose1d_composed<B: Backend>(
    conv: &ConvTranspose1d<B>,
    x: Tensor<B, 3>,
) -> Tensor<B, 3> {
    if !transposed_gemm_covers(conv) {
        return conv.forward(x);
    }
    transposed_composed(conv, x)
}

/// Whether the GEMM path covers a transposed convolution: one group, dilation 1, no output
/// padding (anything else goes to burn's own forward).
fn transposed_gemm_covers<B: Backend>(conv: &ConvTranspose1d<B>) -> bool {
    conv.dilation == 1 && conv.groups == 1 && conv.padding_out == 0
}

fn transposed_composed<B: Backend>(conv: &ConvTranspose1d<B>, x: Tensor<B, 3>) -> Tensor<B, 3> {
    let [batch, c_in, length] = x.dims();
    let weight = conv.weight.val();
    let [_, c_out, taps] = weight.dims();
    let (stride, pad) = (conv.stride, conv.padding);
    let x = gradient_barrier(x)
        .swap_dims(0, 1)
        .reshape([c_in, batch * length]);
    // [c_out * k, c_in] (a transposed view) x [c_in, b * l] -> [c_out, k, b, l].
    let taps_out = weight
        .reshape([c_in, c_out * taps])
        .transpose()
        .matmul(x)
        .reshape([c_out, taps, batch, length]);
    let rows = length + (taps - 1) / stride;
    let phases: Vec<Tensor<B, 3>> = (0..stride)
        .map(|phase| {
            let mut sum: Option<Tensor<B, 3>> = None;
            for k in (phase..taps).step_by(stride) {
                let shift = k / stride;
                let tap = taps_out
                    .clone()
                    .narrow(1, k, 1)
                    .reshape([c_out, batch, length])
                    .pad([(shift, rows - length - shift)], 0.0);
                sum = Some(match sum {
                    Some(s) => s + tap,
                    None => tap,
                });
            }
            sum.unwrap_or_else(|| Tensor::zeros([c_out, batch, rows], &taps_out.device()))
        })
        .collect();
    let full_len = (length - 1) * stride + taps;
    let out_len = full_len - 2 * pad;
    let full = Tensor::stack::<4>(phases, 3).reshape([c_out, batch, rows * stride]);
    let out = full.narrow(2, pad, out_len);
    let out = match &conv.bias {
        Some(bias) => out + bias.val().reshape([c_out, 1, 1]),
        None => out,
    };
    contiguous_batch_major(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::backend::{Autodiff, Flex};
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::tensor::{Distribution, Tensor};

    type B = Flex;

    thread_local! {
        /// Makes [`conv1d_concat`] on this thread take the composed path (whole-network tests).
        pub(crate) static COMPOSED_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }

    fn max_abs_diff(a: Tensor<B, 3>, b: Tensor<B, 3>) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).abs().max().into_scalar()
    }

    fn input(dims: [usize; 3]) -> Tensor<B, 3> {
        Tensor::random(dims, Distribution::Normal(0.0, 1.0), &Default::default())
    }

    #[test]
    fn gemm_conv1d_equals_burns_forward() {
        let device = Default::default();
        // (c_in, c_out, kernel, stride, padding, length): the U-Net's blocks, its downsampling
        // convolution, pointwise layers, odd lengths and valid padding.
        let cases = [
            (7, 16, 5, 1, 2, 16),
            (16, 16, 3, 2, 1, 16),
            (16, 16, 3, 2, 1, 7),
            (16, 5, 1, 1, 0, 8),
            (4, 6, 5, 1, 0, 9),
            (6, 8, 4, 3, 2, 13),
        ];
        for (c_in, c_out, kernel, stride, pad, length) in cases {
            let conv = Conv1dConfig::new(c_in, c_out, kernel)
                .with_stride(stride)
                .with_padding(PaddingConfig1d::Explicit(pad, pad))
                .init::<B>(&device);
            // Batch 3 takes the plain product, batch 11 the transposed one.
            for batch in [3, 11] {
                let x = input([batch, c_in, length]);
                let diff = max_abs_diff(conv.forward(x.clone()), conv1d(&conv, x));
                assert!(
                    diff < 1e-4,
                    "{c_in}->{c_out} k{kernel} s{stride} p{pad} l{length} b{batch}: {diff}"
                );
            }
        }
    }

    #[test]
    fn convolutions_outside_the_gemm_path_fall_back_to_burns_forward() {
        let device = Default::default();
        let grouped = Conv1dConfig::new(8, 6, 3)
            .with_groups(2)
            .with_dilation(2)
            .with_padding(PaddingConfig1d::Explicit(2, 2))
            .init::<B>(&device);
        let x = input([2, 8, 10]);
        assert_eq!(
            max_abs_diff(grouped.forward(x.clone()), conv1d(&grouped, x)),
            0.0
        );
        let padded_out = ConvTranspose1dConfig::new([4, 6], 4)
            .with_stride(2)
            .with_padding(1)
            .with_padding_out(1)
            .init::<B>(&device);
        let x = input([2, 4, 5]);
        assert_eq!(
            max_abs_diff(
                padded_out.forward(x.clone()),
                conv_transpose1d(&padded_out, x)
            ),
            0.0
        );
    }

    #[test]
    fn gemm_conv1d_of_parts_equals_the_concatenation() {
        let device = Default::default();
        for kernel in [1, 5] {
            let conv = Conv1dConfig::new(10, 6, kernel)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init::<B>(&device);
            let (a, b) = (input([2, 4, 8]), input([2, 6, 8]));
            let joined = Tensor::cat(vec![a.clone(), b.clone()], 1);
            let diff = max_abs_diff(conv.forward(joined), conv1d_concat(&conv, vec![a, b]));
            assert!(diff < 1e-4, "kernel {kernel}: {diff}");
        }
    }

    #[test]
    fn gemm_conv_transpose1d_equals_burns_forward() {
        let device = Default::default();
        for (c_in, c_out, kernel, stride, pad, length) in [
            (16, 16, 4, 2, 1, 4),
            (8, 5, 4, 2, 1, 7),
            (6, 4, 3, 1, 1, 5),
            (6, 4, 5, 3, 0, 5),
        ] {
            let conv = ConvTranspose1dConfig::new([c_in, c_out], kernel)
                .with_stride(stride)
                .with_padding(pad)
                .init::<B>(&device);
            let x = input([2, c_in, length]);
            let diff = max_abs_diff(conv.forward(x.clone()), conv_transpose1d(&conv, x));
            assert!(
                diff < 1e-4,
                "{c_in}->{c_out} k{kernel} s{stride} p{pad} l{length}: {diff}"
            );
        }
    }

    #[test]
    fn gemm_convolutions_have_burns_gradients() {
        // Batch 2 takes the plain product, batch 12 the transposed one.
        for batch in [2, 12] {
            gradients_match(batch);
        }
    }

    fn gradients_match(batch: usize) {
        type A = Autodiff<Flex>;
        let device = Default::default();
        let conv = Conv1dConfig::new(6, 8, 5)
            .with_padding(PaddingConfig1d::Explicit(2, 2))
            .init::<A>(&device);
        let up = ConvTranspose1dConfig::new([8, 4], 4)
            .with_stride(2)
            .with_padding(1)
            .init::<A>(&device);
        let x: Tensor<A, 3> =
            Tensor::random([batch, 6, 8], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let ours = conv_transpose1d(&up, conv1d(&conv, x.clone()))
            .powi_scalar(2)
            .sum();
        let theirs = up.forward(conv.forward(x.clone())).powi_scalar(2).sum();
        let g_ours = ours.backward();
        let g_theirs = theirs.backward();
        let pairs = [
            (x.grad(&g_ours), x.grad(&g_theirs)),
            (
                conv.weight.val().grad(&g_ours),
                conv.weight.val().grad(&g_theirs),
            ),
            (
                up.weight.val().grad(&g_ours),
                up.weight.val().grad(&g_theirs),
            ),
        ];
        for (i, (a, b)) in pairs.into_iter().enumerate() {
            let (a, b) = (a.expect("gradient"), b.expect("gradient"));
            let scale = b.clone().abs().max().into_scalar().max(1.0);
            let diff = (a - b).abs().max().into_scalar() / scale;
            assert!(
                diff < 1e-4,
                "batch {batch}, gradient {i}: relative difference {diff}"
            );
        }
    }
}
