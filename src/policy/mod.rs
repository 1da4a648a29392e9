//! Policies: iDP3 and its baselines, laid out as lerobot lays out its policies.
//!
//! - `interface`: what evaluation and deployment drive ([`Policy`], [`Observation`],
//!   [`PolicyError`]); re-exported here.
//! - `factory`: the tagged [`PolicyConfig`] of every method, and training ([`train_policy`]) and
//!   loading ([`load_policy`]) any of them from a config or a run directory.
//! - `common`: what every method shares: the noise schedule and the one DDIM sampling loop
//!   (`scheduler`, `diffusion`), the conditional 1-D U-Net (`unet`, `conv`), normalisers,
//!   training windows, the observation history, the EMA, checkpoint files and the training loop
//!   (`trainer`).
//! - `idp3`: the point-cloud policy: its config (with the encoder ablations), point encoders,
//!   model, inference policy and training task. DP3 is the same network on another data path
//!   (world-frame clouds, normalised observations, the MLP encoder), so it is a config of this
//!   folder, not a folder of its own.
//! - `dp`: the image Diffusion Policy: config, ResNet18-GN, image augmentation, model, inference
//!   policy and training task.
//! - `device`: [`ComputeDevice`], the backend (`cpu`, or `cuda` / `wgpu` behind features) that
//!   training, evaluation and sweeps take.
//! - `flops`: the FLOPs of a forward pass and a training sample per method (what the benchmark's
//!   fraction of peak divides by). `offline`: the action error on held-out demonstrations.
//!
//! Imports run one way: `interface` and `common` know no method; the method folders use them;
//! `factory`, `flops` and `offline` sit on top.

pub mod common;
pub mod device;
pub mod dp;
pub mod factory;
pub mod flops;
pub mod idp3;
pub mod interface;
pub mod offline;

pub use common::normalizer::{Normalizer, ObsNormalizer};
pub use common::scheduler::{DdimScheduler, DdimVariant, Prediction};
pub use common::trainer::{TrainConfig, TrainSummary};
pub use device::ComputeDevice;
pub use factory::{
    load_policy, load_policy_on, load_policy_with, stored_config, train_policy, train_policy_on,
    train_policy_with, CpuBackend, Method, PolicyConfig, Profile,
};
pub use interface::{Observation, Policy, PolicyError};

pub use crate::data::{CloudFrame, PolicyInputs};
