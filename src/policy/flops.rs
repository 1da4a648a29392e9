//! The arithmetic a policy's forward pass does, counted layer by layer from its config: what
//! `idp3 bench policy` divides its measured rate by to say how much of the machine's peak the
//! training reaches. Each count walks the same structure as the network's constructor and counts
//! that structure's parameters too, so a test can check the walk against the real model's
//! parameter count: a count that drifts from the network fails it.
//!
//! Convention: one multiply-accumulate is two FLOPs; only the products of linear layers and
//! convolutions are counted (norms, activations, pooling and the loss are memory-bound and left
//! out, so the fraction of peak is an upper bound on useful arithmetic, not a flattering one).
//! A training sample costs three forward passes (the forward, and the backward's gradients with
//! respect to the activations and to the weights).

use serde::Serialize;

use super::dp::DpConfig;
use super::idp3::{EncoderKind, Idp3Config, DP3_ENCODER_DIMS};

/// Multiply-accumulates of one pass and the parameters of the layers that did them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Cost {
    pub macs: u64,
    pub params: u64,
}

impl std::ops::Add for Cost {
    type Output = Cost;
    fn add(self, o: Cost) -> Cost {
        Cost {
            macs: self.macs + o.macs,
            params: self.params + o.params,
        }
    }
}

impl std::iter::Sum for Cost {
    fn sum<I: Iterator<Item = Cost>>(iter: I) -> Cost {
        iter.fold(Cost::default(), |a, b| a + b)
    }
}

/// A cost with its parameters but no arithmetic (norm affines).
fn params_only(params: usize) -> Cost {
    Cost {
        macs: 0,
        params: params as u64,
    }
}

/// A linear layer `i -> o` applied to `rows` rows.
fn linear(i: usize, o: usize, bias: bool, rows: usize) -> Cost {
    Cost {
        macs: (i * o * rows) as u64,
        params: (i * o + if bias { o } else { 0 }) as u64,
    }
}

/// A 1-D convolution with `taps` taps and a bias, producing `out_len` positions.
fn conv1d(cin: usize, cout: usize, taps: usize, out_len: usize) -> Cost {
    Cost {
        macs: (cin * cout * taps * out_len) as u64,
        params: (cin * cout * taps + cout) as u64,
    }
}

/// A transposed 1-D convolution with a bias over `in_len` input positions.
fn conv_transpose1d(cin: usize, cout: usize, taps: usize, in_len: usize) -> Cost {
    Cost {
        macs: (cin * cout * taps * in_len) as u64,
        params: (cin * cout * taps + cout) as u64,
    }
}

/// Per-sample forward and training FLOPs of a policy.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct SampleFlops {
    /// Observation encoder (all observation frames of one sample).
    pub encoder_macs: u64,
    /// Denoising U-Net, one pass (a training sample runs it once).
    pub unet_macs: u64,
    /// One forward pass of a training sample: 2 x (encoder + U-Net) MACs.
    pub forward_flops: u64,
    /// Forward and backward: 3 x `forward_flops`.
    pub train_flops: u64,
    /// Parameters the walk counted (equals the model's `num_params`).
    pub params: u64,
}

impl SampleFlops {
    fn new(encoder: Cost, unet: Cost) -> Self {
        let forward = 2 * (encoder.macs + unet.macs);
        Self {
            encoder_macs: encoder.macs,
            unet_macs: unet.macs,
            forward_flops: forward,
            train_flops: 3 * forward,
            params: encoder.params + unet.params,
        }
    }
}

/// The U-Net of a config: iDP3's and DP's configs name its sizes alike.
macro_rules! unet_of {
    ($cfg:expr) => {
        unet(
            $cfg.action_dim,
            $cfg.global_cond_dim(),
            $cfg.step_embed_dim,
            &$cfg.down_dims,
            $cfg.kernel_size,
            $cfg.horizon,
        )
    };
}

