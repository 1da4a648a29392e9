//! Policies: the diffusion machinery shared by iDP3 and its baselines. This part is independent
//! of the network backend: the noise schedule and DDIM steps (`scheduler`), the action normaliser
//! (`normalizer`), and the sequence sampler (`sampler`).

pub mod diffusion;
pub mod network;
pub mod normalizer;
pub mod sampler;
pub mod scheduler;

pub use normalizer::Normalizer;
pub use scheduler::{DdimScheduler, DdimVariant, Prediction};
