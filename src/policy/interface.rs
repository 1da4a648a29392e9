//! What evaluation and deployment drive: the [`Policy`] trait, the [`Observation`] it reads, and
//! the [`PolicyError`] every method returns.

use crate::data::{CloudFrame, PolicyInputs};
use crate::sensor::{CameraSpec, RgbImage};
use crate::util::rng::Rng;

/// What can be wrong with a pretrained weight file; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum PretrainedError {
    #[error("pretrained encoder {file}: cannot read the file: {message}")]
    MissingFile { file: String, message: String },
    #[error("pretrained encoder {file}: not a safetensors file: {message}")]
    Format { file: String, message: String },
    #[error(
        "pretrained encoder {file}: key `{key}` is missing (torchvision ResNet18 names expected)"
    )]
    MissingKey { file: String, key: String },
    #[error(
        "pretrained encoder {file}: `{key}` has shape {found:?}, the encoder needs {expected:?}"
    )]
    WrongShape {
        file: String,
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("pretrained encoder {file}: `{key}` is {dtype}; only F32 is read")]
    Dtype {
        file: String,
        key: String,
        dtype: String,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot read or write {}: {source}", file.display())]
    Io {
        file: std::path::PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A checkpoint file is unreadable or does not fit (the cause, or what does not fit, is the
    /// source).
    #[error("checkpoint {}: {source}", file.display())]
    Checkpoint {
        file: std::path::PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("observation: {0}")]
    Observation(String),
    #[error("invalid policy config: {0}")]
    Config(String),
    #[error("invalid policy config: {0}")]
    Invalid(#[from] crate::util::InvalidConfig),
    #[error("invalid policy config {file}: {source}")]
    ConfigFile {
        file: String,
        #[source]
        source: crate::util::InvalidConfig,
    },
    #[error("checkpoint {}: {source}", file.display())]
    CheckpointConfig {
        file: std::path::PathBuf,
        #[source]
        source: crate::util::InvalidConfig,
    },
    #[error(transparent)]
    Pretrained(#[from] PretrainedError),
    #[error(transparent)]
    Dataset(#[from] crate::data::DatasetError),
}

/// One observation frame. Which fields a policy reads is [`Policy::inputs`]: iDP3 takes camera-frame
/// points, DP3 world-frame points (workspace-cropped, farthest-point sampled), DP the RGB image.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Points (x, y, z), exactly `num_points` of them, in the frame [`Policy::inputs`] names
    /// (empty for an image policy).
    pub points: Vec<[f32; 3]>,
    /// The 32-d state.
    pub state: Vec<f32>,
    /// The RGB image (224 x 224 in the demonstrations) for image policies; `None` otherwise.
    pub image: Option<RgbImage>,
}

impl Observation {
    /// A random frame of the given sizes (points in front of the camera), for benchmarks and tests.
    pub fn random(num_points: usize, state_dim: usize, rng: &mut Rng) -> Self {
        Self {
            points: (0..num_points)
                .map(|_| {
                    [
                        rng.range(-0.3, 0.3) as f32,
                        rng.range(-0.3, 0.3) as f32,
                        rng.range(0.2, 0.9) as f32,
                    ]
                })
                .collect(),
            state: (0..state_dim)
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect(),
            image: None,
        }
    }

    /// A random frame with a random `size` x `size` image and no points (image policies).
    pub fn random_image(size: u32, state_dim: usize, rng: &mut Rng) -> Self {
        Self {
            points: Vec::new(),
            state: (0..state_dim)
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect(),
            image: Some(RgbImage {
                width: size,
                height: size,
                pixels: (0..size * size)
                    .map(|_| {
                        let v = rng.next_u64();
                        [v as u8, (v >> 8) as u8, (v >> 16) as u8]
                    })
                    .collect(),
            }),
        }
    }
}

/// What evaluation and deployment drive: reset per episode, then an action chunk per observation.
pub trait Policy {
    fn reset(&mut self);
    /// Records a frame without predicting (the frames between action chunks), so the next
    /// [`Policy::act`] conditions on consecutive control ticks as the training windows did.
    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError>;
    /// Observation frames the policy conditions on.
    fn n_obs_steps(&self) -> usize;
    /// Points per observation frame the policy takes.
    fn num_points(&self) -> usize;
    /// The next `n_action_steps` actions (absolute joint targets), each `action_dim` wide.
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError>;
    /// The camera the policy was trained through, when its checkpoint records one: evaluation
    /// and deployment refuse a camera that would show it a different observation.
    fn camera(&self) -> Option<&CameraSpec> {
        None
    }
    /// Which observation the policy reads (default: iDP3's camera-frame cloud), so evaluation
    /// renders only what is needed.
    fn inputs(&self) -> PolicyInputs {
        PolicyInputs {
            cloud: Some(CloudFrame::Camera),
            image: false,
            num_points: self.num_points(),
        }
    }
}

/// Checks the state of an observation: `dim` values, all finite.
pub fn check_state(obs: &Observation, dim: usize) -> Result<(), PolicyError> {
    if obs.state.len() != dim {
        return Err(PolicyError::Observation(format!(
            "state width {}, the policy takes {dim}",
            obs.state.len()
        )));
    }
    if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::Observation(format!(
            "state[{i}] is {}",
            obs.state[i]
        )));
    }
    Ok(())
}
