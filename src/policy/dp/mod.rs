//! The image Diffusion Policy baseline (DP) the paper compares against: a ResNet18 with GroupNorm
//! on the RGB image (`resnet`), its features concatenated with the min-max normalised state per
//! observation step as the global condition of the same conditional U-Net as iDP3, trained with
//! epsilon prediction (the one difference from DP3 its author names) and sampled with DDIM.
//!
//! Images: the demonstrations' 224 x 224 RGB is resized to `image_size` (224 in `paper`, so a
//! no-op), then augmented as [`DpAugmentation`] says. `Reference` (both profiles) is iDP3's DP
//! (`model/vision/timm_obs_encoder.py`): a random crop of `crop_size` (212 of 224, 0.95), resized
//! back to `image_size`, a random rotation within ±5° (nearest pixel, black fill), colour jitter
//! (brightness, contrast, saturation, hue, in that order), all in the encoder's forward, so one
//! draw per batch (per training shard here) and a fresh draw at every inference call, which
//! therefore encodes all its observation frames again. `TrainingCrop` (what this harness did
//! before, kept for its checkpoints) crops per training sample, jitters, and takes the centre crop
//! without jitter at inference, which makes per-frame features cacheable. Draws come from the
//! harness's seeded generators. Pixels are mapped to [-1, 1] (DP's image range normaliser) or,
//! with a pretrained encoder, to ImageNet's mean and standard deviation, which torchvision weights
//! expect. The state enters unnormalised, as the reference's identity normaliser for `agent_pos`
//! (`normalize_state` restores the min-max normaliser of older runs).
//!
//! Pretrained encoders (`pretrained` in [`DpConfig`]): a ResNet18 safetensors file with
//! torchvision key names (see `resnet` for the keys and the BatchNorm statistics), loaded at the
//! start of training, either `frozen` (its parameters get no gradients and never change) or
//! `fine_tuned` (trained with the rest). The weights then live in the checkpoint, so loading a
//! trained policy does not read the file again.
//!
//! - `config`: [`DpConfig`] and its augmentation, jitter and pretrained-encoder settings.
//! - `resnet`: ResNet18 with GroupNorm. `image`: the image pipeline (crop, resize, rotation,
//!   jitter). `model`: [`DpModel`]. `policy`: [`DpPolicy`] and its checkpoint files. `task`:
//!   training batches from episodes.

pub mod config;
pub mod image;
pub mod model;
pub mod policy;
pub mod resnet;
pub mod task;

pub use config::{
    ColorJitter, DpAugmentation, DpConfig, PretrainedEncoder, PretrainedMode,
    REFERENCE_ROTATION_DEG,
};
pub use image::{resize_square, rotate_nearest, Augment, ImagePipeline};
pub use model::{init_dp_model, DpModel};
pub use policy::{load_dp_checkpoint, save_dp_checkpoint, DpPolicy};
