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

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::diffusion::{normal_tensor, seeded_init};
use super::network::ConditionalUnet1d;
use super::normalizer::Normalizer;
use super::resnet::ResNetGn;
use super::runtime::{load_weights, save_weights, ObsNormalizer, Observation, Policy, PolicyError};
use super::sampler::{window_frames, windows, Window};
use super::scheduler::{DdimScheduler, DdimVariant, Prediction};
use super::train::{write_json, EpisodeData, TrainTask};
use crate::util::rng::Rng;

/// How a pretrained encoder is used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PretrainedMode {
    /// The file's weights stay as they are (no gradients).
    Frozen,
    /// The file's weights initialise the encoder, which trains with the rest.
    FineTuned,
}

/// A user-supplied ResNet18 weight file (safetensors, torchvision key names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainedEncoder {
    pub path: PathBuf,
    pub mode: PretrainedMode,
    /// Prepended to every key (e.g. `module.convnet.` for R3M's files); empty by default.
    #[serde(default)]
    pub prefix: String,
}

/// Colour jitter ranges (torchvision's meaning: factors drawn from [1 - x, 1 + x], hue shift
/// from [-hue, hue] turns). DP's values by default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl Default for ColorJitter {
    fn default() -> Self {
        Self {
            brightness: 0.3,
            contrast: 0.4,
            saturation: 0.5,
            hue: 0.08,
        }
    }
}

/// How DP augments its images (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DpAugmentation {
    /// iDP3's DP: random crop, resize back, rotation within ±[`REFERENCE_ROTATION_DEG`], jitter,
    /// in training and at inference, one draw per batch; the network sees `image_size`.
    Reference,
    /// Random crop and jitter per training sample, centre crop at inference; the network sees
    /// `crop_size`.
    TrainingCrop,
}

impl DpAugmentation {
    fn training_crop() -> Self {
        DpAugmentation::TrainingCrop
    }
}

fn normalize_state_of_older_runs() -> bool {
    true
}

/// The reference's `RandomRotation` range, degrees either way.
pub const REFERENCE_ROTATION_DEG: f32 = 5.0;

/// Sizes of the DP baseline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpConfig {
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    /// Side the RGB image is resized to before cropping.
    pub image_size: usize,
    /// Side of the random crop (`TrainingCrop`: centred at inference).
    pub crop_size: usize,
    /// First-stage channels of the ResNet18 (64: the published network).
    pub resnet_width: usize,
    #[serde(default)]
    pub pretrained: Option<PretrainedEncoder>,
    #[serde(default)]
    pub color_jitter: ColorJitter,
    /// Configs written before this field: `TrainingCrop`, what they trained with.
    #[serde(default = "DpAugmentation::training_crop")]
    pub augmentation: DpAugmentation,
    /// Min-max normalise the state (older runs); the reference leaves it as it is.
    #[serde(default = "normalize_state_of_older_runs")]
    pub normalize_state: bool,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    pub step_embed_dim: usize,
    pub train_timesteps: usize,
    pub inference_steps: usize,
}

impl DpConfig {
    /// The published baseline as iDP3's repository configures it: ResNet18 on 224 x 224 images
    /// augmented by the reference's crop (212), resize, rotation and jitter, U-Net [256, 512, 1024] with 50 training timesteps (iDP3's own backbone; the original
    /// DP's [512, 1024, 2048] and 100 are not what the paper ran), 10 DDIM steps, horizon 16 with 2
    /// observation steps. DP's config asks for 16 action steps, but with horizon 16 and 2
    /// observation steps only 15 follow the current frame, which is what it executes.
    pub fn paper() -> Self {
        Self {
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 15,
            action_dim: 25,
            state_dim: 32,
            image_size: 224,
            // RandomCrop(int(0.95 * 224)), then resized back to 224.
            crop_size: 212,
            resnet_width: 64,
            pretrained: None,
            color_jitter: ColorJitter::default(),
            augmentation: DpAugmentation::Reference,
            normalize_state: false,
            // iDP3's DP config (`dp_224x224_r3m.yaml`): "the same policy backbone as iDP3".
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            step_embed_dim: 128,
            train_timesteps: 50,
            inference_steps: 10,
        }
    }

