//! The diffusion pieces every method shares: the forward process of a training step, the loss
//! (sample or epsilon prediction, as the scheduler says), the one DDIM sampling loop, seeded
//! initialisation, and the executed part of a sampled chunk.
//!
//! Noise and timesteps come from the harness's seeded generator on the CPU and are uploaded, so
//! training and sampling are deterministic for a seed on every backend.

use crate::util::InvalidConfig;
use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use super::normalizer::Normalizer;
use super::scheduler::{DdimScheduler, Prediction};
use super::unet::ConditionalUnet1d;
use crate::policy::PolicyError;
use crate::util::rng::Rng;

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
fn add_training_noise<B: Backend>(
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
fn normal_tensor<B: Backend, const D: usize>(
    shape: [usize; D],
    rng: &mut Rng,
    device: &B::Device,
) -> Tensor<B, D> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// The executed part of a sampled chunk: unnormalised, from the last observed step on,
/// `n_action_steps` actions of `action_dim` (the reference's action slicing).
fn executed_actions<B: Backend>(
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

/// The training loss of one batch: MSE between the U-Net's output and its target, the clean
/// normalised actions under sample prediction (iDP3, DP3) or the added noise under epsilon
/// prediction (DP), with timesteps and noise drawn from `rng`.
pub fn diffusion_loss<B: Backend>(
    unet: &ConditionalUnet1d<B>,
    sched: &DdimScheduler,
    cond: Tensor<B, 2>,
    actions: Tensor<B, 3>,
    rng: &mut Rng,
) -> Tensor<B, 1> {
    let (noisy, noise, t) = add_training_noise(sched, actions.clone(), rng);
    let target = match sched.prediction {
        Prediction::Sample => actions,
        Prediction::Epsilon => noise,
    };
    (unet.forward(noisy, t, cond) - target)
        .powi_scalar(2)
        .mean()
}

/// DDIM sampling of a normalised action sequence [b, horizon, action_dim] from Gaussian noise
/// drawn from `rng`, conditioned on `cond` [b, global_cond_dim]: the one sampling loop of every
/// method (the step is [`DdimScheduler::step`] on tensors).
pub fn sample_chunk<B: Backend>(
    unet: &ConditionalUnet1d<B>,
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
        let out = unet.forward(x.clone(), tt, cond.clone());
        x = ddim_step(sched, out, t, x, inference_steps);
    }
    x
}

/// One DDIM step from `t` on the network output `out` and the current sample `x`.
fn ddim_step<B: Backend>(
    sched: &DdimScheduler,
    out: Tensor<B, 3>,
    t: usize,
    x: Tensor<B, 3>,
    inference_steps: usize,
) -> Tensor<B, 3> {
    let c = sched.step_coefficients(t, inference_steps);
    match sched.prediction {
        Prediction::Sample => {
            let mut next = out.clone().clamp(-1.0, 1.0) * c.clipped;
            if c.raw != 0.0 {
                next = next + out * c.raw;
            }
            if c.sample != 0.0 {
                next = next + x * c.sample;
            }
            next
        }
        // x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t), clipped, then
        // x_prev = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps.
        Prediction::Epsilon => {
            let (sa, sb) = sched.add_noise_coefficients(t);
            let x0 = ((x - out.clone() * sb) / sa).clamp(-1.0, 1.0);
            x0 * c.clipped + out * c.raw
        }
    }
}

/// The sizes of an action chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkShape {
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub action_dim: usize,
    pub inference_steps: usize,
}

impl ChunkShape {
    /// Checks what every method's chunk and U-Net must satisfy: a horizon the U-Net's levels
    /// can halve, observation and action steps that fit the horizon, channel counts divisible
    /// by the GroupNorm groups, and inference steps within the training timesteps.
    pub fn validate(
        &self,
        down_dims: &[usize],
        n_groups: usize,
        train_timesteps: usize,
    ) -> Result<(), InvalidConfig> {
        let levels = down_dims.len();
        if levels == 0 {
            return Err(InvalidConfig::new("down_dims", "[]", "must not be empty"));
        }
        let factor = 1usize << (levels - 1);
        if !self.horizon.is_multiple_of(factor) {
            return Err(InvalidConfig::new(
                "horizon",
                self.horizon,
                format!("must be divisible by {factor} for {levels} U-Net levels"),
            ));
        }
        if self.n_obs_steps == 0 || self.n_obs_steps > self.horizon {
            return Err(InvalidConfig::new(
                "n_obs_steps",
                self.n_obs_steps,
                format!("must lie in 1..=horizon {}", self.horizon),
            ));
        }
        if self.n_action_steps == 0 || self.n_action_steps + self.n_obs_steps - 1 > self.horizon {
            return Err(InvalidConfig::new(
                "n_action_steps",
                self.n_action_steps,
                format!(
                    "with n_obs_steps {} does not fit horizon {}",
                    self.n_obs_steps, self.horizon
                ),
            ));
        }
        if let Some(d) = down_dims.iter().find(|d| **d % n_groups != 0) {
            return Err(InvalidConfig::new(
                "down_dims",
                format!("{down_dims:?}"),
                format!("channel count {d} is not divisible by n_groups {n_groups}"),
            ));
        }
        if train_timesteps == 0 {
            return Err(InvalidConfig::new("train_timesteps", 0, "must be positive"));
        }
        if self.inference_steps == 0 || self.inference_steps > train_timesteps {
            return Err(InvalidConfig::new(
                "inference_steps",
                self.inference_steps,
                format!("must lie in 1..={train_timesteps} (train_timesteps)"),
            ));
        }
        Ok(())
    }
}

/// The inference side every method shares: the scheduler, the action normaliser and the
/// sampling noise's generator (derived from the policy's seed, restarted by [`Self::reset`], so
/// every episode of a seed samples the same noise).
pub struct ChunkSampler {
    pub scheduler: DdimScheduler,
    pub normalizer: Normalizer,
    pub shape: ChunkShape,
    seed: u64,
    rng: Rng,
}

impl ChunkSampler {
    pub fn new(
        scheduler: DdimScheduler,
        normalizer: Normalizer,
        shape: ChunkShape,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        if normalizer.dim() != shape.action_dim {
            return Err(PolicyError::Config(format!(
                "the normaliser has {} dimensions, the action {}",
                normalizer.dim(),
                shape.action_dim
            )));
        }
        Ok(Self {
            scheduler,
            normalizer,
            shape,
            seed,
            rng: Rng::derive(seed, "policy-sampling"),
        })
    }

    pub fn reset(&mut self) {
        self.rng = Rng::derive(self.seed, "policy-sampling");
    }

    /// The executed actions of one chunk sampled on `unet` under `cond` [1, global_cond_dim].
    pub fn act<B: Backend>(
        &mut self,
        unet: &ConditionalUnet1d<B>,
        cond: Tensor<B, 2>,
    ) -> Result<Vec<Vec<f32>>, PolicyError> {
        let s = self.shape;
        let x = sample_chunk(
            unet,
            &self.scheduler,
            s.inference_steps,
            cond,
            s.horizon,
            s.action_dim,
            &mut self.rng,
        );
        executed_actions(
            x,
            &self.normalizer,
            s.action_dim,
            s.n_obs_steps,
            s.n_action_steps,
        )
    }
}
