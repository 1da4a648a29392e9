//! Sizes of the iDP3 network family: the paper's, the two-core profile, and DP3's network.

use crate::util::InvalidConfig;
use serde::{Deserialize, Serialize};

use crate::policy::common::diffusion::ChunkShape;
use crate::policy::common::scheduler::{DdimScheduler, DdimVariant, Prediction};

/// The point encoder, as in the paper's encoder ablation.
///
/// - `conv_pyramid` (iDP3): per-point layers without normalisation, each stage's features joined
///   with their max-pooled global feature, all stage outputs concatenated, projected, max-pooled.
/// - `conv`: the same stages, but only the last one is projected (no pyramid).
/// - `linear` (DP3): per-point Linear + LayerNorm + ReLU layers of 64, 128 and 256 channels,
///   max-pooled, projected with LayerNorm; no per-stage global features.
/// - `linear_pyramid`: DP3's layers with all their outputs concatenated before pooling.
///
/// (The reference's "convolutions" are 1x1, i.e. per-point linear maps: what tells the variants
/// apart is normalisation, the per-stage global features and the pyramid.)
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    #[default]
    ConvPyramid,
    Conv,
    Linear,
    LinearPyramid,
}

/// DP3's MLP widths.
pub const DP3_ENCODER_DIMS: [usize; 3] = [64, 128, 256];

/// Sizes of the iDP3 policy. `paper()` is the published configuration; `cpu()` the scaled-down
/// profile that trains in minutes on two cores (same code, smaller numbers).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Idp3Config {
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub num_points: usize,
    #[serde(default)]
    pub encoder: EncoderKind,
    pub encoder_hidden: usize,
    pub encoder_out: usize,
    pub encoder_stages: usize,
    pub state_hidden: usize,
    pub state_out: usize,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    pub step_embed_dim: usize,
    pub train_timesteps: usize,
    pub inference_steps: usize,
    pub ddim: DdimVariant,
}

impl Idp3Config {
    pub fn paper() -> Self {
        Self {
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 15,
            action_dim: 25,
            state_dim: 32,
            num_points: 4096,
            encoder: EncoderKind::ConvPyramid,
            encoder_hidden: 128,
            encoder_out: 128,
            encoder_stages: 4,
            state_hidden: 64,
            state_out: 64,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            step_embed_dim: 128,
            train_timesteps: 50,
            inference_steps: 10,
            ddim: DdimVariant::Reference,
        }
    }

    /// DP3's network as the paper compared against: the MLP encoder with 64 outputs, U-Net
    /// [512, 1024, 2048], 100 training steps, horizon 4 with 2 observation and 3 action steps.
    /// (DP3 also normalises observations and uses world-frame clouds; those belong to its data path.)
    pub fn dp3() -> Self {
        Self {
            horizon: 4,
            n_action_steps: 3,
            num_points: 1024,
            encoder: EncoderKind::Linear,
            encoder_out: 64,
            down_dims: vec![512, 1024, 2048],
            train_timesteps: 100,
            ..Self::paper()
        }
    }

    pub fn cpu() -> Self {
        Self {
            num_points: 1024,
            encoder_hidden: 64,
            encoder_out: 64,
            down_dims: vec![64, 128, 256],
            step_embed_dim: 64,
            ..Self::paper()
        }
    }

    /// Width of the global condition: (point feature + state feature) per observation step.
    pub fn global_cond_dim(&self) -> usize {
        (self.encoder_out + self.state_out) * self.n_obs_steps
    }

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        self.chunk()
            .validate(&self.down_dims, self.n_groups, self.train_timesteps)?;
        // Zero widths, stages or points build empty layers and clouds (and panic in the encoder).
        for (field, value) in [
            ("num_points", self.num_points),
            ("encoder_hidden", self.encoder_hidden),
            ("encoder_out", self.encoder_out),
            ("encoder_stages", self.encoder_stages),
            ("state_hidden", self.state_hidden),
            ("state_out", self.state_out),
        ] {
            if value == 0 {
                return Err(InvalidConfig::new(field, value, "must be at least 1"));
            }
        }
        if !self.encoder_hidden.is_multiple_of(self.n_groups) {
            return Err(InvalidConfig::new(
                "encoder_hidden",
                self.encoder_hidden,
                format!("is not divisible by n_groups {}", self.n_groups),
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
        DdimScheduler::new(self.train_timesteps, Prediction::Sample, self.ddim)
    }
}
