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
use super::scheduler::DdimScheduler;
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
}

/// One observation frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Camera-frame points (x, y, z), exactly `num_points` of them.
    pub points: Vec<[f32; 3]>,
    /// The 32-d state.
    pub state: Vec<f32>,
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
        })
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
        let flat: Vec<f32> = obs.points.iter().flatten().copied().collect();
        let points = Tensor::from_data(TensorData::new(flat, [1, n, 3]), &self.device);
        let state = Tensor::from_data(
            TensorData::new(obs.state.clone(), [1, obs.state.len()]),
            &self.device,
        );
        self.model.encode_frames(points, state)
    }

    /// Saves weights, config and normaliser into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        save_checkpoint(&self.model, &self.config, &self.normalizer, dir)
    }

    /// Loads a checkpoint directory.
    pub fn load(dir: &Path, device: B::Device, seed: u64) -> Result<Self, PolicyError> {
        let (model, config, normalizer) = load_checkpoint::<B>(dir, &device)?;
        Self::new(model, config, normalizer, device, seed)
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
        let mut v = x
            .into_data()
            .to_vec::<f32>()
            .map_err(|e| PolicyError::Observation(format!("{e:?}")))?;
        self.normalizer.unnormalize(&mut v);
        let a = self.config.action_dim;
        let first = self.config.n_obs_steps - 1;
        Ok((first..first + self.config.n_action_steps)
            .map(|k| v[k * a..(k + 1) * a].to_vec())
            .collect())
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes `model.mpk`, `config.json` and `normalizer.json` into `dir`, each atomically.
pub fn save_checkpoint<B: Backend>(
    model: &Idp3Model<B>,
    config: &Idp3Config,
    normalizer: &Normalizer,
    dir: &Path,
) -> Result<(), PolicyError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    // Written beside the final file, then renamed over it (the recorder sets the extension).
    let tmp = dir.join(".model-partial");
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    model
        .clone()
        .save_file(&tmp, &recorder)
        .map_err(|e| io(&tmp, format!("{e:?}")))?;
    let written = tmp.with_extension("mpk");
    std::fs::rename(&written, dir.join("model.mpk")).map_err(|e| io(&written, e))?;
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
    let weights = dir.join("model.mpk");
    if !weights.exists() {
        return Err(io(&weights, "no such file"));
    }
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    let fresh = Idp3Model::<B>::new(&config, device);
    let expected = param_shapes(&fresh);
    let mismatch = || PolicyError::Checkpoint {
        file: weights.display().to_string(),
        message: "the weights do not match config.json (different sizes)".into(),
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
    Ok((model, config, normalizer))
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
