//! The fixed-rate control loop: read state, ask the controller, command through the safety layer,
//! wait for the next tick on the backend's clock. The same loop drives the simulator and the robot.

use super::{
    Clock, HalError, JointCommander, JointState, JointStateReader, RobotBackend, SafetyLayer,
};

/// Anything that turns the robot's state into joint targets once per tick: a scripted trajectory,
/// a teleoperator, a policy.
pub trait Controller {
    /// Called once before the first tick with the measured state.
    fn reset(&mut self, state: &JointState);
    /// Joint targets (the backend's layout) for tick `tick` at backend time `time`.
    fn act(
        &mut self,
        tick: u64,
        time: f64,
        state: &JointState,
    ) -> Result<Vec<f32>, ControllerError>;
}

/// Why a controller gave no targets this tick. The HAL knows no policy or teleoperation types,
/// so their errors travel boxed, with their cause chain intact.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// Something the controller needs before this tick was not given (a camera frame, the
    /// ground truth the scripted operator perceives, a task monitor).
    #[error("{0}")]
    Missing(&'static str),
    /// What the controller produced does not fit the robot (an empty chunk, another width).
    #[error("{0}")]
    Output(String),
    /// The controller's own machinery failed (the policy, the IK, the retargeting).
    #[error(transparent)]
    Failed(Box<dyn std::error::Error + Send + Sync>),
}

impl ControllerError {
    /// A failure of the controller's machinery, cause kept.
    pub fn failed(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Failed(Box::new(e))
    }
}

/// What happened in one tick, handed to the loop's observer (recorders, monitors).
#[derive(Clone, Debug)]
pub struct TickRecord<'a> {
    pub tick: u64,
    pub time: f64,
    pub state: &'a JointState,
    /// What the controller asked for.
    pub requested: &'a [f32],
    /// What the safety layer sent.
    pub sent: &'a [f32],
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoopSummary {
    pub ticks: u64,
    pub end_time: f64,
    pub safety_events: usize,
}

#[derive(Clone, Debug)]
pub struct ControlLoop {
    /// Control period (s); 1/15 s as in the paper.
    pub period: f64,
}

impl Default for ControlLoop {
    fn default() -> Self {
        Self { period: 1.0 / 15.0 }
    }
}

impl ControlLoop {
    pub fn new(period: f64) -> Self {
        Self { period }
    }

    /// Runs `ticks` ticks. `observe` sees every tick after its command was sent.
    pub fn run<B: RobotBackend>(
        &self,
        backend: &mut SafetyLayer<B>,
        controller: &mut dyn Controller,
        ticks: u64,
        mut observe: impl FnMut(&TickRecord<'_>),
    ) -> Result<LoopSummary, HalError> {
        let start = self.begin(backend, controller)?;
        for tick in 0..ticks {
            self.tick(backend, controller, start, tick, &mut observe)?;
        }
        Ok(LoopSummary {
            ticks,
            end_time: backend.now(),
            safety_events: backend.events().len(),
        })
    }

    /// Prepares a run: anchors the safety layer's step limiter to the measured state and resets the
    /// controller. Returns the start time to pass to [`Self::tick`].
    pub fn begin<B: RobotBackend>(
        &self,
        backend: &mut SafetyLayer<B>,
        controller: &mut dyn Controller,
    ) -> Result<f64, HalError> {
        let state = backend.read_joint_state()?;
        if backend.last_target().is_none() {
            backend.anchor_to(&state);
        }
        controller.reset(&state);
        Ok(backend.now())
    }

    /// One tick: read, act, command through the safety layer, observe, wait for the next tick.
    pub fn tick<B: RobotBackend>(
        &self,
        backend: &mut SafetyLayer<B>,
        controller: &mut dyn Controller,
        start: f64,
        tick: u64,
        observe: &mut impl FnMut(&TickRecord<'_>),
    ) -> Result<(), HalError> {
        let state = backend.read_joint_state()?;
        let time = backend.now();
        let requested = controller
            .act(tick, time, &state)
            .map_err(|source| HalError::Controller { tick, source })?;
        backend.command_positions(&requested)?;
        let sent = backend
            .last_target()
            .map(|s| s.to_vec())
            .unwrap_or_default();
        observe(&TickRecord {
            tick,
            time,
            state: &state,
            requested: &requested,
            sent: &sent,
        });
        backend.wait_until(start + (tick + 1) as f64 * self.period)
    }
}
