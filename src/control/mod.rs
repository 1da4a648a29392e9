//! Controllers that run through the HAL control loop: scripted ones (`reaching`) and a learned
//! policy (`policy`, shared by evaluation and deployment). The teleoperator lives in `teleop`.

pub mod policy;
pub mod reaching;

pub use policy::{PolicyController, Uncommanded};
pub use reaching::ReachingTrajectory;
