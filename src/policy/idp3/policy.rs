//! iDP3 at inference time, and its checkpoint files (weights in burn's named MessagePack record,
//! config and normaliser as JSON, each written atomically).

use crate::run_dir::CheckpointDir;
use std::collections::VecDeque;
use std::path::Path;

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use super::config::Idp3Config;
use super::model::Idp3Model;
use crate::data::{CloudFrame, PolicyInputs};
use crate::policy::common::checkpoint::{
    io, load_camera, load_obs_normalizer, load_weights, save_obs_normalizer, save_weights,
    stored_type,
};
use crate::policy::common::diffusion::ChunkSampler;
use crate::policy::common::history::push_filled;
use crate::policy::common::normalizer::{Normalizer, ObsNormalizer};
use crate::policy::interface::{check_state, Observation, Policy, PolicyError};
use crate::sensor::CameraSpec;

/// iDP3 at inference time. The encoder is deterministic, so the previous frame's features are
/// kept and only the new frame is encoded per call.
pub struct Idp3Policy<B: Backend> {
    pub model: Idp3Model<B>,
    pub config: Idp3Config,
    sampler: ChunkSampler,
    device: B::Device,
    history: VecDeque<Tensor<B, 2>>,
    obs_norm: Option<ObsNormalizer>,
    cloud: CloudFrame,
    camera: Option<CameraSpec>,
}

impl<B: Backend> Idp3Policy<B> {
    pub fn new(
        model: Idp3Model<B>,
        config: Idp3Config,
        normalizer: Normalizer,
        device: B::Device,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        config.validate()?;
        let sampler = ChunkSampler::new(config.scheduler(), normalizer, config.chunk(), seed)?;
        Ok(Self {
            model,
            config,
            sampler,
            device,
            history: VecDeque::new(),
            obs_norm: None,
            cloud: CloudFrame::Camera,
            camera: None,
        })
    }

    /// The action normaliser.
    pub fn normalizer(&self) -> &Normalizer {
        &self.sampler.normalizer
    }

    /// DP3's data path: observations normalised with `norm`, points in `cloud`'s frame.
    pub fn with_observation(
        mut self,
        norm: Option<ObsNormalizer>,
        cloud: CloudFrame,
    ) -> Result<Self, PolicyError> {
        if let Some(n) = &norm {
            if n.state.dim() != self.config.state_dim
                || n.points.as_ref().is_some_and(|p| p.dim() != 3)
            {
                return Err(PolicyError::Config(format!(
                    "obs_normalizer: state width {} (policy {}), points width {:?} (3)",
                    n.state.dim(),
                    self.config.state_dim,
                    n.points.as_ref().map(|p| p.dim())
                )));
            }
        }
        self.obs_norm = norm;
        self.cloud = cloud;
        Ok(self)
    }

    pub fn obs_normalizer(&self) -> Option<&ObsNormalizer> {
        self.obs_norm.as_ref()
    }

    fn check(&self, obs: &Observation) -> Result<(), PolicyError> {
        if obs.points.len() != self.config.num_points {
            return Err(PolicyError::Observation(format!(
                "{} points, the policy takes {}",
                obs.points.len(),
                self.config.num_points
            )));
        }
        check_state(obs, self.config.state_dim)?;
        if let Some(i) = obs
            .points
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(PolicyError::Observation(format!(
                "point {i} is {:?}",
                obs.points[i]
            )));
        }
        Ok(())
    }

    /// The features of one frame [1, out + state_out].
    fn encode(&self, obs: &Observation) -> Tensor<B, 2> {
        let n = obs.points.len();
        let mut flat: Vec<f32> = obs.points.iter().flatten().copied().collect();
        let mut st = obs.state.clone();
        if let Some(norm) = &self.obs_norm {
            norm.state.normalize(&mut st);
            if let Some(p) = &norm.points {
                p.normalize(&mut flat);
            }
        }
        let points = Tensor::from_data(TensorData::new(flat, [1, n, 3]), &self.device);
        let state = Tensor::from_data(TensorData::new(st, [1, obs.state.len()]), &self.device);
        self.model.encode_frames(points, state)
    }

    /// Saves weights, config and normaliser into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        save_checkpoint(&self.model, &self.config, self.normalizer(), dir)?;
        save_obs_normalizer(self.obs_norm.as_ref(), dir)
    }

    /// Loads a checkpoint directory.
    pub fn load(dir: &Path, device: B::Device, seed: u64) -> Result<Self, PolicyError> {
        let (model, config, normalizer) = load_checkpoint::<B>(dir, &device)?;
        let obs = load_obs_normalizer(dir)?;
        // A tagged checkpoint says which frame its clouds are in (DP3: world).
        let frame = match stored_type(dir)?.as_deref() {
            Some("dp3") => CloudFrame::World,
            _ => CloudFrame::Camera,
        };
        let mut policy =
            Self::new(model, config, normalizer, device, seed)?.with_observation(obs, frame)?;
        policy.camera = load_camera(dir)?;
        Ok(policy)
    }
}

