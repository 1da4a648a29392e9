//! One entry point for every method: a tagged, self-describing [`PolicyConfig`] (iDP3 with its
//! ablations, DP3, DP), what observation each needs ([`PolicyInputs`]), and training
//! ([`train_policy`]) and loading ([`load_policy`]) through one code path.
//!
//! A run directory keeps the resolved tagged config (`policy_config.json`, and `policy.json` in
//! its `checkpoint/`), so loading needs nothing but the directory. Checkpoints from before the
//! factory (a plain `Idp3Config` in `config.json`, no `policy.json`) load as iDP3.
//!
//! Config files (JSON or TOML) name the method in `type`:
//! `{"type": "dp3", "horizon": 4, ...}` or, in TOML, `type = "dp"` followed by the `DpConfig`
//! fields. Unknown fields and unknown types are errors that name them.

use crate::run_dir::{CheckpointDir, RunDir};
use crate::util::InvalidConfig;
use std::path::Path;

use burn::backend::{Autodiff, Flex};
use burn::module::Module;
use burn::tensor::backend::{AutodiffBackend, Backend};
use serde::{Deserialize, Serialize};

use super::common::checkpoint::io;
use super::common::trainer::{run_training, TrainConfig, TrainSummary};
use super::device::ComputeDevice;
use super::dp::task::DpTask;
use super::dp::{DpConfig, DpModel, DpPolicy};
use super::idp3::task::PointTask;
use super::idp3::{Idp3Config, Idp3Model, Idp3Policy};
use super::interface::{Policy, PolicyError};
use crate::data::{CloudFrame, EpisodeData, PolicyInputs};

/// The methods the paper compares.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// iDP3: egocentric camera-frame clouds, the pyramid encoder.
    Idp3,
    /// DP3: world-frame cropped FPS clouds, the MLP encoder, normalised observations.
    Dp3,
    /// Diffusion Policy on RGB images (ResNet18 with GroupNorm).
    Dp,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Idp3 => "idp3",
            Method::Dp3 => "dp3",
            Method::Dp => "dp",
        }
    }
}

/// Size profiles: the published sizes (for GPUs) or scaled down to train in minutes on 2 cores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    Cpu,
    Paper,
}

impl Profile {
    pub fn name(self) -> &'static str {
        match self {
            Profile::Cpu => "cpu",
            Profile::Paper => "paper",
        }
    }
}

/// A policy of any method, tagged by `type`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum PolicyConfig {
    /// iDP3 or one of its encoder ablations (camera-frame clouds, action-only normalisation).
    Idp3(Idp3Config),
    /// DP3: the same network family, run on world-frame clouds with state and cloud normalised.
    Dp3(Idp3Config),
    /// The image Diffusion Policy baseline.
    Dp(DpConfig),
}

impl PolicyConfig {
    pub fn profile(method: Method, profile: Profile) -> PolicyConfig {
        match (method, profile) {
            (Method::Idp3, Profile::Paper) => PolicyConfig::Idp3(Idp3Config::paper()),
            (Method::Idp3, Profile::Cpu) => PolicyConfig::Idp3(Idp3Config::cpu()),
            (Method::Dp3, Profile::Paper) => PolicyConfig::Dp3(Idp3Config::dp3()),
            (Method::Dp3, Profile::Cpu) => PolicyConfig::Dp3(Idp3Config {
                down_dims: vec![64, 128, 256],
                step_embed_dim: 64,
                ..Idp3Config::dp3()
            }),
            (Method::Dp, Profile::Paper) => PolicyConfig::Dp(DpConfig::paper()),
            (Method::Dp, Profile::Cpu) => PolicyConfig::Dp(DpConfig::cpu()),
        }
    }

    pub fn method(&self) -> Method {
        match self {
            PolicyConfig::Idp3(_) => Method::Idp3,
            PolicyConfig::Dp3(_) => Method::Dp3,
            PolicyConfig::Dp(_) => Method::Dp,
        }
    }

    pub fn inputs(&self) -> PolicyInputs {
        match self {
            PolicyConfig::Idp3(c) => PolicyInputs {
                cloud: Some(CloudFrame::Camera),
                image: false,
                num_points: c.num_points,
            },
            PolicyConfig::Dp3(c) => PolicyInputs {
                cloud: Some(CloudFrame::World),
                image: false,
                num_points: c.num_points,
            },
            PolicyConfig::Dp(_) => PolicyInputs {
                cloud: None,
                image: true,
                num_points: 0,
            },
        }
    }

