//! The DP network: ResNet18-GN features and the state per frame as the U-Net's condition.

use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use super::config::{DpConfig, PretrainedMode};
use super::resnet::ResNetGn;
use crate::policy::common::diffusion::seeded_init;
use crate::policy::common::unet::ConditionalUnet1d;
use crate::policy::PolicyError;

/// The DP network: image encoder and U-Net.
#[derive(Module, Debug)]
pub struct DpModel<B: Backend> {
    pub encoder: ResNetGn<B>,
    pub unet: ConditionalUnet1d<B>,
}

impl<B: Backend> DpModel<B> {
    /// A model whose initial weights depend only on `seed` (no pretrained file is read).
    pub fn new_seeded(cfg: &DpConfig, device: &B::Device, seed: u64) -> Self {
        seeded_init(device, seed, || Self {
            encoder: ResNetGn::new(cfg.resnet_width, device),
            unet: ConditionalUnet1d::new(
                cfg.action_dim,
                cfg.global_cond_dim(),
                cfg.step_embed_dim,
                &cfg.down_dims,
                cfg.kernel_size,
                cfg.n_groups,
                device,
            ),
        })
    }

    /// Per-frame features: images [frames, 3, crop, crop], normalised state [frames, d].
    pub fn encode_frames(&self, images: Tensor<B, 4>, state: Tensor<B, 2>) -> Tensor<B, 2> {
        Tensor::cat(vec![self.encoder.forward(images), state], 1)
    }
}

/// A fresh DP model for training: seeded weights, then the pretrained encoder if configured
/// (frozen: its parameters stop requiring gradients).
pub fn init_dp_model<B: Backend>(
    cfg: &DpConfig,
    device: &B::Device,
    seed: u64,
) -> Result<DpModel<B>, PolicyError> {
    let mut model = DpModel::<B>::new_seeded(cfg, device, seed);
    if let Some(p) = &cfg.pretrained {
        model.encoder = model.encoder.load_safetensors(&p.path, &p.prefix, device)?;
        if p.mode == PretrainedMode::Frozen {
            model.encoder = model.encoder.no_grad();
        }
    }
    Ok(model)
}