impl<B: Backend> Policy for Idp3Policy<B> {
    fn camera(&self) -> Option<&CameraSpec> {
        self.camera.as_ref()
    }

    fn reset(&mut self) {
        self.history.clear();
        self.sampler.reset();
    }

    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        self.check(obs)?;
        let f = self.encode(obs);
        push_filled(&mut self.history, f, self.config.n_obs_steps);
        Ok(())
    }

    fn n_obs_steps(&self) -> usize {
        self.config.n_obs_steps
    }

    fn num_points(&self) -> usize {
        self.config.num_points
    }

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs {
            cloud: Some(self.cloud),
            image: false,
            num_points: self.config.num_points,
        }
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        let cond = Tensor::cat(self.history.iter().cloned().collect(), 1);
        self.sampler.act(&self.model.unet, cond)
    }
}

/// Writes `model.mpk`, `config.json` and `normalizer.json` into `dir`, each atomically.
pub fn save_checkpoint<B: Backend>(
    model: &Idp3Model<B>,
    config: &Idp3Config,
    normalizer: &Normalizer,
    dir: &Path,
) -> Result<(), PolicyError> {
    save_weights(model, dir)?;
    let cfg = serde_json::to_vec_pretty(config).map_err(|e| io(dir, e))?;
    crate::util::write_atomic(&CheckpointDir(dir).config(), &cfg)
        .map_err(|e| io(&CheckpointDir(dir).config(), e))?;
    let norm = serde_json::to_vec_pretty(normalizer).map_err(|e| io(dir, e))?;
    crate::util::write_atomic(&CheckpointDir(dir).normalizer(), &norm)
        .map_err(|e| io(&CheckpointDir(dir).normalizer(), e))
}

/// Reads a checkpoint; a config that does not match the weights is an error naming the file.
pub fn load_checkpoint<B: Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(Idp3Model<B>, Idp3Config, Normalizer), PolicyError> {
    let read = |name: &str| std::fs::read(dir.join(name)).map_err(|e| io(&dir.join(name), e));
    let cfg_path = CheckpointDir(dir).config();
    let config: Idp3Config =
        serde_json::from_slice(&read(CheckpointDir::CONFIG)?).map_err(|e| {
            PolicyError::Checkpoint {
                file: cfg_path.to_path_buf(),
                source: e.into(),
            }
        })?;
    config
        .validate()
        .map_err(|source| PolicyError::CheckpointConfig {
            file: cfg_path.clone(),
            source,
        })?;
    let norm_path = CheckpointDir(dir).normalizer();
    let normalizer: Normalizer = serde_json::from_slice(&read(CheckpointDir::NORMALIZER)?)
        .map_err(|e| PolicyError::Checkpoint {
            file: norm_path.to_path_buf(),
            source: e.into(),
        })?;
    let model = load_weights(
        Idp3Model::<B>::new(&config, device),
        dir,
        CheckpointDir::CONFIG,
        device,
    )?;
    Ok((model, config, normalizer))
}