/// iDP3 / DP3 (point encoder and state MLP per observation frame, then the U-Net).
pub fn idp3(cfg: &Idp3Config) -> SampleFlops {
    let n = cfg.num_points;
    let frames = cfg.n_obs_steps;
    let points = match cfg.encoder {
        EncoderKind::ConvPyramid => multi_stage_encoder(cfg, n, true),
        EncoderKind::Conv => multi_stage_encoder(cfg, n, false),
        EncoderKind::Linear => mlp_encoder(cfg.encoder_out, n, false),
        EncoderKind::LinearPyramid => mlp_encoder(cfg.encoder_out, n, true),
    };
    let state = linear(cfg.state_dim, cfg.state_hidden, true, 1)
        + linear(cfg.state_hidden, cfg.state_out, true, 1);
    SampleFlops::new(over_frames(points + state, frames), unet_of!(cfg))
}

/// The image Diffusion Policy (ResNet18 per observation frame on the crop, then the U-Net).
pub fn dp(cfg: &DpConfig) -> SampleFlops {
    let per_frame = resnet18(cfg.resnet_width, cfg.input_size());
    SampleFlops::new(over_frames(per_frame, cfg.n_obs_steps), unet_of!(cfg))
}

/// A per-frame encoder's cost over a sample's `frames` observation frames (same parameters).
fn over_frames(per_frame: Cost, frames: usize) -> Cost {
    Cost {
        macs: per_frame.macs * frames as u64,
        params: per_frame.params,
    }
}

/// iDP3's per-point encoder over `n` points of one frame (`PyramidPointEncoder`).
fn multi_stage_encoder(cfg: &Idp3Config, n: usize, pyramid: bool) -> Cost {
    let (h, stages) = (cfg.encoder_hidden, cfg.encoder_stages);
    let per_stage = linear(h, h, true, n) + linear(h, h, true, n) + linear(h, h, false, 1);
    let kept = if pyramid { stages } else { 1 };
    linear(3, h, true, n)
        + (0..stages).map(|_| per_stage).sum()
        + linear(kept * h, cfg.encoder_out, true, n)
}

/// DP3's MLP encoder (`MlpPointEncoder`): linear + LayerNorm per width, max-pool, projection.
fn mlp_encoder(out: usize, n: usize, pyramid: bool) -> Cost {
    let mut cost = Cost::default();
    let mut prev = 3;
    for &d in &DP3_ENCODER_DIMS {
        cost = cost + linear(prev, d, true, n) + params_only(2 * d);
        prev = d;
    }
    let width = if pyramid {
        DP3_ENCODER_DIMS.iter().sum()
    } else {
        prev
    };
    cost + linear(width, out, true, 1) + params_only(2 * out)
}

/// One `ConditionalResidualBlock` at sequence length `len`.
fn residual_block(cin: usize, cout: usize, cond: usize, taps: usize, len: usize) -> Cost {
    let norm = params_only(2 * cout);
    conv1d(cin, cout, taps, len)
        + norm
        + conv1d(cout, cout, taps, len)
        + norm
        + linear(cond, 2 * cout, true, 1)
        + if cin != cout {
            conv1d(cin, cout, 1, len)
        } else {
            Cost::default()
        }
}

/// `ConditionalUnet1d` over a horizon of `horizon` steps.
fn unet(
    action_dim: usize,
    global_cond: usize,
    step_dim: usize,
    down_dims: &[usize],
    taps: usize,
    horizon: usize,
) -> Cost {
    let cond = step_dim + global_cond;
    let mut dims = vec![action_dim];
    dims.extend_from_slice(down_dims);
    let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
    let levels = in_out.len();
    let step = linear(step_dim, 4 * step_dim, true, 1) + linear(4 * step_dim, step_dim, true, 1);
    let mut cost = step;
    let mut len = horizon;
    for (i, &(din, dout)) in in_out.iter().enumerate() {
        cost = cost
            + residual_block(din, dout, cond, taps, len)
            + residual_block(dout, dout, cond, taps, len);
        if i + 1 < levels {
            len /= 2;
            cost = cost + conv1d(dout, dout, 3, len);
        }
    }
    let mid = *down_dims.last().expect("at least one level");
    for _ in 0..2 {
        cost = cost + residual_block(mid, mid, cond, taps, len);
    }
    for &(din, dout) in in_out[1..].iter().rev() {
        cost = cost
            + residual_block(2 * dout, din, cond, taps, len)
            + residual_block(din, din, cond, taps, len)
            + conv_transpose1d(din, din, 4, len);
        len *= 2;
    }
    let first = down_dims[0];
    cost + conv1d(first, first, taps, len)
        + params_only(2 * first)
        + conv1d(first, action_dim, 1, len)
}

