//! Small backend decorators: [`Recording`] logs everything that reaches the backend it wraps (the
//! tests assert on it; a deployment can keep it as an audit trail), [`DryRun`] reads from the
//! backend but prints the commands it would send instead of sending them, and [`WithCamera`] adds
//! a streamed camera to a body backend (the GR1 and its head L515 are separate devices).

use std::io::Write;
use std::sync::{Arc, Mutex};

use super::{
    Clock, DepthCamera, HalError, JointCommander, JointState, JointStateReader, MotorPower,
    PowerState, RobotBackend,
};
use crate::robot::JointLayout;
use crate::sensor::DepthFrame;

/// One thing that reached the wrapped backend.
#[derive(Clone, Debug, PartialEq)]
pub enum Sent {
    Positions { time: f64, targets: Vec<f32> },
    Enable { time: f64 },
    Hold { time: f64 },
    Disable { time: f64 },
}

/// A shared log, readable while the decorator is buried under other layers.
pub type SentLog = Arc<Mutex<Vec<Sent>>>;

pub struct Recording<B> {
    inner: B,
    log: SentLog,
}

impl<B: RobotBackend> Recording<B> {
    pub fn new(inner: B) -> Self {
        Self {
            inner,
            log: Arc::default(),
        }
    }

    /// The log handle (clone it before moving the decorator into the safety layers).
    pub fn log(&self) -> SentLog {
        self.log.clone()
    }

    pub fn inner(&self) -> &B {
        &self.inner
    }

    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    fn push(&self, s: Sent) {
        if let Ok(mut log) = self.log.lock() {
            log.push(s);
        }
    }
}

impl<B: RobotBackend> JointStateReader for Recording<B> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.inner.read_joint_state()
    }
}

impl<B: RobotBackend> JointCommander for Recording<B> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        self.push(Sent::Positions {
            time: self.inner.now(),
            targets: targets.to_vec(),
        });
        self.inner.command_positions(targets)
    }
}

impl<B: RobotBackend> Clock for Recording<B> {
    fn now(&self) -> f64 {
        self.inner.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)
    }
}

impl<B: RobotBackend> RobotBackend for Recording<B> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn layout(&self) -> &JointLayout {
        self.inner.layout()
    }
}

impl<B: RobotBackend + DepthCamera> DepthCamera for Recording<B> {
    fn camera_names(&self) -> Vec<String> {
        self.inner.camera_names()
    }
    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        self.inner.capture(camera)
    }
    fn capture_set(&mut self, cameras: &[&str]) -> Result<Vec<DepthFrame>, HalError> {
        self.inner.capture_set(cameras)
    }
}

impl<B: RobotBackend + MotorPower> MotorPower for Recording<B> {
    fn enable(&mut self) -> Result<(), HalError> {
        self.push(Sent::Enable {
            time: self.inner.now(),
        });
        self.inner.enable()
    }
    fn hold(&mut self) -> Result<(), HalError> {
        self.push(Sent::Hold {
            time: self.inner.now(),
        });
        self.inner.hold()
    }
    fn disable(&mut self) -> Result<(), HalError> {
        self.push(Sent::Disable {
            time: self.inner.now(),
        });
        self.inner.disable()
    }
    fn power(&self) -> PowerState {
        self.inner.power()
    }
}

/// Reads state, frames and time from the backend; prints commands and power changes to `out`
/// (one line each) and never sends them. The motors are reported as enabled so the run proceeds
/// exactly as it would, minus the effect on the robot.
pub struct DryRun<B> {
    inner: B,
    out: Box<dyn Write + Send>,
    names: Vec<&'static str>,
    power: PowerState,
    /// Commands printed so far.
    pub printed: u64,
}

impl<B: RobotBackend> DryRun<B> {
    pub fn new(inner: B, out: Box<dyn Write + Send>) -> Self {
        let names = inner.layout().names();
        Self {
            inner,
            out,
            names,
            power: PowerState::Disabled,
            printed: 0,
        }
    }

    pub fn inner(&self) -> &B {
        &self.inner
    }

    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    fn line(&mut self, text: String) -> Result<(), HalError> {
        self.printed += 1;
        writeln!(self.out, "{text}").map_err(|e| HalError::Backend {
            backend: format!("dry-run({})", self.inner.name()),
            message: format!("cannot print: {e}"),
        })
    }
}

impl<B: RobotBackend> JointStateReader for DryRun<B> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.inner.read_joint_state()
    }
}

impl<B: RobotBackend> JointCommander for DryRun<B> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        let values: Vec<String> = self
            .names
            .iter()
            .zip(targets)
            .map(|(n, v)| format!("{n}={v:.4}"))
            .collect();
        let t = self.inner.now();
        self.line(format!(
            "dry-run t={t:.3} would command {}",
            values.join(" ")
        ))
    }
}

