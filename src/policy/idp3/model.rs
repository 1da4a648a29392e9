//! The iDP3 model: point encoder and state MLP per frame, frames concatenated into the global
//! condition of the U-Net; sample-prediction loss and DDIM sampling from `common::diffusion`.
//!
//! Noise and timesteps are drawn from the harness's own seeded generator on the CPU and uploaded,
//! so training batches and sampling are deterministic for a seed on every backend.

use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use super::config::{EncoderKind, Idp3Config, DP3_ENCODER_DIMS};
use super::encoder::{MlpPointEncoder, PointEncoder, PyramidPointEncoder, StateMlp};
use crate::policy::common::diffusion::seeded_init;
use crate::policy::common::unet::ConditionalUnet1d;

#[derive(Module, Debug)]
pub struct Idp3Model<B: Backend> {
    pub points: PointEncoder<B>,
    pub state: StateMlp<B>,
    pub unet: ConditionalUnet1d<B>,
}

impl<B: Backend> Idp3Model<B> {
    /// A model with the initial weights of seed 0 (see [`Self::new_seeded`]).
    pub fn new(cfg: &Idp3Config, device: &B::Device) -> Self {
        Self::new_seeded(cfg, device, 0)
    }

    fn build(cfg: &Idp3Config, device: &B::Device) -> Self {
        Self {
            points: match cfg.encoder {
                EncoderKind::ConvPyramid => {
                    PointEncoder::MultiStage(PyramidPointEncoder::with_pyramid(
                        cfg.encoder_hidden,
                        cfg.encoder_out,
                        cfg.encoder_stages,
                        true,
                        device,
                    ))
                }
                EncoderKind::Conv => PointEncoder::MultiStage(PyramidPointEncoder::with_pyramid(
                    cfg.encoder_hidden,
                    cfg.encoder_out,
                    cfg.encoder_stages,
                    false,
                    device,
                )),
                EncoderKind::Linear => PointEncoder::Mlp(MlpPointEncoder::new(
                    &DP3_ENCODER_DIMS,
                    cfg.encoder_out,
                    false,
                    device,
                )),
                EncoderKind::LinearPyramid => PointEncoder::Mlp(MlpPointEncoder::new(
                    &DP3_ENCODER_DIMS,
                    cfg.encoder_out,
                    true,
                    device,
                )),
            },
            state: StateMlp::new(cfg.state_dim, cfg.state_hidden, cfg.state_out, device),
            unet: ConditionalUnet1d::new(
                cfg.action_dim,
                cfg.global_cond_dim(),
                cfg.step_embed_dim,
                &cfg.down_dims,
                cfg.kernel_size,
                cfg.n_groups,
                device,
            ),
        }
    }

    /// A model whose initial weights depend only on `seed` (see [`seeded_init`]).
    pub fn new_seeded(cfg: &Idp3Config, device: &B::Device, seed: u64) -> Self {
        seeded_init(device, seed, || Self::build(cfg, device))
    }

    /// Per-frame features: points [frames, n, 3], state [frames, state_dim] -> [frames, out + state_out].
    pub fn encode_frames(&self, points: Tensor<B, 3>, state: Tensor<B, 2>) -> Tensor<B, 2> {
        Tensor::cat(
            vec![self.points.forward(points), self.state.forward(state)],
            1,
        )
    }

    /// The global condition from `n_obs` frames per sample: points [b, n_obs, n, 3], state [b, n_obs, d].
    pub fn global_cond(&self, points: Tensor<B, 4>, state: Tensor<B, 3>) -> Tensor<B, 2> {
        let [b, t, n, c] = points.dims();
        let d = state.dims()[2];
        let f = self.encode_frames(points.reshape([b * t, n, c]), state.reshape([b * t, d]));
        let w = f.dims()[1];
        f.reshape([b, t * w])
    }
}
