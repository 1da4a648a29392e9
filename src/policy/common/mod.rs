//! What every policy method shares, knowing none of them.
//!
//! - `scheduler`: the noise schedule, DDIM steps (the reference's and the textbook one), LR and
//!   EMA schedules. `diffusion`: the training noise, the loss and the one DDIM sampling loop on
//!   the U-Net, seeded initialisation, the executed part of a chunk.
//! - `unet`, `conv`: the conditional 1-D U-Net, its convolutions as one GEMM each (burn's CPU
//!   path re-lays out the weights on every call); `conv1d`, `conv_transpose1d`: those convolutions
//!   as one fused autodiff node each on the CPU backend. `norm`, `conv2d`, `bias_relu`, `max_pool`, `mish`:
//!   layer and group norm, DP's 2-D convolutions, the point encoder's bias, per-cloud shift and
//!   ReLU, its max over each cloud's points, and the U-Net's activation, as one fused autodiff
//!   node each on the CPU backend;
//!   `specialize`:
//!   how those kernels recognise the CPU backend inside generic code.
//! - `normalizer`: per-dimension min-max. `sampler`: training windows with padding. `history`:
//!   the observation history a policy conditions on. `ema`: the weight average that is evaluated
//!   and deployed.
//! - `checkpoint`: weights, configs and normalisers on disk, each written atomically.
//! - `trainer`: the training loop (AdamW, cosine warm-up, EMA, shards on every core, resume).

pub mod bias_relu;
pub mod checkpoint;
pub mod conv;
pub mod conv1d;
pub mod conv2d;
pub mod conv_transpose1d;
pub mod diffusion;
pub mod ema;
pub mod history;
pub mod max_pool;
pub mod mish;
pub mod norm;
pub mod normalizer;
pub mod sampler;
pub mod scheduler;
pub mod specialize;
pub mod trainer;
pub mod unet;
