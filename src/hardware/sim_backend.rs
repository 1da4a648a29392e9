//! The simulator as a HAL backend. Commands start a first-order hold over one control period;
//! waiting on the clock advances physics.
//!
//! Motor power: the simulated servos have no torque-off mode, so [`MotorPower::disable`] freezes
//! the servo reference at the measured pose and refuses further commands
//! ([`HalError::MotorsDisabled`]), the observable part of a disabled robot that tests rely on.

use super::{
    Clock, DepthCamera, GroundTruth, HalError, JointCommander, JointState, JointStateReader,
    MotorPower, PowerState, RobotBackend,
};
use crate::robot::JointLayout;
use crate::sensor::{DepthFrame, SceneGeometry, SimCamera};
use crate::sim::Simulator;

pub struct SimBackend {
    pub sim: Simulator,
    /// Duration over which a new target is ramped in (the control period).
    hold: f64,
    cameras: Vec<SimCamera>,
    power: PowerState,
}

impl SimBackend {
    pub fn new(sim: Simulator) -> Self {
        let hold = sim.config().control_period;
        Self {
            sim,
            hold,
            cameras: Vec::new(),
            power: PowerState::Enabled,
        }
    }

    /// Adds a simulated L515 (egocentric or third-person) readable through [`DepthCamera`].
    /// The simulator it drives.
    pub fn sim(&self) -> &Simulator {
        &self.sim
    }

    pub fn with_camera(mut self, camera: SimCamera) -> Self {
        self.cameras.push(camera);
        self
    }

    fn err(e: impl std::fmt::Display) -> HalError {
        HalError::Backend {
            backend: "sim".into(),
            message: e.to_string(),
        }
    }
}

impl JointStateReader for SimBackend {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        Ok(JointState {
            positions: self.sim.channel_positions(),
            velocities: self.sim.channel_velocities(),
            stamp: self.sim.time(),
        })
    }
}

impl JointCommander for SimBackend {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        if self.power == PowerState::Disabled {
            return Err(HalError::MotorsDisabled {
                backend: "sim".into(),
            });
        }
        self.sim.command(targets, self.hold).map_err(Self::err)?;
        self.power = PowerState::Enabled;
        Ok(())
    }
}

impl Clock for SimBackend {
    fn now(&self) -> f64 {
        self.sim.time()
    }

    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        let dt = self.sim.dt();
        while self.sim.time() + 0.5 * dt < t {
            self.sim.step().map_err(Self::err)?;
        }
        self.sim.sample_contacts();
        Ok(())
    }
}

impl DepthCamera for SimBackend {
    fn camera_names(&self) -> Vec<String> {
        self.cameras.iter().map(|c| c.name.clone()).collect()
    }

    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        let mut frames = self.capture_set(&[camera])?;
        Ok(frames.remove(0))
    }

    /// One snapshot of the scene geometry for all the cameras.
    fn capture_set(&mut self, cameras: &[&str]) -> Result<Vec<DepthFrame>, HalError> {
        let sim = &self.sim;
        let geo = SceneGeometry::from_sim(sim);
        let mut frames = Vec::with_capacity(cameras.len());
        for name in cameras {
            let i = self
                .cameras
                .iter()
                .position(|c| c.name == *name)
                .ok_or_else(|| HalError::NoSuchCamera {
                    backend: "sim".into(),
                    camera: name.to_string(),
                    available: self.camera_names().join(", "),
                })?;
            let cam = &mut self.cameras[i];
            let pose = cam.pose(sim);
            frames.push(DepthFrame {
                stamp: sim.time(),
                ..cam.capture_geometry(&geo, pose)
            });
        }
        Ok(frames)
    }
}

impl GroundTruth for SimBackend {
    fn ground_truth(&self) -> Option<&Simulator> {
        Some(&self.sim)
    }
    fn ground_truth_mut(&mut self) -> Option<&mut Simulator> {
        Some(&mut self.sim)
    }
}

/// The simulator has no devices of its own to report on.
impl super::Diagnostics for SimBackend {}

impl RobotBackend for SimBackend {
    fn name(&self) -> &str {
        "sim"
    }

    fn layout(&self) -> &JointLayout {
        self.sim.layout()
    }
}

impl MotorPower for SimBackend {
    fn enable(&mut self) -> Result<(), HalError> {
        if self.power == PowerState::Disabled {
            self.hold_measured()?;
        }
        self.power = PowerState::Enabled;
        Ok(())
    }

    fn hold(&mut self) -> Result<(), HalError> {
        self.hold_measured()?;
        self.power = PowerState::Holding;
        Ok(())
    }

    fn disable(&mut self) -> Result<(), HalError> {
        self.hold_measured()?;
        self.power = PowerState::Disabled;
        Ok(())
    }

    fn power(&self) -> PowerState {
        self.power
    }
}

impl SimBackend {
    /// Servo reference to the measured pose, at once.
    fn hold_measured(&mut self) -> Result<(), HalError> {
        let q = self.sim.channel_positions();
        self.sim.command(&q, 0.0).map_err(Self::err)
    }
}
