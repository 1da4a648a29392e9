//! The `Policy` interface that evaluation and deployment use, the iDP3 policy behind it, and its
//! checkpoints (weights in burn's named MessagePack record, config and normaliser as JSON, each
//! written atomically).

use std::collections::VecDeque;
use std::path::Path;

use burn::module::Module;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use super::diffusion::{Idp3Config, Idp3Model};
use super::normalizer::Normalizer;
use super::registry::{CloudFrame, PolicyInputs};
use super::scheduler::DdimScheduler;
use crate::record::RgbImage;
use crate::util::rng::Rng;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot read or write {file}: {message}")]
    Io { file: String, message: String },
    #[error("checkpoint {file}: {message}")]
    Checkpoint { file: String, message: String },
    #[error("observation: {0}")]
    Observation(String),
    #[error("invalid policy config: {0}")]
    Config(String),
    #[error(transparent)]
    Pretrained(#[from] super::resnet::PretrainedError),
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

/// The executed part of a sampled chunk: unnormalised, from the last observed step on,
/// `n_action_steps` actions of `action_dim` (the reference's action slicing).
pub fn executed_actions<B: Backend>(
    sampled: Tensor<B, 3>,
    normalizer: &Normalizer,
    action_dim: usize,
    n_obs_steps: usize,
    n_action_steps: usize,
) -> Result<Vec<Vec<f32>>, PolicyError> {
    let mut v = sampled
        .into_data()
        .to_vec::<f32>()
        .map_err(|e| PolicyError::Observation(format!("{e:?}")))?;
    normalizer.unnormalize(&mut v);
    let first = n_obs_steps - 1;
    Ok((first..first + n_action_steps)
        .map(|k| v[k * action_dim..(k + 1) * action_dim].to_vec())
        .collect())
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

/// Min-max normalisers of the observation (DP3 normalises state and cloud, DP the state; iDP3
/// none), stored with the weights as `obs_normalizer.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsNormalizer {
    pub state: Normalizer,
    /// Per xyz channel; `None` for image policies.
    pub points: Option<Normalizer>,
}

/// iDP3 at inference time. The encoder is deterministic, so the previous frame's features are
/// kept and only the new frame is encoded per call.
pub struct Idp3Policy<B: Backend> {
    pub model: Idp3Model<B>,
    pub config: Idp3Config,
    pub normalizer: Normalizer,
    scheduler: DdimScheduler,
    device: B::Device,
    seed: u64,
    rng: Rng,
    history: VecDeque<Tensor<B, 2>>,
    obs_norm: Option<ObsNormalizer>,
    cloud: CloudFrame,
}

impl<B: Backend> Idp3Policy<B> {
    pub fn new(
        model: Idp3Model<B>,
        config: Idp3Config,
        normalizer: Normalizer,
        device: B::Device,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        config.validate().map_err(PolicyError::Config)?;
        if normalizer.dim() != config.action_dim {
            return Err(PolicyError::Config(format!(
                "the normaliser has {} dimensions, the action {}",
                normalizer.dim(),
                config.action_dim
            )));
        }
        let scheduler = config.scheduler();
        Ok(Self {
            model,
            config,
            normalizer,
            scheduler,
            device,
            seed,
            rng: Rng::derive(seed, "policy-sampling"),
            history: VecDeque::new(),
            obs_norm: None,
            cloud: CloudFrame::Camera,
        })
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
        save_checkpoint(&self.model, &self.config, &self.normalizer, dir)?;
        save_obs_normalizer(self.obs_norm.as_ref(), dir)
    }

    /// Loads a checkpoint directory.
    pub fn load(dir: &Path, device: B::Device, seed: u64) -> Result<Self, PolicyError> {
        let (model, config, normalizer) = load_checkpoint::<B>(dir, &device)?;
        let obs = load_obs_normalizer(dir)?;
        // A registry checkpoint says which frame its clouds are in (DP3: world).
        let frame = match super::registry::stored_config(dir)? {
            super::registry::PolicyConfig::Dp3(_) => CloudFrame::World,
            _ => CloudFrame::Camera,
        };
        Self::new(model, config, normalizer, device, seed)?.with_observation(obs, frame)
    }
}

impl<B: Backend> Policy for Idp3Policy<B> {
    fn reset(&mut self) {
        self.history.clear();
        self.rng = Rng::derive(self.seed, "policy-sampling");
    }

    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        self.check(obs)?;
        let f = self.encode(obs);
        // Before n_obs frames exist, the first frame repeats (the training sampler's padding).
        while self.history.len() + 1 < self.config.n_obs_steps {
            self.history.push_back(f.clone());
        }
        self.history.push_back(f);
        while self.history.len() > self.config.n_obs_steps {
            self.history.pop_front();
        }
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
        let x = self.model.sample(
            &self.scheduler,
            self.config.inference_steps,
            cond,
            self.config.horizon,
            self.config.action_dim,
            &mut self.rng,
        );
        executed_actions(
            x,
            &self.normalizer,
            self.config.action_dim,
            self.config.n_obs_steps,
            self.config.n_action_steps,
        )
    }
}

pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes `obs_normalizer.json` (or removes a stale one when there is none), atomically.
pub fn save_obs_normalizer(norm: Option<&ObsNormalizer>, dir: &Path) -> Result<(), PolicyError> {
    let path = dir.join("obs_normalizer.json");
    match norm {
        Some(n) => {
            let bytes = serde_json::to_vec_pretty(n).map_err(|e| io(&path, e))?;
            crate::util::write_atomic(&path, &bytes).map_err(|e| io(&path, e))
        }
        None if path.exists() => std::fs::remove_file(&path).map_err(|e| io(&path, e)),
        None => Ok(()),
    }
}

/// Reads `obs_normalizer.json` when the checkpoint has one (DP3, DP).
pub fn load_obs_normalizer(dir: &Path) -> Result<Option<ObsNormalizer>, PolicyError> {
    let path = dir.join("obs_normalizer.json");
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| PolicyError::Checkpoint {
            file: path.display().to_string(),
            message: e.to_string(),
        })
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
    crate::util::write_atomic(&dir.join("config.json"), &cfg)
        .map_err(|e| io(&dir.join("config.json"), e))?;
    let norm = serde_json::to_vec_pretty(normalizer).map_err(|e| io(dir, e))?;
    crate::util::write_atomic(&dir.join("normalizer.json"), &norm)
        .map_err(|e| io(&dir.join("normalizer.json"), e))
}

/// Reads a checkpoint; a config that does not match the weights is an error naming the file.
pub fn load_checkpoint<B: Backend>(
    dir: &Path,
    device: &B::Device,
) -> Result<(Idp3Model<B>, Idp3Config, Normalizer), PolicyError> {
    let read = |name: &str| std::fs::read(dir.join(name)).map_err(|e| io(&dir.join(name), e));
    let cfg_path = dir.join("config.json");
    let config: Idp3Config =
        serde_json::from_slice(&read("config.json")?).map_err(|e| PolicyError::Checkpoint {
            file: cfg_path.display().to_string(),
            message: e.to_string(),
        })?;
    config.validate().map_err(|m| PolicyError::Checkpoint {
        file: cfg_path.display().to_string(),
        message: m,
    })?;
    let norm_path = dir.join("normalizer.json");
    let normalizer: Normalizer =
        serde_json::from_slice(&read("normalizer.json")?).map_err(|e| PolicyError::Checkpoint {
            file: norm_path.display().to_string(),
            message: e.to_string(),
        })?;
    let model = load_weights(
        Idp3Model::<B>::new(&config, device),
        dir,
        "config.json",
        device,
    )?;
    Ok((model, config, normalizer))
}

/// Writes `dir/model.mpk` (burn's named MessagePack record) atomically.
pub fn save_weights<B: Backend, M: Module<B>>(model: &M, dir: &Path) -> Result<(), PolicyError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    // Written beside the final file, then renamed over it (the recorder sets the extension).
    let tmp = dir.join(".model-partial");
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    model
        .clone()
        .save_file(&tmp, &recorder)
        .map_err(|e| io(&tmp, format!("{e:?}")))?;
    let written = tmp.with_extension("mpk");
    std::fs::rename(&written, dir.join("model.mpk")).map_err(|e| io(&written, e))
}

/// Loads `dir/model.mpk` into `fresh` (a model built from the checkpoint's config, named by
/// `config_name` in errors); weights of other sizes are an error, not a panic.
pub fn load_weights<B: Backend, M: Module<B>>(
    fresh: M,
    dir: &Path,
    config_name: &str,
    device: &B::Device,
) -> Result<M, PolicyError> {
    let weights = dir.join("model.mpk");
    if !weights.exists() {
        return Err(io(&weights, "no such file"));
    }
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    let expected = param_shapes(&fresh);
    let mismatch = || PolicyError::Checkpoint {
        file: weights.display().to_string(),
        message: format!("the weights do not match {config_name} (different sizes)"),
    };
    // burn takes the record's tensors as they are (or panics on a structural mismatch), so the
    // shapes are compared explicitly.
    let model = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        fresh.load_file(weights.clone(), &recorder, device)
    }))
    .map_err(|_| mismatch())?
    .map_err(|e| PolicyError::Checkpoint {
        file: weights.display().to_string(),
        message: format!("{e:?}"),
    })?;
    if param_shapes(&model) != expected {
        return Err(mismatch());
    }
    Ok(model)
}

/// The shape of every float parameter, in visiting order.
pub fn param_shapes<B: Backend, M: Module<B>>(model: &M) -> Vec<Vec<usize>> {
    struct Shapes(Vec<Vec<usize>>);
    impl<B: Backend> burn::module::ModuleVisitor<B> for Shapes {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<B, D>>) {
            self.0.push(param.val().dims().to_vec());
        }
    }
    let mut s = Shapes(Vec::new());
    model.visit(&mut s);
    s.0
}
