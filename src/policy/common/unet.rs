//! The conditional 1-D U-Net every method denoises with (FiLM-conditioned residual blocks, a
//! sinusoidal step embedding), in burn, generic over the backend
//! (`../shared/reference/idp3-reference.md` section 1.5).

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use super::mish::mish;
use super::{conv, norm};

fn conv1x1<B: Backend>(cin: usize, cout: usize, device: &B::Device) -> Conv1d<B> {
    Conv1dConfig::new(cin, cout, 1).init(device)
}

/// Conv1d -> GroupNorm -> Mish.
#[derive(Module, Debug)]
pub struct Conv1dBlock<B: Backend> {
    conv: Conv1d<B>,
    norm: GroupNorm<B>,
}

impl<B: Backend> Conv1dBlock<B> {
    pub fn new(cin: usize, cout: usize, kernel: usize, groups: usize, device: &B::Device) -> Self {
        Self {
            conv: Conv1dConfig::new(cin, cout, kernel)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            norm: GroupNormConfig::new(groups, cout).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        self.forward_concat(vec![x])
    }

    pub fn forward_concat(&self, parts: Vec<Tensor<B, 3>>) -> Tensor<B, 3> {
        mish(norm::group_norm(
            &self.norm,
            conv::conv1d_concat(&self.conv, parts),
        ))
    }
}

/// A residual block with FiLM conditioning after its first convolution block:
/// h = scale * block1(x) + bias with [scale, bias] = Linear(Mish(cond)); out = block2(h) + residual(x).
#[derive(Module, Debug)]
pub struct ConditionalResidualBlock<B: Backend> {
    block1: Conv1dBlock<B>,
    block2: Conv1dBlock<B>,
    cond_encoder: Linear<B>,
    residual: Option<Conv1d<B>>,
}

impl<B: Backend> ConditionalResidualBlock<B> {
    pub fn new(
        cin: usize,
        cout: usize,
        cond_dim: usize,
        kernel: usize,
        groups: usize,
        device: &B::Device,
    ) -> Self {
        Self {
            block1: Conv1dBlock::new(cin, cout, kernel, groups, device),
            block2: Conv1dBlock::new(cout, cout, kernel, groups, device),
            cond_encoder: LinearConfig::new(cond_dim, 2 * cout).init(device),
            residual: (cin != cout).then(|| conv1x1(cin, cout, device)),
        }
    }

    pub fn forward(&self, x: Tensor<B, 3>, cond: Tensor<B, 2>) -> Tensor<B, 3> {
        self.forward_concat(vec![x], cond)
    }

    /// The block on the channel-concatenation of `parts` (the up levels' `[x, skip]`), without
    /// materialising it: each convolution unfolds the parts into one matrix.
    pub fn forward_concat(&self, parts: Vec<Tensor<B, 3>>, cond: Tensor<B, 2>) -> Tensor<B, 3> {
        let h = self.block1.forward_concat(parts.clone());
        let [b, c, _] = h.dims();
        let film = self.cond_encoder.forward(mish(cond)).reshape([b, 2, c, 1]);
        let scale = film.clone().narrow(1, 0, 1).reshape([b, c, 1]);
        let bias = film.narrow(1, 1, 1).reshape([b, c, 1]);
        let h = self.block2.forward(h * scale + bias);
        let res = match &self.residual {
            Some(residual) => conv::conv1d_concat(residual, parts),
            None => conv::concat_channels(parts),
        };
        h + res
    }
}

/// The diffusion-step embedding: sinusoidal features (sin first), Linear -> Mish -> Linear.
#[derive(Module, Debug)]
pub struct StepEncoder<B: Backend> {
    fc1: Linear<B>,
    fc2: Linear<B>,
    dim: usize,
}

impl<B: Backend> StepEncoder<B> {
    pub fn new(dim: usize, device: &B::Device) -> Self {
        Self {
            fc1: LinearConfig::new(dim, 4 * dim).init(device),
            fc2: LinearConfig::new(4 * dim, dim).init(device),
            dim,
        }
    }

