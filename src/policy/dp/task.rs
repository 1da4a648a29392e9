//! Training the DP baseline through the shared loop: image windows of the episodes.

use crate::policy::common::diffusion::diffusion_loss;
use crate::run_dir::CheckpointDir;
use std::path::Path;

use burn::module::Module;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};

use super::config::{DpAugmentation, DpConfig, PretrainedMode};
use super::image::{resize_square, ImagePipeline};
use super::model::{init_dp_model, DpModel};
use super::policy::{load_dp_checkpoint, save_dp_checkpoint};
use crate::data::EpisodeData;
use crate::policy::common::normalizer::Normalizer;
use crate::policy::common::sampler::{window_frames, windows, Window};
use crate::policy::common::scheduler::DdimScheduler;
use crate::policy::common::trainer::TrainTask;
use crate::policy::PolicyError;
use crate::util::rng::Rng;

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
        cfg.validate()?;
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
        diffusion_loss(&model.unet, &self.sched, cond, act, rng)
    }

    fn save(&self, ema: &DpModel<B::InnerBackend>, dir: &Path) -> Result<(), PolicyError> {
        save_dp_checkpoint(ema, &self.tagged, &self.normalizer, &self.state_norm, dir)?;
        crate::policy::common::checkpoint::save_camera(self.data.camera.as_ref(), dir)
    }

    fn load(
        &self,
        dir: &Path,
        device: &B::Device,
    ) -> Result<DpModel<B::InnerBackend>, PolicyError> {
        let (model, cfg, _, _) = load_dp_checkpoint::<B::InnerBackend>(dir, device)?;
        if &cfg != self.cfg {
            return Err(PolicyError::Checkpoint {
                file: CheckpointDir(dir).policy().to_path_buf(),
                source: "the run was started with another policy config".into(),
            });
        }
        Ok(model)
    }

    fn config_json(&self) -> serde_json::Value {
        self.tagged.clone()
    }
}
