//! The iDP3 diffusion policy: observation encoder (pyramid point encoder + state MLP, two frames
//! concatenated into the global condition), the conditional U-Net, and the DDIM scheduler.
//!
//! Noise and timesteps are drawn from the harness's own seeded generator on the CPU and uploaded,
//! so training batches and sampling are deterministic for a seed on every backend.

use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::network::{
    ConditionalUnet1d, MlpPointEncoder, PointEncoder, PyramidPointEncoder, StateMlp,
};
use super::scheduler::{DdimScheduler, DdimVariant, Prediction};
use crate::util::rng::Rng;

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

    pub fn validate(&self) -> Result<(), String> {
        let levels = self.down_dims.len();
        if levels == 0 {
            return Err("down_dims must not be empty".into());
        }
        let factor = 1usize << (levels - 1);
        if self.horizon % factor != 0 {
            return Err(format!(
                "horizon {} must be divisible by {factor} for {levels} U-Net levels",
                self.horizon
            ));
        }
        if self.n_obs_steps == 0
            || self.n_obs_steps > self.horizon
            || self.n_action_steps + self.n_obs_steps - 1 > self.horizon
        {
            return Err(format!(
                "n_obs_steps {} and n_action_steps {} do not fit horizon {}",
                self.n_obs_steps, self.n_action_steps, self.horizon
            ));
        }
        if let Some(d) = self
            .down_dims
            .iter()
            .chain([&self.encoder_hidden])
            .find(|d| **d % self.n_groups != 0)
        {
            return Err(format!(
                "channel count {d} is not divisible by n_groups {}",
                self.n_groups
            ));
        }
        if self.train_timesteps == 0
            || self.inference_steps == 0
            || self.inference_steps > self.train_timesteps
        {
            return Err(format!(
                "inference_steps {} must lie in 1..={}",
                self.inference_steps, self.train_timesteps
            ));
        }
        Ok(())
    }

    pub fn scheduler(&self) -> DdimScheduler {
        DdimScheduler::new(self.train_timesteps, Prediction::Sample, self.ddim)
    }
}

#[derive(Module, Debug)]
pub struct Idp3Model<B: Backend> {
    pub points: PointEncoder<B>,
    pub state: StateMlp<B>,
    pub unet: ConditionalUnet1d<B>,
}

impl<B: Backend> Idp3Model<B> {
    /// A model with the initial weights of seed 0 (see [`Self::new_seeded`]).
    pub fn new(cfg: &Idp3Config, device: &B::Device) -> Self {
        Self::new_seeded(cfg, device, 0)
    }

    fn build(cfg: &Idp3Config, device: &B::Device) -> Self {
        Self {
            points: match cfg.encoder {
                EncoderKind::ConvPyramid => {
                    PointEncoder::MultiStage(PyramidPointEncoder::with_pyramid(
                        cfg.encoder_hidden,
                        cfg.encoder_out,
                        cfg.encoder_stages,
                        true,
                        device,
                    ))
                }
                EncoderKind::Conv => PointEncoder::MultiStage(PyramidPointEncoder::with_pyramid(
                    cfg.encoder_hidden,
                    cfg.encoder_out,
                    cfg.encoder_stages,
                    false,
                    device,
                )),
                EncoderKind::Linear => PointEncoder::Mlp(MlpPointEncoder::new(
                    &DP3_ENCODER_DIMS,
                    cfg.encoder_out,
                    false,
                    device,
                )),
                EncoderKind::LinearPyramid => PointEncoder::Mlp(MlpPointEncoder::new(
                    &DP3_ENCODER_DIMS,
                    cfg.encoder_out,
                    true,
                    device,
                )),
            },
            state: StateMlp::new(cfg.state_dim, cfg.state_hidden, cfg.state_out, device),
            unet: ConditionalUnet1d::new(
                cfg.action_dim,
                cfg.global_cond_dim(),
                cfg.step_embed_dim,
                &cfg.down_dims,
                cfg.kernel_size,
                cfg.n_groups,
                device,
            ),
        }
    }

    /// A model whose initial weights depend only on `seed` (see [`seeded_init`]).
    pub fn new_seeded(cfg: &Idp3Config, device: &B::Device, seed: u64) -> Self {
        seeded_init(device, seed, || Self::build(cfg, device))
    }

    /// Per-frame features: points [frames, n, 3], state [frames, state_dim] -> [frames, out + state_out].
    pub fn encode_frames(&self, points: Tensor<B, 3>, state: Tensor<B, 2>) -> Tensor<B, 2> {
        Tensor::cat(
            vec![self.points.forward(points), self.state.forward(state)],
            1,
        )
    }