    /// Scaled down to train in minutes on two cores: a ResNet18 of width 16 on 96 x 96 images
    /// (crops of 91, the reference's 0.95), U-Net [64, 128, 256].
    pub fn cpu() -> Self {
        Self {
            image_size: 96,
            crop_size: 91,
            resnet_width: 16,
            down_dims: vec![64, 128, 256],
            step_embed_dim: 64,
            ..Self::paper()
        }
    }

    /// Side of the images the ResNet sees: `image_size` under the reference's augmentation
    /// (crops are resized back), `crop_size` otherwise.
    pub fn input_size(&self) -> usize {
        match self.augmentation {
            DpAugmentation::Reference => self.image_size,
            DpAugmentation::TrainingCrop => self.crop_size,
        }
    }

    pub fn feature_dim(&self) -> usize {
        8 * self.resnet_width + self.state_dim
    }

    pub fn global_cond_dim(&self) -> usize {
        self.feature_dim() * self.n_obs_steps
    }

    pub fn validate(&self) -> Result<(), String> {
        let levels = self.down_dims.len();
        if levels == 0 {
            return Err("down_dims must not be empty".into());
        }
        let factor = 1usize << (levels - 1);
        if self.horizon % factor != 0 {
            return Err(format!(
                "horizon {} must be divisible by {factor} for {levels} U-Net levels",
                self.horizon
            ));
        }
        if self.n_obs_steps == 0
            || self.n_obs_steps > self.horizon
            || self.n_action_steps == 0
            || self.n_action_steps + self.n_obs_steps - 1 > self.horizon
        {
            return Err(format!(
                "n_obs_steps {} and n_action_steps {} do not fit horizon {}",
                self.n_obs_steps, self.n_action_steps, self.horizon
            ));
        }
        if let Some(d) = self.down_dims.iter().find(|d| **d % self.n_groups != 0) {
            return Err(format!(
                "channel count {d} is not divisible by n_groups {}",
                self.n_groups
            ));
        }
        if self.crop_size == 0 || self.crop_size > self.image_size {
            return Err(format!(
                "crop_size {} must lie in 1..=image_size {}",
                self.crop_size, self.image_size
            ));
        }
        if self.resnet_width == 0 {
            return Err("resnet_width must be positive".into());
        }
        if self.train_timesteps == 0
            || self.inference_steps == 0
            || self.inference_steps > self.train_timesteps
        {
            return Err(format!(
                "inference_steps {} must lie in 1..={}",
                self.inference_steps, self.train_timesteps
            ));
        }
        let j = &self.color_jitter;
        if [j.brightness, j.contrast, j.saturation]
            .iter()
            .any(|v| !(0.0..=1.0).contains(v))
            || !(0.0..=0.5).contains(&j.hue)
        {
            return Err(format!(
                "color_jitter {j:?}: brightness, contrast, saturation in [0, 1], hue in [0, 0.5]"
            ));
        }
        Ok(())
    }

    pub fn scheduler(&self) -> DdimScheduler {
        DdimScheduler::new(
            self.train_timesteps,
            Prediction::Epsilon,
            DdimVariant::Reference,
        )
    }
}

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

    /// The epsilon-prediction loss: MSE between the U-Net output and the added noise.
    pub fn loss(
        &self,
        sched: &DdimScheduler,
        cond: Tensor<B, 2>,
        actions: Tensor<B, 3>,
        rng: &mut Rng,
    ) -> Tensor<B, 1> {
        let (noisy, noise, t) = super::diffusion::add_training_noise(sched, actions, rng);
        (self.unet.forward(noisy, t, cond) - noise)
            .powi_scalar(2)
            .mean()
    }

    /// DDIM sampling with epsilon prediction: x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t), clipped
    /// to [-1, 1], then x_prev = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps.
    pub fn sample(
        &self,
        sched: &DdimScheduler,
        inference_steps: usize,
        cond: Tensor<B, 2>,
        horizon: usize,
        action_dim: usize,
        rng: &mut Rng,
    ) -> Tensor<B, 3> {
        let b = cond.dims()[0];
        let device = cond.device();
        let mut x = normal_tensor::<B, 3>([b, horizon, action_dim], rng, &device);
        for t in sched.timesteps(inference_steps) {
            let tt = Tensor::<B, 1>::from_floats(vec![t as f32; b].as_slice(), &device);
            let eps = self.unet.forward(x.clone(), tt, cond.clone());
            let (sa, sb) = sched.add_noise_coefficients(t);
            let x0 = ((x - eps.clone() * sb) / sa).clamp(-1.0, 1.0);
            let c = sched.step_coefficients(t, inference_steps);
            x = x0 * c.clipped + eps * c.raw;
        }
        x
    }
}

