//! The DP baseline's sizes and settings: augmentation, colour jitter, a pretrained encoder.

use crate::util::InvalidConfig;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::policy::common::diffusion::ChunkShape;
use crate::policy::common::scheduler::{DdimScheduler, DdimVariant, Prediction};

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

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        self.chunk()
            .validate(&self.down_dims, self.n_groups, self.train_timesteps)?;
        if self.crop_size == 0 || self.crop_size > self.image_size {
            return Err(InvalidConfig::new(
                "crop_size",
                self.crop_size,
                format!("must lie in 1..=image_size {}", self.image_size),
            ));
        }
        if self.resnet_width == 0 {
            return Err(InvalidConfig::new("resnet_width", 0, "must be positive"));
        }
        let j = &self.color_jitter;
        if [j.brightness, j.contrast, j.saturation]
            .iter()
            .any(|v| !(0.0..=1.0).contains(v))
            || !(0.0..=0.5).contains(&j.hue)
        {
            return Err(InvalidConfig::new(
                "color_jitter",
                format!("{j:?}"),
                "brightness, contrast and saturation lie in [0, 1], hue in [0, 0.5]",
            ));
        }
        Ok(())
    }

    pub fn chunk(&self) -> ChunkShape {
        ChunkShape {
            horizon: self.horizon,
            n_obs_steps: self.n_obs_steps,
            n_action_steps: self.n_action_steps,
            action_dim: self.action_dim,
            inference_steps: self.inference_steps,
        }
    }

    pub fn scheduler(&self) -> DdimScheduler {
        DdimScheduler::new(
            self.train_timesteps,
            Prediction::Epsilon,
            DdimVariant::Reference,
        )
    }
}
