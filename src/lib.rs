//! idp3: a simulation-first research harness for generalizable humanoid manipulation with 3D
//! diffusion policies (iDP3). See ARCHITECTURE.md for the module map and data flow.

// `!(x > 0.0)` is how validation rejects NaN together with out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod bench;
pub mod control;
pub mod data;
pub mod demos;
pub mod deploy;
pub mod eval;
pub mod experiment;
pub mod hardware;
pub mod live;
pub mod policy;
pub mod record;
pub mod robot;
pub mod rollout;
pub mod run_dir;
pub mod scene;
pub mod sensor;
pub mod sim;
pub mod teleop;
pub mod util;
