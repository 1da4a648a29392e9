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
//! - [`GroundTruth`]: the simulator's ground truth (sim only), for task monitors and the scripted
//!   operator: the one way past the HAL.
//!
//! - [`MotorPower`]: enable, hold position, disable; every backend has it, so every stop path
//!   (watchdog, Ctrl-C, a lost link) ends the same way: hold, then disable.
//!
//! Decorators wrap a backend and are backends themselves: [`safety::SafetyLayer`] limits every
//! command, [`watchdog::Watchdog`] stops on stale inputs, [`decorators::Recording`] logs what
//! reaches the backend and [`decorators::DryRun`] prints commands instead of sending them.
//!
//! Backends: [`SimBackend`] here, and one folder per device: [`gr1`] (the Fourier robot server
//! over a [`gr1::Gr1Transport`], zenoh behind the `gr1` feature, its [`gr1::msgpack`] and
//! [`gr1::protocol`] codecs, the Inspire hands over UDP in [`gr1::inspire`]) and [`realsense`]
//! (the L515 frame stream from a helper process). [`decorators::WithCamera`] joins a body and a
//! streamed camera into one backend. The protocol codecs are always compiled so CI tests them
//! byte for byte.

pub mod control_loop;
pub mod decorators;
pub mod gr1;
pub mod realsense;
pub mod safety;
pub mod sim_backend;
pub mod watchdog;

use crate::robot::JointLayout;

pub use control_loop::{ControlLoop, Controller, ControllerError, LoopSummary, TickRecord};
pub use safety::{tally_by_channel, ChannelSafety, SafetyConfig, SafetyEvent, SafetyLayer};
pub use sim_backend::SimBackend;
pub use watchdog::{Watchdog, WatchdogConfig};

/// Errors a backend or the loop reports.
#[derive(Debug, thiserror::Error)]
pub enum HalError {
    #[error("backend '{backend}': {message}")]
    Backend { backend: String, message: String },
    #[error("command rejected: channel '{channel}' is {value}, not a finite number")]
    NonFiniteTarget { channel: String, value: f32 },
    #[error("command has {got} values; the backend's layout has {expected}")]
    WidthMismatch { expected: usize, got: usize },
    #[error("controller failed at tick {tick}: {source}")]
    Controller {
        tick: u64,
        #[source]
        source: ControllerError,
    },
    #[error("backend '{backend}': connection lost: {message}")]
    Disconnected { backend: String, message: String },
    #[error("backend '{backend}': the motors are disabled")]
    MotorsDisabled { backend: String },
    #[error("safety stop: {reason}; the motors were held, then disabled")]
    SafetyStop { reason: String },
    #[error(
        "{what} is not in this build: rebuild with `cargo build --release --features {feature}`"
    )]
    FeatureMissing {
        feature: &'static str,
        what: &'static str,
    },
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
    /// The next frame of each of `cameras`, taken at the same instant (a simulator renders them
    /// from one snapshot of the scene).
    fn capture_set(
        &mut self,
        cameras: &[&str],
    ) -> Result<Vec<crate::sensor::DepthFrame>, HalError> {
        cameras.iter().map(|c| self.capture(c)).collect()
    }
}

/// The simulator's ground truth (object poses, contacts, the task scene), the one way past the
/// HAL: task monitors and the scripted operator read it; policies never do. Real backends have
/// none (the default), so a rollout that needs it refuses to run on them.
pub trait GroundTruth {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        None
    }
    /// Mutable for the monitors' between-round resets (respawning the cup).
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        None
    }
}

/// What a backend can report about its own devices beyond the joint state (the GR1: its hands'
/// health registers and link counters); nothing by default. Decorators pass it through.
pub trait Diagnostics {
    /// Device health as last read; deployment records it whenever it changes.
    fn health(&self) -> Option<serde_json::Value> {
        None
    }
    /// Counters of the backend's links over the run, for the deployment report.
    fn link_stats(&self) -> Option<serde_json::Value> {
        None
    }
}

/// A complete robot backend.
pub trait RobotBackend: JointStateReader + JointCommander + Clock {
    fn name(&self) -> &str;
    fn layout(&self) -> &JointLayout;
}

/// Whether the motors are driven.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PowerState {
    Enabled,
    /// Commanded to stay where they are; new targets are not followed.
    Holding,
    Disabled,
}

/// Motor power: the capability every stop path needs.
pub trait MotorPower {
    /// Powers the motors on at their measured position (nothing moves).
    fn enable(&mut self) -> Result<(), HalError>;
    /// Keeps the current position.
    fn hold(&mut self) -> Result<(), HalError>;
    /// Turns the motors off (robot: `control/enable OFF`). Further commands fail.
    fn disable(&mut self) -> Result<(), HalError>;
    fn power(&self) -> PowerState;
}

/// The wall clock from construction, for real hardware: waiting sleeps.
#[derive(Clone, Debug)]
pub struct WallClock {
    start: std::time::Instant,
}

impl Default for WallClock {
    fn default() -> Self {
        Self {
            start: std::time::Instant::now(),
        }
    }
}

impl Clock for WallClock {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        let dt = t - self.now();
        if dt > 0.0 {
            std::thread::sleep(std::time::Duration::from_secs_f64(dt));
        }
        Ok(())
    }
}

/// A clock that jumps to whatever time is awaited: deterministic tests of wall-clock backends.
#[derive(Clone, Debug, Default)]
pub struct ManualClock {
    pub t: f64,
}

impl Clock for ManualClock {
    fn now(&self) -> f64 {
        self.t
    }

    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.t = self.t.max(t);
        Ok(())
    }
}
