//! The DP baseline at inference time, and its checkpoint files.

use crate::run_dir::CheckpointDir;
use std::collections::VecDeque;
use std::path::Path;

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use super::config::{DpAugmentation, DpConfig};
use super::image::{resize_square, Augment, ImagePipeline};
use super::model::DpModel;
use crate::data::PolicyInputs;
use crate::policy::common::checkpoint::{
    load_camera, load_obs_normalizer, load_weights, read_json, read_tagged, save_obs_normalizer,
    save_weights, write_json,
};
use crate::policy::common::diffusion::ChunkSampler;
use crate::policy::common::history::push_filled;
use crate::policy::common::normalizer::{Normalizer, ObsNormalizer};
use crate::policy::interface::{check_state, Observation, Policy, PolicyError};
use crate::sensor::CameraSpec;
use crate::util::rng::Rng;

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
    write_json(&CheckpointDir(dir).policy(), tagged)?;
    write_json(&CheckpointDir(dir).normalizer(), normalizer)?;
    save_obs_normalizer(
        Some(&ObsNormalizer {
            state: state_norm.clone(),
            points: None,
        }),
        dir,
    )
}

/// Reads a DP checkpoint: model, config, action and state normalisers.
pub fn load_dp_checkpoint<B: Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(DpModel<B>, DpConfig, Normalizer, Normalizer), PolicyError> {
    let path = CheckpointDir(dir).policy();
    let cfg: DpConfig = read_tagged(&path, "dp")?;

    cfg.validate()
        .map_err(|source| PolicyError::CheckpointConfig {
            file: path.clone(),
            source,
        })?;
    let normalizer: Normalizer = read_json(&CheckpointDir(dir).normalizer())?;
    let obs = load_obs_normalizer(dir)?.ok_or_else(|| PolicyError::Checkpoint {
        file: CheckpointDir(dir).obs_normalizer().to_path_buf(),
        source: "missing (a dp checkpoint stores its state normaliser)".into(),
    })?;
    if normalizer.dim() != cfg.action_dim || obs.state.dim() != cfg.state_dim {
        return Err(PolicyError::Checkpoint {
            file: dir.to_path_buf(),
            source: format!(
                "normalisers of width {} (action) and {} (state) for a config of {} and {}",
                normalizer.dim(),
                obs.state.dim(),
                cfg.action_dim,
                cfg.state_dim
            )
            .into(),
        });
    }
    let model = load_weights(
        DpModel::<B>::new_seeded(&cfg, device, 0),
        dir,
        CheckpointDir::POLICY,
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
    state_norm: Normalizer,
    sampler: ChunkSampler,
    pipeline: ImagePipeline,
    device: B::Device,
    seed: u64,
    /// Draws of the inference augmentation (`Reference`), apart from the sampling noise.
    augment_rng: Rng,
    history: VecDeque<Tensor<B, 2>>,
    /// `Reference`: the last frames as images at `image_size` and normalised states.
    frames: VecDeque<(Vec<u8>, Vec<f32>)>,
    camera: Option<CameraSpec>,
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
        config.validate()?;
        if state_norm.dim() != config.state_dim {
            return Err(PolicyError::Config(format!(
                "the state normaliser has {} dimensions, the state {}",
                state_norm.dim(),
                config.state_dim
            )));
        }
        Ok(Self {
            sampler: ChunkSampler::new(config.scheduler(), normalizer, config.chunk(), seed)?,
            pipeline: ImagePipeline::new(&config),
            model,
            config,
            state_norm,
            device,
            seed,
            augment_rng: Rng::derive(seed, "policy-augment"),
            history: VecDeque::new(),
            frames: VecDeque::new(),
            camera: None,
        })
    }

    pub fn load(dir: &Path, device: B::Device, seed: u64) -> Result<Self, PolicyError> {
        let (model, cfg, norm, state) = load_dp_checkpoint::<B>(dir, &device)?;
        let mut policy = Self::new(model, cfg, norm, state, device, seed)?;
        policy.camera = load_camera(dir)?;
        Ok(policy)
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
        check_state(obs, self.config.state_dim)?;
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
    fn camera(&self) -> Option<&CameraSpec> {
        self.camera.as_ref()
    }

    fn reset(&mut self) {
        self.history.clear();
        self.frames.clear();
        self.sampler.reset();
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

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs {
            cloud: None,
            image: true,
            num_points: 0,
        }
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        let cond = self.condition();
        self.sampler.act(&self.model.unet, cond)
    }
}
