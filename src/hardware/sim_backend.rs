//! The simulator as a HAL backend. Commands start a first-order hold over one control period;
//! waiting on the clock advances physics.

use super::{Clock, HalError, JointCommander, JointState, JointStateReader, RobotBackend};
use crate::robot::JointLayout;
use crate::sim::Simulator;

pub struct SimBackend {
    pub sim: Simulator,
    /// Duration over which a new target is ramped in (the control period).
    hold: f64,
}

impl SimBackend {
    pub fn new(sim: Simulator) -> Self {
        let hold = sim.config().control_period;
        Self { sim, hold }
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
        self.sim.command(targets, self.hold).map_err(Self::err)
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

impl RobotBackend for SimBackend {
    fn name(&self) -> &str {
        "sim"
    }

    fn layout(&self) -> &JointLayout {
        self.sim.layout()
    }
}