    /// The method's checks; the field is named under the method (`dp.crop_size`).
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        match self {
            PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => c.validate(),
            PolicyConfig::Dp(c) => c.validate(),
        }
        .map_err(|e| e.within(self.method().name()))
    }

    /// (horizon, n_obs_steps, n_action_steps, action_dim, state_dim).
    pub fn shape(&self) -> (usize, usize, usize, usize, usize) {
        match self {
            PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => (
                c.horizon,
                c.n_obs_steps,
                c.n_action_steps,
                c.action_dim,
                c.state_dim,
            ),
            PolicyConfig::Dp(c) => (
                c.horizon,
                c.n_obs_steps,
                c.n_action_steps,
                c.action_dim,
                c.state_dim,
            ),
        }
    }

    /// Parses a config file's text: JSON when `json`, TOML otherwise. A file without `type` is
    /// read as a plain `Idp3Config` (the format before the factory). Errors name the file.
    pub fn parse(text: &str, json: bool, file: &str) -> Result<PolicyConfig, PolicyError> {
        let value: serde_json::Value = if json {
            serde_json::from_str(text).map_err(|e| bad_file(file, e))?
        } else {
            let t: toml::Value = toml::from_str(text).map_err(|e| bad_file(file, e))?;
            serde_json::to_value(t).map_err(|e| bad_file(file, e))?
        };
        let cfg = if value.get("type").is_some() {
            serde_json::from_value::<PolicyConfig>(value).map_err(|e| bad_file(file, e))?
        } else {
            PolicyConfig::Idp3(serde_json::from_value(value).map_err(|e| bad_file(file, e))?)
        };
        cfg.validate().map_err(|source| PolicyError::ConfigFile {
            file: file.to_string(),
            source,
        })?;
        Ok(cfg)
    }

    /// Reads a config file (`.json` as JSON, anything else as TOML); see [`Self::parse`].
    pub fn load(path: &Path) -> Result<PolicyConfig, PolicyError> {
        let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
        let json = path.extension().is_some_and(|e| e == "json");
        Self::parse(&text, json, &path.display().to_string())
    }

    /// Parameter counts per module, the global condition width and the config, as JSON.
    pub fn describe(&self) -> serde_json::Value {
        let d = Default::default();
        let cfg = serde_json::to_value(self).unwrap_or_default();
        match self {
            PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
                let m = Idp3Model::<Flex>::new(c, &d);
                let (p, s, u) = (
                    m.points.num_params(),
                    m.state.num_params(),
                    m.unet.num_params(),
                );
                serde_json::json!({
                    "policy": self.method().name(),
                    "point_encoder": p, "state_mlp": s, "encoder": p + s, "unet": u,
                    "total": p + s + u, "global_cond_dim": c.global_cond_dim(), "config": cfg,
                })
            }
            PolicyConfig::Dp(c) => {
                let m = DpModel::<Flex>::new_seeded(c, &d, 0);
                let (e, u) = (m.encoder.num_params(), m.unet.num_params());
                serde_json::json!({
                    "policy": "dp",
                    "image_encoder": e, "encoder": e, "unet": u, "total": e + u,
                    "global_cond_dim": c.global_cond_dim(), "config": cfg,
                })
            }
        }
    }
}

/// The reference's training hyper-parameters for a method: AdamW 1e-4 (0.95, 0.999), weight
/// decay 1e-6, 500 warm-up steps, with its batch size (iDP3 64, DP3 128, DP 32).
pub fn reference_train_config(method: Method) -> TrainConfig {
    TrainConfig {
        batch_size: match method {
            Method::Idp3 => 64,
            Method::Dp3 => 128,
            Method::Dp => 32,
        },
        ..TrainConfig::default()
    }
}

/// The reference's training length in epochs over the training frames: iDP3 301
/// (`config/idp3.yaml`), DP3 3000 (DP3's `dp3.yaml`), DP 301 (iDP3's `dp_224x224_r3m.yaml`).
pub fn reference_epochs(method: Method) -> f64 {
    match method {
        Method::Idp3 | Method::Dp => 301.0,
        Method::Dp3 => 3000.0,
    }
}

fn bad_file(file: &str, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Config(format!(
        "malformed policy config {file}: {}",
        e.to_string().trim_end()
    ))
}

/// The CPU backend everything defaults to.
pub type CpuBackend = Flex;

/// Trains any method on the default CPU backend (`Autodiff<Flex>`); see [`train_policy_on`].
pub fn train_policy(
    cfg: &PolicyConfig,
    tc: &TrainConfig,
    data: &EpisodeData,
    run_dir: &Path,
    resume: bool,
    progress: impl FnMut(usize, f32) -> bool,
) -> Result<TrainSummary, PolicyError> {
    train_policy_on::<Autodiff<Flex>>(
        cfg,
        tc,
        data,
        run_dir,
        resume,
        &Default::default(),
        progress,
    )
}

/// Trains any method on `device` (see [`train_policy_on`]); a device this build lacks is an
/// error naming the cargo feature.
pub fn train_policy_with(
    device: ComputeDevice,
    cfg: &PolicyConfig,
    tc: &TrainConfig,
    data: &EpisodeData,
    run_dir: &Path,
    resume: bool,
    progress: impl FnMut(usize, f32) -> bool,
) -> Result<TrainSummary, PolicyError> {
    device.check()?;
    match device {
        #[cfg(feature = "cuda")]
        ComputeDevice::Cuda => train_policy_on::<Autodiff<burn::backend::Cuda>>(
            cfg,
            tc,
            data,
            run_dir,
            resume,
            &Default::default(),
            progress,
        ),
        #[cfg(feature = "wgpu")]
        ComputeDevice::Wgpu => train_policy_on::<Autodiff<burn::backend::Wgpu>>(
            cfg,
            tc,
            data,
            run_dir,
            resume,
            &Default::default(),
            progress,
        ),
        // `check` refused the devices this build lacks.
        _ => train_policy(cfg, tc, data, run_dir, resume, progress),
    }
}