impl<B: RobotBackend> Clock for DryRun<B> {
    fn now(&self) -> f64 {
        self.inner.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)
    }
}

impl<B: RobotBackend> RobotBackend for DryRun<B> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn layout(&self) -> &JointLayout {
        self.inner.layout()
    }
}

impl<B: RobotBackend + DepthCamera> DepthCamera for DryRun<B> {
    fn camera_names(&self) -> Vec<String> {
        self.inner.camera_names()
    }
    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        self.inner.capture(camera)
    }
    fn capture_set(&mut self, cameras: &[&str]) -> Result<Vec<DepthFrame>, HalError> {
        self.inner.capture_set(cameras)
    }
}

impl<B: RobotBackend> MotorPower for DryRun<B> {
    fn enable(&mut self) -> Result<(), HalError> {
        self.power = PowerState::Enabled;
        self.line("dry-run would enable the motors".into())
    }
    fn hold(&mut self) -> Result<(), HalError> {
        self.power = PowerState::Holding;
        self.line("dry-run would hold position".into())
    }
    fn disable(&mut self) -> Result<(), HalError> {
        self.power = PowerState::Disabled;
        self.line("dry-run would disable the motors".into())
    }
    fn power(&self) -> PowerState {
        self.power
    }
}

impl<B: super::GroundTruth> super::GroundTruth for Recording<B> {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        self.inner.ground_truth()
    }
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        self.inner.ground_truth_mut()
    }
}

impl<B: super::Diagnostics> super::Diagnostics for Recording<B> {
    fn health(&self) -> Option<serde_json::Value> {
        self.inner.health()
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        self.inner.link_stats()
    }
}

impl<B: super::GroundTruth> super::GroundTruth for DryRun<B> {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        self.inner.ground_truth()
    }
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        self.inner.ground_truth_mut()
    }
}

impl<B: super::Diagnostics> super::Diagnostics for DryRun<B> {
    fn health(&self) -> Option<serde_json::Value> {
        self.inner.health()
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        self.inner.link_stats()
    }
}

/// A camera that streams on its own: its latest frame whenever asked. The RealSense helper
/// process is one ([`super::realsense::StreamCamera`]).
pub trait StreamingCamera {
    fn name(&self) -> &str;
    /// The latest frame, stamped on the caller's clock: `now` is that clock's time, and the
    /// frame's stamp is `now` less the frame's age.
    fn latest_frame(&mut self, now: f64) -> Result<DepthFrame, String>;
}

/// A body backend plus a streamed camera: one backend for the control loop. Frames are stamped
/// on the body's clock by their arrival time.
pub struct WithCamera<B, C> {
    pub inner: B,
    pub camera: C,
}

impl<B: RobotBackend, C> JointStateReader for WithCamera<B, C> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.inner.read_joint_state()
    }
}

impl<B: RobotBackend, C> JointCommander for WithCamera<B, C> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        self.inner.command_positions(targets)
    }
}

impl<B: RobotBackend, C> Clock for WithCamera<B, C> {
    fn now(&self) -> f64 {
        self.inner.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)
    }
}

impl<B: RobotBackend, C> RobotBackend for WithCamera<B, C> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn layout(&self) -> &JointLayout {
        self.inner.layout()
    }
}

impl<B: RobotBackend + MotorPower, C> MotorPower for WithCamera<B, C> {
    fn enable(&mut self) -> Result<(), HalError> {
        self.inner.enable()
    }
    fn hold(&mut self) -> Result<(), HalError> {
        self.inner.hold()
    }
    fn disable(&mut self) -> Result<(), HalError> {
        self.inner.disable()
    }
    fn power(&self) -> PowerState {
        self.inner.power()
    }
}

impl<B: RobotBackend, C: StreamingCamera> DepthCamera for WithCamera<B, C> {
    fn camera_names(&self) -> Vec<String> {
        vec![self.camera.name().to_string()]
    }

    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        if camera != self.camera.name() {
            return Err(HalError::NoSuchCamera {
                backend: self.inner.name().into(),
                camera: camera.into(),
                available: self.camera.name().to_string(),
            });
        }
        let now = self.inner.now();
        self.camera
            .latest_frame(now)
            .map_err(|e| HalError::Backend {
                backend: self.inner.name().into(),
                message: format!("camera '{camera}': {e}"),
            })
    }
}

impl<B: super::GroundTruth, C> super::GroundTruth for WithCamera<B, C> {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        self.inner.ground_truth()
    }
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        self.inner.ground_truth_mut()
    }
}

impl<B: super::Diagnostics, C> super::Diagnostics for WithCamera<B, C> {
    fn health(&self) -> Option<serde_json::Value> {
        self.inner.health()
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        self.inner.link_stats()
    }
}