    /// The global condition from `n_obs` frames per sample: points [b, n_obs, n, 3], state [b, n_obs, d].
    pub fn global_cond(&self, points: Tensor<B, 4>, state: Tensor<B, 3>) -> Tensor<B, 2> {
        let [b, t, n, c] = points.dims();
        let d = state.dims()[2];
        let f = self.encode_frames(points.reshape([b * t, n, c]), state.reshape([b * t, d]));
        let w = f.dims()[1];
        f.reshape([b, t * w])
    }

    /// The training loss (sample prediction): MSE between the U-Net's x0 estimate and the clean
    /// normalised action sequence, with timesteps and noise drawn from `rng`.
    pub fn loss(
        &self,
        sched: &DdimScheduler,
        cond: Tensor<B, 2>,
        actions: Tensor<B, 3>,
        rng: &mut Rng,
    ) -> Tensor<B, 1> {
        let (noisy, _, t) = add_training_noise(sched, actions.clone(), rng);
        let pred = self.unet.forward(noisy, t, cond);
        (pred - actions).powi_scalar(2).mean()
    }

    /// DDIM sampling of a normalised action sequence [b, horizon, action_dim].
    pub fn sample(
        &self,
        sched: &DdimScheduler,
        inference_steps: usize,
        cond: Tensor<B, 2>,
        horizon: usize,
        action_dim: usize,
        rng: &mut Rng,
    ) -> Tensor<B, 3> {
        let b = cond.dims()[0];
        let device = cond.device();
        let mut x = normal_tensor::<B, 3>([b, horizon, action_dim], rng, &device);
        for t in sched.timesteps(inference_steps) {
            let tt = Tensor::<B, 1>::from_floats(vec![t as f32; b].as_slice(), &device);
            let out = self.unet.forward(x.clone(), tt, cond.clone());
            let c = sched.step_coefficients(t, inference_steps);
            let mut next = out.clone().clamp(-1.0, 1.0) * c.clipped;
            if c.raw != 0.0 {
                next = next + out * c.raw;
            }
            if c.sample != 0.0 {
                next = next + x * c.sample;
            }
            x = next;
        }
        x
    }
}

/// Builds a module whose initial weights depend only on `seed`. Burn draws initial weights from
/// the backend's global generator, so seeding and building happen under one lock: models built
/// concurrently on other threads cannot interleave their draws.
pub fn seeded_init<B: Backend, M: Module<B>>(
    device: &B::Device,
    seed: u64,
    build: impl FnOnce() -> M,
) -> M {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    B::seed(device, seed);
    let model = build();
    // Parameters are initialised lazily on first use: force every draw while the lock is held.
    struct Touch;
    impl<B: Backend> burn::module::ModuleVisitor<B> for Touch {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<B, D>>) {
            let _ = param.val();
        }
    }
    model.visit(&mut Touch);
    model
}

/// The forward process of a training step, shared by every diffusion policy: a timestep per
/// sample and Gaussian noise drawn from `rng` (in that order), and the noised actions. Returns
/// (noisy actions, the noise, the timesteps as floats).
pub fn add_training_noise<B: Backend>(
    sched: &DdimScheduler,
    actions: Tensor<B, 3>,
    rng: &mut Rng,
) -> (Tensor<B, 3>, Tensor<B, 3>, Tensor<B, 1>) {
    let [b, h, a] = actions.dims();
    let device = actions.device();
    let ts: Vec<usize> = (0..b).map(|_| rng.below(sched.train_steps)).collect();
    let (ca, cb): (Vec<f32>, Vec<f32>) =
        ts.iter().map(|&t| sched.add_noise_coefficients(t)).unzip();
    let noise = normal_tensor::<B, 3>([b, h, a], rng, &device);
    let ca = Tensor::<B, 1>::from_floats(ca.as_slice(), &device).reshape([b, 1, 1]);
    let cb = Tensor::<B, 1>::from_floats(cb.as_slice(), &device).reshape([b, 1, 1]);
    let noisy = actions * ca + noise.clone() * cb;
    let t = Tensor::<B, 1>::from_floats(
        ts.iter().map(|&t| t as f32).collect::<Vec<_>>().as_slice(),
        &device,
    );
    (noisy, noise, t)
}

/// A tensor of standard normal numbers from the harness's generator.
pub fn normal_tensor<B: Backend, const D: usize>(
    shape: [usize; D],
    rng: &mut Rng,
    device: &B::Device,
) -> Tensor<B, D> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}
