//! Policies: iDP3 and the diffusion machinery its baselines share.
//!
//! - `scheduler`: the noise schedule, DDIM steps (the reference's and the textbook one), LR and EMA
//!   schedules. `normalizer`: per-dimension min-max. `sampler`: training windows with padding.
//!   These do not depend on the network backend.
//! - `network`: the pyramid point encoder, state MLP and conditional 1-D U-Net in burn, generic
//!   over the backend. `diffusion`: the iDP3 model, its typed config (`paper` and `cpu` profiles),
//!   loss and sampling. `ema`: the weight average that is evaluated and deployed.
//! - `runtime`: the `Policy` trait used by evaluation and deployment, `Idp3Policy`, checkpoints.

pub mod diffusion;
pub mod ema;
pub mod network;
pub mod normalizer;
pub mod runtime;
pub mod sampler;
pub mod scheduler;
pub mod train;

pub use normalizer::Normalizer;
pub use scheduler::{DdimScheduler, DdimVariant, Prediction};
