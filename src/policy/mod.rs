//! Policies: iDP3 and the diffusion machinery its baselines share.
//!
//! - `scheduler`: the noise schedule, DDIM steps (the reference's and the textbook one), LR and EMA
//!   schedules. `normalizer`: per-dimension min-max. `sampler`: training windows with padding.
//!   These do not depend on the network backend.
//! - `conv`: the U-Net's 1-D convolutions as one GEMM each (burn's CPU path re-lays out the
//!   weights on every call).
//! - `network`: the pyramid point encoder, state MLP and conditional 1-D U-Net in burn, generic
//!   over the backend. `diffusion`: the iDP3 model, its typed config (`paper` and `cpu` profiles),
//!   loss and sampling. `ema`: the weight average that is evaluated and deployed.
//! - `runtime`: the `Policy` trait used by evaluation and deployment, `Idp3Policy`, checkpoints.
//! - `dp`, `resnet`: the image Diffusion Policy baseline (ResNet18 with GroupNorm, optional
//!   pretrained safetensors weights, frozen or fine-tuned).
//! - `flops`: the FLOPs of a forward pass and a training sample, counted layer by layer from a
//!   config (what the benchmark's fraction of peak divides by).
//! - `offline`: the action error on held-out demonstration frames (the reference's offline metric).
//! - `train`: the training loop all methods share. `registry`: the tagged `PolicyConfig` of every
//!   method, `train_policy` / `load_policy` and training data from demonstrations.

pub mod conv;
pub mod diffusion;
pub mod dp;
pub mod ema;
pub mod flops;
pub mod network;
pub mod normalizer;
pub mod offline;
pub mod registry;
pub mod resnet;
pub mod runtime;
pub mod sampler;
pub mod scheduler;
pub mod train;

pub use normalizer::Normalizer;
pub use registry::{
    episode_data_from_dataset, load_policy, train_policy, CloudFrame, Method, PolicyConfig,
    PolicyInputs, Profile,
};
pub use scheduler::{DdimScheduler, DdimVariant, Prediction};