/// Output size of a 2-D convolution or pool along one side.
fn out_side(side: usize, taps: usize, stride: usize, pad: usize) -> usize {
    (side + 2 * pad - taps) / stride + 1
}

/// A bias-free 2-D convolution `cin -> cout` (square kernel) producing `side x side` outputs.
fn conv2d(cin: usize, cout: usize, taps: usize, side: usize) -> Cost {
    Cost {
        macs: (cin * cout * taps * taps * side * side) as u64,
        params: (cin * cout * taps * taps) as u64,
    }
}

/// ResNet18 with GroupNorm (`ResNetGn`) on a `side x side` image, without the classifier.
fn resnet18(width: usize, side: usize) -> Cost {
    let mut side = out_side(side, 7, 2, 3);
    let mut cost = conv2d(3, width, 7, side) + params_only(2 * width);
    side = out_side(side, 3, 2, 1);
    let mut cin = width;
    for stage in 0..4 {
        let cout = width << stage;
        for block in 0..2 {
            let stride = if stage > 0 && block == 0 { 2 } else { 1 };
            let input = if block == 0 { cin } else { cout };
            let out = out_side(side, 3, stride, 1);
            cost = cost
                + conv2d(input, cout, 3, out)
                + params_only(2 * cout)
                + conv2d(cout, cout, 3, out)
                + params_only(2 * cout);
            if stride != 1 || input != cout {
                cost = cost + conv2d(input, cout, 1, out) + params_only(2 * cout);
            }
            side = out;
        }
        cin = cout;
    }
    cost
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::dp::DpModel;
    use crate::policy::idp3::Idp3Model;
    use burn::backend::Flex;
    use burn::module::Module;

    fn idp3_params(cfg: &Idp3Config) -> u64 {
        Idp3Model::<Flex>::new(cfg, &Default::default()).num_params() as u64
    }

    /// The walk visits exactly the model's layers: its parameter count is the model's, for every
    /// encoder kind and both profiles (a layer added to the network but not to the count fails).
    #[test]
    fn the_count_walks_every_layer_of_the_network() {
        for base in [Idp3Config::cpu(), Idp3Config::paper(), Idp3Config::dp3()] {
            for encoder in [
                EncoderKind::ConvPyramid,
                EncoderKind::Conv,
                EncoderKind::Linear,
                EncoderKind::LinearPyramid,
            ] {
                let cfg = Idp3Config {
                    encoder,
                    ..base.clone()
                };
                assert_eq!(idp3(&cfg).params, idp3_params(&cfg), "{encoder:?}");
            }
        }
        for cfg in [DpConfig::cpu(), DpConfig::paper()] {
            let model = DpModel::<Flex>::new_seeded(&cfg, &Default::default(), 0);
            assert_eq!(dp(&cfg).params, model.num_params() as u64);
        }
    }

    /// Known figures: torchvision's ResNet18 trunk does 1.81 G MACs on a 224 x 224 image; iDP3's
    /// per-point work scales with the points, the U-Net's does not.
    #[test]
    fn counts_match_known_figures_and_scale_with_the_input() {
        let r = resnet18(64, 224);
        assert!((1.80e9..1.83e9).contains(&(r.macs as f64)), "{}", r.macs);
        let cpu = Idp3Config::cpu();
        let double = Idp3Config {
            num_points: 2 * cpu.num_points,
            ..cpu.clone()
        };
        let (a, b) = (idp3(&cpu), idp3(&double));
        assert_eq!(a.unet_macs, b.unet_macs);
        let per_frame_state = (cpu.state_dim * cpu.state_hidden + cpu.state_hidden * cpu.state_out)
            as u64
            * cpu.n_obs_steps as u64;
        let global =
            (cpu.encoder_stages * cpu.encoder_hidden * cpu.encoder_hidden * cpu.n_obs_steps) as u64;
        assert_eq!(
            b.encoder_macs - per_frame_state - global,
            2 * (a.encoder_macs - per_frame_state - global)
        );
        assert_eq!(a.train_flops, 3 * a.forward_flops);
    }
}