/// Trains (or, with `resume`, continues) any method in `run_dir` on backend `B`. The run
/// directory's `policy_config.json` and `checkpoint/policy.json` hold the tagged config.
pub fn train_policy_on<B: AutodiffBackend>(
    cfg: &PolicyConfig,
    tc: &TrainConfig,
    data: &EpisodeData,
    run_dir: &Path,
    resume: bool,
    device: &B::Device,
    progress: impl FnMut(usize, f32) -> bool,
) -> Result<TrainSummary, PolicyError> {
    cfg.validate()?;
    let tagged = serde_json::to_value(cfg).map_err(|e| PolicyError::Config(e.to_string()))?;
    match cfg {
        PolicyConfig::Idp3(c) => {
            let task = PointTask::new(c, data, false, Some(tagged))?;
            run_training::<B, _>(&task, tc, run_dir, resume, device, progress)
        }
        PolicyConfig::Dp3(c) => {
            let task = PointTask::new(c, data, true, Some(tagged))?;
            run_training::<B, _>(&task, tc, run_dir, resume, device, progress)
        }
        PolicyConfig::Dp(c) => {
            let task = DpTask::new(c, data, tagged)?;
            run_training::<B, _>(&task, tc, run_dir, resume, device, progress)
        }
    }
}

/// The checkpoint directory of a run directory (or the directory itself).
pub fn checkpoint_dir(dir: &Path) -> std::path::PathBuf {
    let checkpoint = RunDir(dir).checkpoint();
    if checkpoint.is_dir() {
        checkpoint
    } else {
        dir.to_path_buf()
    }
}

/// The tagged config of a run or checkpoint directory (plain iDP3 checkpoints read as iDP3).
pub fn stored_config(dir: &Path) -> Result<PolicyConfig, PolicyError> {
    let dir = checkpoint_dir(dir);
    let tagged = CheckpointDir(&dir).policy();
    let (path, legacy) = if tagged.exists() {
        (tagged, false)
    } else {
        (CheckpointDir(&dir).config(), true)
    };
    let bytes = std::fs::read(&path).map_err(|e| io(&path, e))?;
    let err = |e: serde_json::Error| PolicyError::Checkpoint {
        file: path.to_path_buf(),
        source: e.into(),
    };
    if legacy {
        Ok(PolicyConfig::Idp3(
            serde_json::from_slice(&bytes).map_err(err)?,
        ))
    } else {
        serde_json::from_slice(&bytes).map_err(err)
    }
}

/// Loads the EMA policy of a run directory (or its `checkpoint/`) on the CPU backend.
pub fn load_policy(run_dir: &Path, seed: u64) -> Result<Box<dyn Policy>, PolicyError> {
    load_policy_on::<Flex>(run_dir, Default::default(), seed)
}

/// Loads the EMA policy of a run directory (or its `checkpoint/`) on `device`.
pub fn load_policy_with(
    device: ComputeDevice,
    run_dir: &Path,
    seed: u64,
) -> Result<Box<dyn Policy>, PolicyError> {
    device.check()?;
    match device {
        #[cfg(feature = "cuda")]
        ComputeDevice::Cuda => {
            load_policy_on::<burn::backend::Cuda>(run_dir, Default::default(), seed)
        }
        #[cfg(feature = "wgpu")]
        ComputeDevice::Wgpu => {
            load_policy_on::<burn::backend::Wgpu>(run_dir, Default::default(), seed)
        }
        _ => load_policy(run_dir, seed),
    }
}

/// Loads the EMA policy of a run directory on backend `B`, picking the model from the stored
/// config.
pub fn load_policy_on<B: Backend>(
    run_dir: &Path,
    device: B::Device,
    seed: u64,
) -> Result<Box<dyn Policy>, PolicyError>
where
    B::Device: 'static,
{
    let dir = checkpoint_dir(run_dir);
    let cfg = stored_config(&dir)?;
    Ok(match cfg {
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
            // Reads the observation normaliser and the cloud frame too (see `Idp3Policy::load`).
            let p = Idp3Policy::<B>::load(&dir, device, seed)?;
            if p.config != c {
                return Err(PolicyError::Checkpoint {
                    file: CheckpointDir(&dir).policy().to_path_buf(),
                    source: "does not match config.json".into(),
                });
            }
            Box::new(p)
        }
        PolicyConfig::Dp(_) => Box::new(DpPolicy::<B>::load(&dir, device, seed)?),
    })
}
