//! Controllers that run through the HAL control loop: scripted ones (`reaching`), the scripted
//! teleoperator with retargeting (`operator`), a learned policy (`policy`, shared by evaluation
//! and deployment), and the controls of every table: open-loop `replay` of a recording and the
//! `blind` decorator (camera frozen at the first frame it is shown). [`Agent`] is what the
//! rollout engine asks of a controller besides joint targets: what it needs to see before each
//! tick.

pub mod blind;
pub mod operator;
pub mod policy;
pub mod reaching;
pub mod replay;

pub use blind::Blind;
pub use operator::OperatorController;
pub use policy::{PolicyController, Uncommanded};
pub use reaching::ReachingTrajectory;
pub use replay::{ReplayController, ReplayError};

use crate::hardware::{Controller, ControllerError};
use crate::policy::PolicyInputs;
use crate::record::RgbImage;
use crate::sim::task::Task;
use crate::sim::Simulator;

/// A controller as the rollout engine runs it: before each tick it may ask for a camera
/// observation (a policy, on the ticks its next chunk conditions on) or read the simulator's
/// ground truth (the scripted operator). Any agent runs in demonstrations, evaluation and
/// deployment alike; one that reads ground truth is refused on a real backend.
pub trait Agent: Controller {
    /// The observation needed before this tick's `act`, in the form the agent reads it; `None`
    /// when it needs none this tick.
    fn wants(&self) -> Option<PolicyInputs> {
        None
    }

    /// This tick's observation (points in the frame `wants` named), on the ticks it asked.
    fn see(&mut self, _points: Vec<[f32; 3]>, _image: Option<RgbImage>) {}

    /// Whether [`Agent::perceive`] must be called before every tick.
    fn wants_ground_truth(&self) -> bool {
        false
    }

    /// The simulator's ground truth (and the task monitor, when there is one) before this tick.
    fn perceive(
        &mut self,
        _sim: &Simulator,
        _task: Option<&dyn Task>,
    ) -> Result<(), ControllerError> {
        Ok(())
    }
}

impl Agent for ReachingTrajectory {}
