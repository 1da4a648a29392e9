//! The iDP3 policy: a point encoder (the pyramid of the paper, or one of its ablations, or DP3's
//! MLP) and a state MLP over two observation frames as the global condition of the shared U-Net,
//! trained with sample prediction and sampled with DDIM.
//!
//! - `config`: [`Idp3Config`] (`paper`, `cpu`, `dp3`) and [`EncoderKind`].
//! - `encoder`: the point encoders and the state MLP. `model`: [`Idp3Model`].
//! - `policy`: [`Idp3Policy`], the inference side, and its checkpoint files.
//! - `task`: training batches from episodes (iDP3 as it is; DP3 with normalised observations).

pub mod config;
pub mod encoder;
pub mod model;
pub mod policy;
pub mod task;

pub use config::{EncoderKind, Idp3Config, DP3_ENCODER_DIMS};
pub use model::Idp3Model;
pub use policy::{load_checkpoint, save_checkpoint, Idp3Policy};
pub use task::train;