    /// `t`: [batch] diffusion timesteps (as floats) -> [batch, dim].
    pub fn forward(&self, t: Tensor<B, 1>) -> Tensor<B, 2> {
        let half = self.dim / 2;
        let device = t.device();
        let scale = (10_000f64).ln() / (half as f64 - 1.0);
        let freqs: Vec<f32> = (0..half)
            .map(|i| (-(i as f64) * scale).exp() as f32)
            .collect();
        let freqs = Tensor::<B, 1>::from_floats(freqs.as_slice(), &device).reshape([1, half]);
        let [b] = t.dims();
        let arg = t.reshape([b, 1]) * freqs;
        let emb = Tensor::cat(vec![arg.clone().sin(), arg.cos()], 1);
        self.fc2.forward(mish(self.fc1.forward(emb)))
    }
}

/// One level of the U-Net: two residual blocks and a resampling layer.
#[derive(Module, Debug)]
pub struct UnetLevel<B: Backend> {
    res1: ConditionalResidualBlock<B>,
    res2: ConditionalResidualBlock<B>,
    down: Option<Conv1d<B>>,
    up: Option<ConvTranspose1d<B>>,
}

/// The conditional 1-D U-Net of Diffusion Policy with FiLM in every residual block, including the
/// reference's topology: the first level's skip is pushed but never used, and both up levels
/// upsample (so the horizon must be divisible by 4 with three levels).
#[derive(Module, Debug)]
pub struct ConditionalUnet1d<B: Backend> {
    step_encoder: StepEncoder<B>,
    downs: Vec<UnetLevel<B>>,
    mids: Vec<ConditionalResidualBlock<B>>,
    ups: Vec<UnetLevel<B>>,
    final_block: Conv1dBlock<B>,
    final_conv: Conv1d<B>,
}

impl<B: Backend> ConditionalUnet1d<B> {
    pub fn new(
        action_dim: usize,
        global_cond_dim: usize,
        step_dim: usize,
        down_dims: &[usize],
        kernel: usize,
        groups: usize,
        device: &B::Device,
    ) -> Self {
        let cond_dim = step_dim + global_cond_dim;
        let mut dims = vec![action_dim];
        dims.extend_from_slice(down_dims);
        let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = in_out.len();
        let downs = in_out
            .iter()
            .enumerate()
            .map(|(i, &(din, dout))| UnetLevel {
                res1: ConditionalResidualBlock::new(din, dout, cond_dim, kernel, groups, device),
                res2: ConditionalResidualBlock::new(dout, dout, cond_dim, kernel, groups, device),
                down: (i + 1 < n).then(|| {
                    Conv1dConfig::new(dout, dout, 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
                up: None,
            })
            .collect();
        let mid = *down_dims.last().expect("at least one level");
        let mids = (0..2)
            .map(|_| ConditionalResidualBlock::new(mid, mid, cond_dim, kernel, groups, device))
            .collect();
        let ups = in_out[1..]
            .iter()
            .rev()
            .map(|&(din, dout)| UnetLevel {
                res1: ConditionalResidualBlock::new(
                    2 * dout,
                    din,
                    cond_dim,
                    kernel,
                    groups,
                    device,
                ),
                res2: ConditionalResidualBlock::new(din, din, cond_dim, kernel, groups, device),
                down: None,
                up: Some(
                    ConvTranspose1dConfig::new([din, din], 4)
                        .with_stride(2)
                        .with_padding(1)
                        .init(device),
                ),
            })
            .collect();
        let first = down_dims[0];
        Self {
            step_encoder: StepEncoder::new(step_dim, device),
            downs,
            mids,
            ups,
            final_block: Conv1dBlock::new(first, first, kernel, groups, device),
            final_conv: conv1x1(first, action_dim, device),
        }
    }

    /// `sample`: [batch, horizon, action_dim]; `t`: [batch]; `global_cond`: [batch, global_cond_dim].
    pub fn forward(
        &self,
        sample: Tensor<B, 3>,
        t: Tensor<B, 1>,
        global_cond: Tensor<B, 2>,
    ) -> Tensor<B, 3> {
        let cond = Tensor::cat(vec![self.step_encoder.forward(t), global_cond], 1);
        let mut x = sample.swap_dims(1, 2);
        let mut skips = Vec::with_capacity(self.downs.len());
        for level in &self.downs {
            x = level.res1.forward(x, cond.clone());
            x = level.res2.forward(x, cond.clone());
            skips.push(x.clone());
            if let Some(down) = &level.down {
                x = conv::conv1d(down, x);
            }
        }
        for m in &self.mids {
            x = m.forward(x, cond.clone());
        }
        for level in &self.ups {
            let skip = skips.pop().expect("one skip per down level");
            x = level.res1.forward_concat(vec![x, skip], cond.clone());
            x = level.res2.forward(x, cond.clone());
            if let Some(up) = &level.up {
                x = conv::conv_transpose1d(up, x);
            }
        }
        conv::conv1d(&self.final_conv, self.final_block.forward(x)).swap_dims(1, 2)
    }
}