/// Image preprocessing shared by training and inference.
#[derive(Clone, Debug)]
pub struct ImagePipeline {
    pub image_size: usize,
    pub crop_size: usize,
    pub jitter: ColorJitter,
    /// ImageNet mean/std (pretrained encoders) instead of [-1, 1].
    pub imagenet: bool,
    pub augmentation: DpAugmentation,
    /// Side of the images `apply` writes (`DpConfig::input_size`).
    pub output_size: usize,
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One draw of the augmentation: crop offset, rotation and jitter factors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augment {
    pub x: usize,
    pub y: usize,
    /// Counter-clockwise, radians (only under `DpAugmentation::Reference`).
    pub rotation: f32,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl ImagePipeline {
    pub fn new(cfg: &DpConfig) -> Self {
        Self {
            image_size: cfg.image_size,
            crop_size: cfg.crop_size,
            jitter: cfg.color_jitter.clone(),
            imagenet: cfg.pretrained.is_some(),
            augmentation: cfg.augmentation,
            output_size: cfg.input_size(),
        }
    }

    /// The deterministic transform: the centre crop, no rotation, no jitter (`TrainingCrop`'s
    /// inference; under `Reference` inference draws like training).
    pub fn eval_augment(&self) -> Augment {
        let m = (self.image_size - self.crop_size) / 2;
        Augment {
            x: m,
            y: m,
            rotation: 0.0,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
        }
    }

    /// A random training transform.
    pub fn train_augment(&self, rng: &mut Rng) -> Augment {
        let span = self.image_size - self.crop_size + 1;
        let j = &self.jitter;
        let f = |rng: &mut Rng, r: f32| rng.range(1.0 - r as f64, 1.0 + r as f64) as f32;
        let (x, y) = (rng.below(span), rng.below(span));
        let rotation = match self.augmentation {
            DpAugmentation::Reference => {
                let r = REFERENCE_ROTATION_DEG as f64;
                (rng.range(-r, r) as f32).to_radians()
            }
            DpAugmentation::TrainingCrop => 0.0,
        };
        Augment {
            x,
            y,
            rotation,
            brightness: f(rng, j.brightness),
            contrast: f(rng, j.contrast),
            saturation: f(rng, j.saturation),
            hue: rng.range(-j.hue as f64, j.hue as f64) as f32,
        }
    }

    /// `img`: `image_size`^2 RGB bytes, row-major -> CHW floats of `output_size`^2, appended to
    /// `out`: the crop (resized back and rotated under `Reference`), jittered, normalised.
    pub fn apply(&self, img: &[u8], a: &Augment, out: &mut Vec<f32>) {
        let (s, c) = (self.image_size, self.crop_size);
        let crop: Vec<[u8; 3]> = (0..c * c)
            .map(|k| {
                let i = ((a.y + k / c) * s + a.x + k % c) * 3;
                [img[i], img[i + 1], img[i + 2]]
            })
            .collect();
        let crop = match self.augmentation {
            DpAugmentation::Reference => {
                let resized = if c == s {
                    crop
                } else {
                    crate::sensor::resize_rgb(&crop, c as u32, c as u32, s as u32, s as u32)
                };
                rotate_nearest(&resized, s, a.rotation)
            }
            DpAugmentation::TrainingCrop => crop,
        };
        let mut px: Vec<[f32; 3]> = crop.iter().map(|p| p.map(|v| v as f32 / 255.0)).collect();
        let gray = |p: &[f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        if a.brightness != 1.0 {
            for p in &mut px {
                p.iter_mut()
                    .for_each(|x| *x = (*x * a.brightness).clamp(0.0, 1.0));
            }
        }
        if a.contrast != 1.0 {
            let mean = px.iter().map(gray).sum::<f32>() / px.len().max(1) as f32;
            for p in &mut px {
                p.iter_mut()
                    .for_each(|x| *x = ((*x - mean) * a.contrast + mean).clamp(0.0, 1.0));
            }
        }
        if a.saturation != 1.0 {
            for p in &mut px {
                let g = gray(p);
                p.iter_mut()
                    .for_each(|x| *x = ((*x - g) * a.saturation + g).clamp(0.0, 1.0));
            }
        }
        if a.hue != 0.0 {
            // A rotation of the chroma plane (YIQ) by the hue shift in turns.
            let (sin, cos) = (a.hue * std::f32::consts::TAU).sin_cos();
            for p in &mut px {
                let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
                let i = 0.596 * p[0] - 0.274 * p[1] - 0.322 * p[2];
                let q = 0.211 * p[0] - 0.523 * p[1] + 0.312 * p[2];
                let (i, q) = (i * cos - q * sin, i * sin + q * cos);
                *p = [
                    (y + 0.956 * i + 0.621 * q).clamp(0.0, 1.0),
                    (y - 0.272 * i - 0.647 * q).clamp(0.0, 1.0),
                    (y - 1.106 * i + 1.703 * q).clamp(0.0, 1.0),
                ];
            }
        }
        for ch in 0..3 {
            for p in &px {
                out.push(if self.imagenet {
                    (p[ch] - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch]
                } else {
                    p[ch] * 2.0 - 1.0
                });
            }
        }
    }
}

/// Rotates a square RGB image of side `side` by `angle` radians counter-clockwise about its
/// centre, nearest pixel, black where the rotated image does not reach (torchvision's
/// `RandomRotation` defaults: no expansion, fill 0).
pub fn rotate_nearest(img: &[[u8; 3]], side: usize, angle: f32) -> Vec<[u8; 3]> {
    if angle == 0.0 {
        return img.to_vec();
    }
    let (sin, cos) = angle.sin_cos();
    let centre = side as f32 / 2.0;
    let mut out = vec![[0u8; 3]; side * side];
    for v in 0..side {
        for u in 0..side {
            // The source of output pixel (u, v): its centre turned by `angle` in (u, v), whose
            // v axis points down, so the content turns the other way: counter-clockwise.
            let (x, y) = (u as f32 + 0.5 - centre, v as f32 + 0.5 - centre);
            let (sx, sy) = (cos * x - sin * y + centre, sin * x + cos * y + centre);
            if sx >= 0.0 && sy >= 0.0 && (sx as usize) < side && (sy as usize) < side {
                out[v * side + u] = img[sy as usize * side + sx as usize];
            }
        }
    }
    out
}

/// Resizes square RGB bytes of side `from` to side `to` (bilinear, `sensor::resize_rgb`).
pub fn resize_square(img: &[u8], from: usize, to: usize) -> Vec<u8> {
    if from == to {
        return img.to_vec();
    }
    let px: Vec<[u8; 3]> = img.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    crate::sensor::resize_rgb(&px, from as u32, from as u32, to as u32, to as u32)
        .into_iter()
        .flatten()
        .collect()
}

/// Training of the DP baseline through the shared loop.
pub(crate) struct DpTask<'a> {
    pub cfg: &'a DpConfig,
    pub data: &'a EpisodeData,
    /// The data's images at `image_size`.
    pub images: Vec<u8>,
    pub wins: Vec<Window>,
    pub normalizer: Normalizer,
    pub state_norm: Normalizer,
    pub sched: DdimScheduler,
    pub pipeline: ImagePipeline,
    pub tagged: serde_json::Value,
}

impl<'a> DpTask<'a> {
    pub fn new(
        cfg: &'a DpConfig,
        data: &'a EpisodeData,
        tagged: serde_json::Value,
    ) -> Result<Self, PolicyError> {
        cfg.validate().map_err(PolicyError::Config)?;
        data.validate_widths(cfg.state_dim, cfg.action_dim)?;
        data.validate_images()?;
        let (from, to) = (data.image_size, cfg.image_size);
        let frame = from * from * 3;
        let images = match &data.images {
            Some(img) if from == to => img.clone(),
            Some(img) => img
                .chunks_exact(frame)
                .flat_map(|f| resize_square(f, from, to))
                .collect(),
            None => Vec::new(),
        };
        Ok(Self {
            cfg,
            data,
            images,
            wins: windows(
                &data.episode_ends,
                cfg.horizon,
                cfg.n_obs_steps - 1,
                cfg.n_action_steps - 1,
            ),
            normalizer: Normalizer::fit_limits(&data.action, cfg.action_dim)
                .ok_or_else(|| PolicyError::Config("dataset: no actions".into()))?,
            state_norm: if cfg.normalize_state {
                Normalizer::fit_limits(&data.state, cfg.state_dim)
                    .ok_or_else(|| PolicyError::Config("dataset: no state".into()))?
            } else {
                Normalizer::identity(cfg.state_dim)
            },
            sched: cfg.scheduler(),
            pipeline: ImagePipeline::new(cfg),
            tagged,
        })
    }

    /// One batch: images [b * n_obs, 3, c, c], state [b * n_obs, d], actions [b, h, a], all
    /// normalised; `train` draws the augmentation (once per batch under `Reference`, per sample
    /// otherwise), otherwise the deterministic transform.
    pub fn batch<B: Backend>(
        &self,
        size: usize,
        rng: &mut Rng,
        train: bool,
        device: &B::Device,
    ) -> (Tensor<B, 4>, Tensor<B, 2>, Tensor<B, 3>) {
        let cfg = self.cfg;
        let (n_obs, h, c) = (cfg.n_obs_steps, cfg.horizon, cfg.input_size());
        // The reference augments in the encoder's forward: one draw for the whole batch.
        let batch_augment = (train && cfg.augmentation == DpAugmentation::Reference)
            .then(|| self.pipeline.train_augment(rng));
        let frame = cfg.image_size * cfg.image_size * 3;
        let mut img = Vec::with_capacity(size * n_obs * 3 * c * c);
        let mut st = Vec::with_capacity(size * n_obs * cfg.state_dim);
        let mut act = Vec::with_capacity(size * h * cfg.action_dim);
        for _ in 0..size {
            let w = &self.wins[rng.below(self.wins.len())];
            let frames = window_frames(w, h);
            let aug = match (batch_augment, train) {
                (Some(aug), _) => aug,
                (None, true) => self.pipeline.train_augment(rng),
                (None, false) => self.pipeline.eval_augment(),
            };
            for &f in &frames[..n_obs] {
                self.pipeline
                    .apply(&self.images[f * frame..(f + 1) * frame], &aug, &mut img);
                st.extend_from_slice(&self.data.state[f * cfg.state_dim..(f + 1) * cfg.state_dim]);
            }
            for &f in &frames {
                act.extend_from_slice(
                    &self.data.action[f * cfg.action_dim..(f + 1) * cfg.action_dim],
                );
            }
        }
        self.normalizer.normalize(&mut act);
        self.state_norm.normalize(&mut st);
        (
            Tensor::from_data(TensorData::new(img, [size * n_obs, 3, c, c]), device),
            Tensor::from_data(TensorData::new(st, [size * n_obs, cfg.state_dim]), device),
            Tensor::from_data(TensorData::new(act, [size, h, cfg.action_dim]), device),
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

impl<B: AutodiffBackend> TrainTask<B> for DpTask<'_> {
    type Model = DpModel<B>;

    fn init(&self, device: &B::Device, seed: u64) -> Result<Self::Model, PolicyError> {
        init_dp_model(self.cfg, device, seed)
    }

    fn prepare(&self, mut model: Self::Model) -> Self::Model {
        if self
            .cfg
            .pretrained
            .as_ref()
            .is_some_and(|p| p.mode == PretrainedMode::Frozen)
        {
            model.encoder = model.encoder.no_grad();
        }
        model
    }

    fn loss(
        &self,
        model: &Self::Model,
        size: usize,
        rng: &mut Rng,
        device: &B::Device,
    ) -> Tensor<B, 1> {
        let (img, st, act) = self.batch::<B>(size, rng, true, device);
        let f = model.encode_frames(img, st);
        let w = f.dims()[1];
        let cond = f.reshape([size, self.cfg.n_obs_steps * w]);
        model.loss(&self.sched, cond, act, rng)
    }

    fn save(&self, ema: &DpModel<B::InnerBackend>, dir: &Path) -> Result<(), PolicyError> {
        save_dp_checkpoint(ema, &self.tagged, &self.normalizer, &self.state_norm, dir)
    }

    fn load(
        &self,
        dir: &Path,
        device: &B::Device,
    ) -> Result<DpModel<B::InnerBackend>, PolicyError> {
        let (model, cfg, _, _) = load_dp_checkpoint::<B::InnerBackend>(dir, device)?;
        if &cfg != self.cfg {
            return Err(PolicyError::Checkpoint {
                file: dir.join("policy.json").display().to_string(),
                message: "the run was started with another policy config".into(),
            });
        }
        Ok(model)
    }

    fn config_json(&self) -> serde_json::Value {
        self.tagged.clone()
    }
}

/// Writes `model.mpk`, `policy.json` (the tagged config), `normalizer.json` (action) and
/// `obs_normalizer.json` (state) into `dir`.
pub fn save_dp_checkpoint<B: Backend>(
    model: &DpModel<B>,
    tagged: &serde_json::Value,
    normalizer: &Normalizer,
    state_norm: &Normalizer,
    dir: &Path,
) -> Result<(), PolicyError> {
    save_weights(model, dir)?;
    write_json(&dir.join("policy.json"), tagged)?;
    write_json(&dir.join("normalizer.json"), normalizer)?;
    super::runtime::save_obs_normalizer(
        Some(&ObsNormalizer {
            state: state_norm.clone(),
            points: None,
        }),
        dir,
    )
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| super::runtime::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| PolicyError::Checkpoint {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Reads a DP checkpoint: model, config, action and state normalisers.
pub fn load_dp_checkpoint<B: Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(DpModel<B>, DpConfig, Normalizer, Normalizer), PolicyError> {
    let path = dir.join("policy.json");
    let cfg = match read_json::<super::registry::PolicyConfig>(&path)? {
        super::registry::PolicyConfig::Dp(c) => c,
        other => {
            return Err(PolicyError::Checkpoint {
                file: path.display().to_string(),
                message: format!("holds a {} policy, not dp", other.method().name()),
            })
        }
    };
    cfg.validate().map_err(|m| PolicyError::Checkpoint {
        file: path.display().to_string(),
        message: m,
    })?;
    let normalizer: Normalizer = read_json(&dir.join("normalizer.json"))?;
    let obs = super::runtime::load_obs_normalizer(dir)?.ok_or_else(|| PolicyError::Checkpoint {
        file: dir.join("obs_normalizer.json").display().to_string(),
        message: "missing (a dp checkpoint stores its state normaliser)".into(),
    })?;
    if normalizer.dim() != cfg.action_dim || obs.state.dim() != cfg.state_dim {
        return Err(PolicyError::Checkpoint {
            file: dir.display().to_string(),
            message: format!(
                "normalisers of width {} (action) and {} (state) for a config of {} and {}",
                normalizer.dim(),
                obs.state.dim(),
                cfg.action_dim,
                cfg.state_dim
            ),
        });
    }
    let model = load_weights(
        DpModel::<B>::new_seeded(&cfg, device, 0),
        dir,
        "policy.json",
        device,
    )?;
    Ok((model, cfg, normalizer, obs.state))
}

/// The DP baseline at inference time. Under `TrainingCrop` the encoder is deterministic at
/// inference (centre crop, no jitter), so the previous frames' features are kept and only the new
/// frame is encoded; under `Reference` every call draws one augmentation for all its frames and
/// encodes them again, as the reference's forward does.
pub struct DpPolicy<B: Backend> {
    pub model: DpModel<B>,
    pub config: DpConfig,
    pub normalizer: Normalizer,
    pub state_norm: Normalizer,
    scheduler: DdimScheduler,
    pipeline: ImagePipeline,
    device: B::Device,
    seed: u64,
    rng: Rng,
    /// Draws of the inference augmentation (`Reference`), apart from the sampling noise.
    augment_rng: Rng,
    history: VecDeque<Tensor<B, 2>>,
    /// `Reference`: the last frames as images at `image_size` and normalised states.
    frames: VecDeque<(Vec<u8>, Vec<f32>)>,
}

impl<B: Backend> DpPolicy<B> {
    pub fn new(
        model: DpModel<B>,
        config: DpConfig,
        normalizer: Normalizer,
        state_norm: Normalizer,
        device: B::Device,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        config.validate().map_err(PolicyError::Config)?;
        Ok(Self {
            scheduler: config.scheduler(),
            pipeline: ImagePipeline::new(&config),
            model,
            config,
            normalizer,
            state_norm,
            device,
            seed,
            rng: Rng::derive(seed, "policy-sampling"),
            augment_rng: Rng::derive(seed, "policy-augment"),
            history: VecDeque::new(),
            frames: VecDeque::new(),
        })
    }

    pub fn load(dir: &Path, device: B::Device, seed: u64) -> Result<Self, PolicyError> {
        let (model, cfg, norm, state) = load_dp_checkpoint::<B>(dir, &device)?;
        Self::new(model, cfg, norm, state, device, seed)
    }

    /// The frame as the encoder takes it: the image at `image_size`, the normalised state.
    fn prepare(&self, obs: &Observation) -> Result<(Vec<u8>, Vec<f32>), PolicyError> {
        let img = obs.image.as_ref().ok_or_else(|| {
            PolicyError::Observation("the image policy needs an RGB image".into())
        })?;
        if img.width != img.height || img.pixels.len() != (img.width * img.height) as usize {
            return Err(PolicyError::Observation(format!(
                "image {}x{} with {} pixels: a square image is expected",
                img.width,
                img.height,
                img.pixels.len()
            )));
        }
        if obs.state.len() != self.config.state_dim {
            return Err(PolicyError::Observation(format!(
                "state width {}, the policy takes {}",
                obs.state.len(),
                self.config.state_dim
            )));
        }
        if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::Observation(format!(
                "state[{i}] is {}",
                obs.state[i]
            )));
        }
        let bytes: Vec<u8> = img.pixels.iter().flatten().copied().collect();
        let bytes = resize_square(&bytes, img.width as usize, self.config.image_size);
        let mut st = obs.state.clone();
        self.state_norm.normalize(&mut st);
        Ok((bytes, st))
    }

    /// Features [frames, feature_dim] of prepared frames, all under one augmentation.
    fn encode(&self, frames: &[&(Vec<u8>, Vec<f32>)], aug: &Augment) -> Tensor<B, 2> {
        let (c, d) = (self.pipeline.output_size, self.config.state_dim);
        let (mut px, mut st) = (Vec::new(), Vec::new());
        for (bytes, state) in frames {
            self.pipeline.apply(bytes, aug, &mut px);
            st.extend_from_slice(state);
        }
        let n = frames.len();
        self.model.encode_frames(
            Tensor::from_data(TensorData::new(px, [n, 3, c, c]), &self.device),
            Tensor::from_data(TensorData::new(st, [n, d]), &self.device),
        )
    }

    /// The global condition [1, n_obs * feature_dim] of the current history.
    fn condition(&mut self) -> Tensor<B, 2> {
        match self.config.augmentation {
            DpAugmentation::TrainingCrop => Tensor::cat(self.history.iter().cloned().collect(), 1),
            DpAugmentation::Reference => {
                let aug = self.pipeline.train_augment(&mut self.augment_rng);
                let frames: Vec<_> = self.frames.iter().collect();
                let f = self.encode(&frames, &aug);
                f.reshape([1, self.config.global_cond_dim()])
            }
        }
    }
}

impl<B: Backend> Policy for DpPolicy<B> {
    fn reset(&mut self) {
        self.history.clear();
        self.frames.clear();
        self.rng = Rng::derive(self.seed, "policy-sampling");
        self.augment_rng = Rng::derive(self.seed, "policy-augment");
    }

    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        let frame = self.prepare(obs)?;
        let n = self.config.n_obs_steps;
        match self.config.augmentation {
            DpAugmentation::TrainingCrop => {
                let f = self.encode(&[&frame], &self.pipeline.eval_augment());
                push_filled(&mut self.history, f, n);
            }
            DpAugmentation::Reference => push_filled(&mut self.frames, frame, n),
        }
        Ok(())
    }

    fn n_obs_steps(&self) -> usize {
        self.config.n_obs_steps
    }

    fn num_points(&self) -> usize {
        0
    }

    fn inputs(&self) -> super::registry::PolicyInputs {
        super::registry::PolicyInputs {
            cloud: None,
            image: true,
            num_points: 0,
        }
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        let cond = self.condition();
        let x = self.model.sample(
            &self.scheduler,
            self.config.inference_steps,
            cond,
            self.config.horizon,
            self.config.action_dim,
            &mut self.rng,
        );
        super::runtime::executed_actions(
            x,
            &self.normalizer,
            self.config.action_dim,
            self.config.n_obs_steps,
            self.config.n_action_steps,
        )
    }
}

/// Appends `item` to a history of `n` entries, repeating the first one until it is full (the
/// first frame of an episode stands in for the frames before it, as the reference pads).
fn push_filled<T: Clone>(history: &mut VecDeque<T>, item: T, n: usize) {
    while history.len() + 1 < n {
        history.push_back(item.clone());
    }
    history.push_back(item);
    while history.len() > n {
        history.pop_front();
    }
}
