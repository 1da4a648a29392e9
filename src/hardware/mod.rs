//! The hardware-abstraction layer (HAL): small capability traits that every backend implements, so
//! one control loop, one safety layer and one controller drive the simulator or the real GR1.
//!
//! - [`JointStateReader`]: measured joint positions and velocities (the 32-channel iDP3 layout).
//! - [`JointCommander`]: joint position targets in the same layout.
//! - [`Clock`]: the backend's time; the simulator advances physics when asked to wait, a real robot
//!   waits for the wall clock.
//! - [`RobotBackend`]: the three together, plus the layout the backend speaks.
//!
//! - [`DepthCamera`]: named depth cameras (the L515 on the head, a third-person one), each frame
//!   in the same form whether rendered or read from a device.
//!
//! Decorators wrap a backend and are backends themselves: [`safety::SafetyLayer`] limits every
//! command.
//!
//! Protocol codecs ([`msgpack`], [`gr1_protocol`], [`inspire`]) are always compiled so CI tests
//! them byte for byte.

pub mod control_loop;
pub mod gr1_protocol;
pub mod inspire;
pub mod msgpack;
pub mod safety;
pub mod sim_backend;

use crate::robot::JointLayout;

pub use control_loop::{ControlLoop, Controller, LoopSummary, TickRecord};
pub use safety::{SafetyConfig, SafetyEvent, SafetyLayer};
pub use sim_backend::SimBackend;

/// Errors a backend or the loop reports.
#[derive(Debug, thiserror::Error)]
pub enum HalError {
    #[error("backend '{backend}': {message}")]
    Backend { backend: String, message: String },
    #[error("command rejected: channel '{channel}' is {value}, not a finite number")]
    NonFiniteTarget { channel: String, value: f32 },
    #[error("command has {got} values; the backend's layout has {expected}")]
    WidthMismatch { expected: usize, got: usize },
    #[error("controller failed at tick {tick}: {message}")]
    Controller { tick: u64, message: String },
    #[error("backend '{backend}' has no camera '{camera}' (it has: {available})")]
    NoSuchCamera {
        backend: String,
        camera: String,
        available: String,
    },
}

/// One measurement of the robot's joints.
#[derive(Clone, Debug, PartialEq)]
pub struct JointState {
    /// Positions in the backend's layout (radians; hand channels as opening in [0, 1]).
    pub positions: Vec<f32>,
    /// Velocities in channel units per second.
    pub velocities: Vec<f32>,
    /// Backend time of the measurement (s).
    pub stamp: f64,
}

pub trait JointStateReader {
    fn read_joint_state(&mut self) -> Result<JointState, HalError>;
}

pub trait JointCommander {
    /// Sends position targets, one per channel of the backend's layout.
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError>;
}

pub trait Clock {
    /// Backend time (s) since the backend started.
    fn now(&self) -> f64;
    /// Returns once the backend time has reached `t`.
    fn wait_until(&mut self, t: f64) -> Result<(), HalError>;
}

/// Depth cameras of a backend, by name.
pub trait DepthCamera {
    fn camera_names(&self) -> Vec<String>;
    /// The next frame of `camera`.
    fn capture(&mut self, camera: &str) -> Result<crate::sensor::DepthFrame, HalError>;
}

/// A complete robot backend.
pub trait RobotBackend: JointStateReader + JointCommander + Clock {
    fn name(&self) -> &str;
    fn layout(&self) -> &JointLayout;
}
