//! Training the point-cloud methods through the shared loop: iDP3 (and its ablations) on
//! camera-frame clouds as they are, DP3 with state and cloud min-max normalised.

use crate::policy::common::diffusion::diffusion_loss;
use crate::run_dir::CheckpointDir;
use std::path::Path;

use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Tensor, TensorData};

use super::config::Idp3Config;
use super::model::Idp3Model;
use super::policy::{load_checkpoint, save_checkpoint};
use crate::data::EpisodeData;
use crate::policy::common::checkpoint::{save_camera, save_obs_normalizer, write_json};
use crate::policy::common::normalizer::{Normalizer, ObsNormalizer};
use crate::policy::common::sampler::{window_frames, windows, Window};
use crate::policy::common::scheduler::DdimScheduler;
use crate::policy::common::trainer::{run_training, TrainConfig, TrainSummary, TrainTask};
use crate::policy::PolicyError;
use crate::util::rng::Rng;

/// One batch: points [b, n_obs, num_points, 3], state [b, n_obs, d], normalised actions [b, h, a];
/// with `obs_norm` (DP3) points and state are min-max normalised too.
#[allow(clippy::too_many_arguments)]
fn batch<B: burn::tensor::backend::Backend>(
    data: &EpisodeData,
    wins: &[Window],
    cfg: &Idp3Config,
    norm: &Normalizer,
    obs_norm: Option<&ObsNormalizer>,
    size: usize,
    rng: &mut Rng,
    device: &B::Device,
) -> (Tensor<B, 4>, Tensor<B, 3>, Tensor<B, 3>) {
    let (n_obs, np, h) = (cfg.n_obs_steps, cfg.num_points, cfg.horizon);
    let mut pts = Vec::with_capacity(size * n_obs * np * 3);
    let mut st = Vec::with_capacity(size * n_obs * cfg.state_dim);
    let mut act = Vec::with_capacity(size * h * cfg.action_dim);
    for _ in 0..size {
        let w = &wins[rng.below(wins.len())];
        let frames = window_frames(w, h);
        // One random subset of points per sample, shared by its frames (zero-padded when short).
        let mut idx: Vec<usize> = (0..data.points_per_frame).collect();
        crate::sensor::pointcloud::shuffle(&mut idx, rng);
        for &f in &frames[..n_obs] {
            let base = f * data.points_per_frame * 3;
            for k in 0..np {
                match idx.get(k) {
                    Some(&i) => pts.extend_from_slice(&data.points[base + i * 3..base + i * 3 + 3]),
                    None => pts.extend_from_slice(&[0.0; 3]),
                }
            }
            st.extend_from_slice(&data.state[f * cfg.state_dim..(f + 1) * cfg.state_dim]);
        }
        for &f in &frames {
            act.extend_from_slice(&data.action[f * cfg.action_dim..(f + 1) * cfg.action_dim]);
        }
    }
    norm.normalize(&mut act);
    if let Some(o) = obs_norm {
        o.state.normalize(&mut st);
        if let Some(p) = &o.points {
            p.normalize(&mut pts);
        }
    }
    (
        Tensor::from_data(TensorData::new(pts, [size, n_obs, np, 3]), device),
        Tensor::from_data(TensorData::new(st, [size, n_obs, cfg.state_dim]), device),
        Tensor::from_data(TensorData::new(act, [size, h, cfg.action_dim]), device),
    )
}

/// The point-cloud methods (iDP3 and its ablations; DP3 with `obs_norm`): [`Idp3Model`] on
/// windows of the episodes.
pub(crate) struct PointTask<'a> {
    pub cfg: &'a Idp3Config,
    pub data: &'a EpisodeData,
    pub wins: Vec<Window>,
    pub normalizer: Normalizer,
    /// DP3 min-max normalises state and cloud; iDP3 leaves them as they are.
    pub obs_norm: Option<ObsNormalizer>,
    pub sched: DdimScheduler,
    /// The tagged config (factory runs) written as `policy.json`; `None` for plain iDP3 runs.
    pub tagged: Option<serde_json::Value>,
}

