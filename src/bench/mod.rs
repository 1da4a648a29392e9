//! Benchmarks that print JSON: the simulator against MuJoCo on the same model and trajectory.
//! (Speed is measured here, never asserted in tests.)

pub mod render;
pub mod sim;
