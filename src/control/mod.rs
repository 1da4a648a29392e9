//! Controllers that run through the HAL control loop. Scripted ones live here; the teleoperator and
//! the policies arrive with their own modules.

pub mod reaching;

pub use reaching::ReachingTrajectory;