impl<'a> PointTask<'a> {
    pub fn new(
        cfg: &'a Idp3Config,
        data: &'a EpisodeData,
        normalize_obs: bool,
        tagged: Option<serde_json::Value>,
    ) -> Result<Self, PolicyError> {
        cfg.validate()?;
        data.validate_points(cfg.state_dim, cfg.action_dim)?;
        let normalizer = Normalizer::fit_limits(&data.action, cfg.action_dim)
            .ok_or_else(|| PolicyError::Config("dataset: no actions".into()))?;
        let obs_norm = if normalize_obs {
            Some(ObsNormalizer {
                state: Normalizer::fit_limits(&data.state, cfg.state_dim)
                    .ok_or_else(|| PolicyError::Config("dataset: no state".into()))?,
                points: Some(
                    Normalizer::fit_limits(&data.points, 3)
                        .ok_or_else(|| PolicyError::Config("dataset: no points".into()))?,
                ),
            })
        } else {
            None
        };
        Ok(Self {
            cfg,
            data,
            wins: windows(
                &data.episode_ends,
                cfg.horizon,
                cfg.n_obs_steps - 1,
                cfg.n_action_steps - 1,
            ),
            normalizer,
            obs_norm,
            sched: cfg.scheduler(),
            tagged,
        })
    }
}

impl<B: AutodiffBackend> TrainTask<B> for PointTask<'_> {
    type Model = Idp3Model<B>;

    fn init(&self, device: &B::Device, seed: u64) -> Result<Self::Model, PolicyError> {
        Ok(Idp3Model::new_seeded(self.cfg, device, seed))
    }

    fn loss(
        &self,
        model: &Self::Model,
        size: usize,
        rng: &mut Rng,
        device: &B::Device,
    ) -> Tensor<B, 1> {
        let (pts, st, act) = batch::<B>(
            self.data,
            &self.wins,
            self.cfg,
            &self.normalizer,
            self.obs_norm.as_ref(),
            size,
            rng,
            device,
        );
        let cond = model.global_cond(pts, st);
        diffusion_loss(&model.unet, &self.sched, cond, act, rng)
    }

    fn save(&self, ema: &Idp3Model<B::InnerBackend>, dir: &Path) -> Result<(), PolicyError> {
        save_checkpoint(ema, self.cfg, &self.normalizer, dir)?;
        save_obs_normalizer(self.obs_norm.as_ref(), dir)?;
        save_camera(self.data.camera.as_ref(), dir)?;
        if let Some(t) = &self.tagged {
            write_json(&CheckpointDir(dir).policy(), t)?;
        }
        Ok(())
    }

    fn load(
        &self,
        dir: &Path,
        device: &B::Device,
    ) -> Result<Idp3Model<B::InnerBackend>, PolicyError> {
        let (ema_model, saved_cfg, _) = load_checkpoint::<B::InnerBackend>(dir, device)?;
        if &saved_cfg != self.cfg {
            return Err(PolicyError::Checkpoint {
                file: CheckpointDir(dir).config().to_path_buf(),
                source: "the run was started with another policy config".into(),
            });
        }
        Ok(ema_model)
    }

    fn config_json(&self) -> serde_json::Value {
        self.tagged
            .clone()
            .unwrap_or_else(|| serde_json::to_value(self.cfg).unwrap_or_default())
    }
}

/// Trains (or, with `resume`, continues) an iDP3 policy in `run_dir`. `progress` sees (step, loss)
/// after every step and returns false to stop early (as an interruption would; resume continues).
pub fn train<B: AutodiffBackend>(
    policy: &Idp3Config,
    tc: &TrainConfig,
    data: &EpisodeData,
    run_dir: &Path,
    resume: bool,
    device: &B::Device,
    progress: impl FnMut(usize, f32) -> bool,
) -> Result<TrainSummary, PolicyError> {
    let task = PointTask::new(policy, data, false, None)?;
    run_training::<B, _>(&task, tc, run_dir, resume, device, progress)
}
