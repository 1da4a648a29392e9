//! The DP network: ResNet18-GN features and the state per frame as the U-Net's condition.

use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use super::config::{DpConfig, PretrainedMode};
use super::resnet::ResNetGn;
use crate::policy::common::diffusion::{diffusion_loss, sample_chunk, seeded_init};
use crate::policy::common::scheduler::DdimScheduler;
use crate::policy::common::unet::ConditionalUnet1d;
use crate::policy::PolicyError;
use crate::util::rng::Rng;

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

    /// The epsilon-prediction loss: the U-Net's output against the added noise (see
    /// [`diffusion_loss`]).
    pub fn loss(
        &self,
        sched: &DdimScheduler,
        cond: Tensor<B, 2>,
        actions: Tensor<B, 3>,
        rng: &mut Rng,
    ) -> Tensor<B, 1> {
        diffusion_loss(&self.unet, sched, cond, actions, rng)
    }

    /// DDIM sampling with epsilon prediction (see [`sample_chunk`]).
    pub fn sample(
        &self,
        sched: &DdimScheduler,
        inference_steps: usize,
        cond: Tensor<B, 2>,
        horizon: usize,
        action_dim: usize,
        rng: &mut Rng,
    ) -> Tensor<B, 3> {
        sample_chunk(
            &self.unet,
            sched,
            inference_steps,
            cond,
            horizon,
            action_dim,
            rng,
        )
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
