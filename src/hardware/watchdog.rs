//! The watchdog: a decorator that stops the robot when its inputs go stale. It sits between the
//! safety layer and the backend (`SafetyLayer<Watchdog<B>>`), so every command it sees is already
//! limited.
//!
//! It trips when the joint state is older than [`WatchdogConfig::state_max_age`], when a camera
//! frame is older than [`WatchdogConfig::frame_max_age`] on arrival, or when the backend clock did
//! not reach the time the loop waited for (a frozen clock makes every age look fresh, so it is a
//! fault of its own), or when the joint state is frozen: bit-identical positions in
//! [`WatchdogConfig::frozen_state_reads`] reads in a row while the commands moved by more than
//! [`WatchdogConfig::frozen_command_change`]. The state's stamp is the time it was received, so a
//! server that keeps publishing stale values looks fresh; real encoders are never bit-identical
//! from one read to the next while the arm is commanded to move. It also trips on a tracking
//! error, as a ros2_control trajectory controller's path tolerance does: a waist, head or arm
//! joint more than [`WatchdogConfig::tracking_tolerance`] from the last target sent, in
//! [`WatchdogConfig::tracking_reads`] reads in a row (an arm blocked by an obstacle or a person,
//! a servo that stopped following). A trip is final for the run: the
//! watchdog holds position with the motors on, replacing every command with the last target it
//! let through (already within the limits, so holding never commands anything new). After
//! [`WatchdogConfig::hold_ticks`] control ticks of holding the run ends (the next command fails
//! with [`HalError::SafetyStop`]) and the trip escalates as [`WatchdogConfig::escalation`] says:
//! by default not at all, the motors stay on holding the last target and the disable is left to
//! the operator's emergency stop (what Fourier's own teleoperation does: cutting torque drops the
//! arms onto whatever is below them); `disable` cuts torque then. Ticks, not seconds, time the
//! hold so that it also ends under a frozen clock.
//!
//! [`safe_stop`] is the hold for Ctrl-C and a lost connection outside the watchdog.

use crate::util::InvalidConfig;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::{
    Clock, DepthCamera, HalError, JointCommander, JointState, JointStateReader, MotorPower,
    PowerState, RobotBackend,
};
use crate::robot::{ChannelUnit, JointLayout};
use crate::sensor::DepthFrame;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WatchdogConfig {
    /// Oldest joint state (s, backend clock) a command may be based on.
    pub state_max_age: f64,
    /// Oldest camera frame (s) the policy may see.
    pub frame_max_age: f64,
    /// Control ticks of holding position after a trip before the run ends (and escalates).
    pub hold_ticks: u32,
    /// What a trip escalates to once the hold is over.
    pub escalation: Escalation,
    /// Slack (s) when checking that the clock reached the awaited time.
    pub clock_tolerance: f64,
    /// Reads in a row with bit-identical joint positions after which the state counts as frozen
    /// (if the commands moved meanwhile); 0 turns the check off. Six reads are 0.4 s at 15 Hz.
    pub frozen_state_reads: u32,
    /// Largest change (rad, any channel) of the commanded targets since the positions froze that
    /// still counts as standing still.
    pub frozen_command_change: f32,
    /// Largest distance (rad) of a waist, head or arm joint from the last target sent that may
    /// persist; 0 turns the check off. Commands move at most half the URDF speed per tick (about
    /// 0.2 rad at the shoulder at 15 Hz), and the servo follows within a few ticks.
    pub tracking_tolerance: f32,
    /// Reads in a row beyond the tolerance after which the watchdog holds (ten are 0.67 s at
    /// 15 Hz).
    pub tracking_reads: u32,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            // Three control periods at 15 Hz; the server publishes state at 400 Hz.
            state_max_age: 0.2,
            // The L515 streams at 30 Hz; iDP3's camera loop delivers 12-20 Hz.
            frame_max_age: 0.5,
            hold_ticks: 8,
            escalation: Escalation::Hold,
            clock_tolerance: 1e-6,
            frozen_state_reads: 6,
            frozen_command_change: 0.01,
            tracking_tolerance: 0.5,
            tracking_reads: 10,
        }
    }
}

impl WatchdogConfig {
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        for (name, v) in [
            ("state_max_age", self.state_max_age),
            ("frame_max_age", self.frame_max_age),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(InvalidConfig::new(
                    name,
                    v,
                    "must be a positive number of seconds",
                ));
            }
        }
        if !(self.tracking_tolerance >= 0.0 && self.tracking_tolerance.is_finite()) {
            return Err(InvalidConfig::new(
                "tracking_tolerance",
                self.tracking_tolerance,
                "must be >= 0 rad (0 turns the check off)",
            ));
        }
        if self.tracking_tolerance > 0.0 && self.tracking_reads == 0 {
            return Err(InvalidConfig::new(
                "tracking_reads",
                0,
                "must be at least 1 while tracking_tolerance is on",
            ));
        }
        if !(self.frozen_command_change >= 0.0 && self.frozen_command_change.is_finite()) {
            return Err(InvalidConfig::new(
                "frozen_command_change",
                self.frozen_command_change,
                "must be >= 0 rad",
            ));
        }
        if !(self.clock_tolerance >= 0.0) {
            return Err(InvalidConfig::new(
                "clock_tolerance",
                self.clock_tolerance,
                "must be >= 0",
            ));
        }
        Ok(())
    }
}

/// What a trip leads to once its hold is over.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Escalation {
    /// Keep holding with the motors on; the run ends and the disable is the operator's
    /// (emergency stop). The server keeps servoing the last target.
    #[default]
    Hold,
    /// Disable the motors (torque off): only for a robot that rests safely without torque.
    Disable,
}

/// Why the watchdog (or a clean stop) stopped the robot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum TripReason {
    StaleState {
        age: f64,
        limit: f64,
    },
    StaleFrame {
        camera: String,
        age: f64,
        limit: f64,
    },
    ClockStalled {
        now: f64,
        awaited: f64,
    },
    /// The same joint positions, to the bit, `reads` times in a row while the commands moved by
    /// `commanded` (rad, the largest channel).
    FrozenState {
        reads: u32,
        commanded: f32,
    },
    /// `channel` stood `error` rad from its target in `reads` reads in a row.
    TrackingError {
        channel: String,
        error: f32,
        reads: u32,
    },
    ConnectionLost {
        message: String,
    },
    Interrupted,
    Error {
        message: String,
    },
}

impl std::fmt::Display for TripReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TripReason::StaleState { age, limit } => {
                write!(f, "joint state {age:.3} s old (limit {limit} s)")
            }
            TripReason::StaleFrame { camera, age, limit } => {
                write!(
                    f,
                    "camera '{camera}' frame {age:.3} s old (limit {limit} s)"
                )
            }
            TripReason::ClockStalled { now, awaited } => write!(
                f,
                "the backend clock stands at {now:.3} s after waiting for {awaited:.3} s"
            ),
            TripReason::FrozenState { reads, commanded } => write!(
                f,
                "frozen joint state: the same positions in {reads} reads while the commands moved by {commanded:.3} rad"
            ),
            TripReason::TrackingError {
                channel,
                error,
                reads,
            } => write!(
                f,
                "tracking error: {channel} {error:.3} rad from its target in {reads} reads"
            ),
            TripReason::ConnectionLost { message } => write!(f, "connection lost: {message}"),
            TripReason::Interrupted => write!(f, "interrupted (Ctrl-C)"),
            TripReason::Error { message } => write!(f, "error: {message}"),
        }
    }
}

/// What the watchdog did, for the event log and the recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum WatchdogEvent {
    /// The trip: from here every command is the held target.
    Hold { time: f64, reason: TripReason },
    /// The hold is over and the run ends with the motors on, holding (escalation `hold`).
    Held { time: f64, reason: TripReason },
    /// The motors were disabled (escalation `disable`, or an explicit disable).
    Disable { time: f64, reason: TripReason },
}

#[derive(Clone, Debug, PartialEq)]
enum Mode {
    Running,
    Holding {
        reason: TripReason,
        ticks: u32,
    },
    /// The hold is over; the motors stay on holding the last target; no command passes.
    Held {
        reason: TripReason,
    },
    Disabled {
        reason: TripReason,
    },
}

/// What the frozen-state check remembers between reads.
#[derive(Debug, Default)]
struct FrozenWatch {
    /// The positions of the last read.
    positions: Vec<f32>,
    /// Reads in a row that repeated them exactly.
    repeats: u32,
    /// The commanded targets when they froze.
    target_then: Option<Vec<f32>>,
}

impl FrozenWatch {
    /// Takes one read; returns the trip reason once the positions stood still for `reads` reads
    /// while the commands moved by more than `change`.
    fn observe(
        &mut self,
        positions: &[f32],
        target: Option<&Vec<f32>>,
        reads: u32,
        change: f32,
    ) -> Option<TripReason> {
        let same = positions.len() == self.positions.len()
            && positions
                .iter()
                .zip(&self.positions)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        if !same {
            self.positions = positions.to_vec();
            self.repeats = 0;
            self.target_then = target.cloned();
            return None;
        }
        self.repeats += 1;
        let (Some(then), Some(now)) = (&self.target_then, target) else {
            self.target_then = target.cloned();
            return None;
        };
        let commanded = then
            .iter()
            .zip(now)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        (reads > 0 && self.repeats + 1 >= reads && commanded > change).then_some(
            TripReason::FrozenState {
                reads: self.repeats + 1,
                commanded,
            },
        )
    }
}

/// The channels the tracking check reads (angles: waist, head, arms) and how long the error has
/// stood beyond the tolerance.
#[derive(Debug, Default)]
struct TrackingWatch {
    angles: Vec<usize>,
    over: u32,
}

impl TrackingWatch {
    fn new(layout: &JointLayout) -> Self {
        let angles = layout
            .channels()
            .iter()
            .enumerate()
            .filter(|(_, c)| c.unit == ChannelUnit::Radians)
            .map(|(i, _)| i)
            .collect();
        Self { angles, over: 0 }
    }

    /// Takes one read against the last target; the trip reason once the error stood beyond
    /// `tolerance` for `reads` reads.
    fn observe(
        &mut self,
        positions: &[f32],
        target: &[f32],
        names: &[&'static str],
        tolerance: f32,
        reads: u32,
    ) -> Option<TripReason> {
        if tolerance <= 0.0 {
            return None;
        }
        let worst = self
            .angles
            .iter()
            .filter_map(|&i| Some((i, (positions.get(i)? - target.get(i)?).abs())))
            .fold(None, |best: Option<(usize, f32)>, (i, e)| match best {
                Some((_, b)) if b >= e => best,
                _ => Some((i, e)),
            });
        match worst {
            Some((i, error)) if error > tolerance => {
                self.over += 1;
                (self.over >= reads).then(|| TripReason::TrackingError {
                    channel: names.get(i).copied().unwrap_or("?").to_string(),
                    error,
                    reads: self.over,
                })
            }
            _ => {
                self.over = 0;
                None
            }
        }
    }
}

pub struct Watchdog<B> {
    inner: B,
    config: WatchdogConfig,
    tracking: TrackingWatch,
    last_state_stamp: Option<f64>,
    last_target: Option<Vec<f32>>,
    frozen: FrozenWatch,
    mode: Mode,
    events: Vec<WatchdogEvent>,
    /// Set from outside (a Ctrl-C handler) to stop at the next tick.
    stop: Arc<AtomicBool>,
}

impl<B: RobotBackend + MotorPower> Watchdog<B> {
    pub fn new(inner: B, config: WatchdogConfig) -> Result<Self, HalError> {
        config.validate().map_err(|message| HalError::Backend {
            backend: inner.name().into(),
            message: format!("watchdog config: {message}"),
        })?;
        let tracking = TrackingWatch::new(inner.layout());
        Ok(Self {
            inner,
            config,
            tracking,
            last_state_stamp: None,
            last_target: None,
            frozen: FrozenWatch::default(),
            mode: Mode::Running,
            events: Vec::new(),
            stop: Arc::new(AtomicBool::new(false)),
        })
    }

    /// A flag that, once set (e.g. by a Ctrl-C handler), trips the watchdog at the next tick.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Uses `flag` (shared with a Ctrl-C handler) as the stop flag.
    pub fn set_stop_flag(&mut self, flag: Arc<AtomicBool>) {
        self.stop = flag;
    }

    pub fn inner(&self) -> &B {
        &self.inner
    }

    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    pub fn events(&self) -> &[WatchdogEvent] {
        &self.events
    }

    /// Events recorded since `from` (for per-tick recording).
    pub fn events_since(&self, from: usize) -> &[WatchdogEvent] {
        &self.events[from.min(self.events.len())..]
    }

    /// The reason of the trip, once tripped.
    pub fn tripped(&self) -> Option<&TripReason> {
        match &self.mode {
            Mode::Running => None,
            Mode::Holding { reason, .. } | Mode::Held { reason } | Mode::Disabled { reason } => {
                Some(reason)
            }
        }
    }

    /// Trips (once): starts holding position.
    pub fn trip(&mut self, reason: TripReason) -> Result<(), HalError> {
        if self.mode != Mode::Running {
            return Ok(());
        }
        let time = self.inner.now();
        tracing::warn!(%reason, time, "watchdog: holding position");
        self.events.push(WatchdogEvent::Hold {
            time,
            reason: reason.clone(),
        });
        self.mode = Mode::Holding { reason, ticks: 0 };
        self.hold_now()
    }

    /// Trips with `reason` and escalates at once: the clean stop for an error outside the loop
    /// or a lost connection. Both steps run even if the first fails.
    pub fn stop(&mut self, reason: TripReason) -> Result<(), HalError> {
        let held = self.trip(reason);
        let escalated = self.escalate();
        held.and(escalated)
    }

    /// Ends the hold as configured: keeps the motors on holding, or disables them.
    fn escalate(&mut self) -> Result<(), HalError> {
        match self.config.escalation {
            Escalation::Disable => self.disable_now(),
            Escalation::Hold => {
                let Mode::Holding { reason, .. } = &self.mode else {
                    return Ok(());
                };
                let reason = reason.clone();
                let time = self.inner.now();
                tracing::warn!(%reason, time, "watchdog: run ends holding position, motors on (disable with the emergency stop)");
                self.events.push(WatchdogEvent::Held {
                    time,
                    reason: reason.clone(),
                });
                self.mode = Mode::Held { reason };
                Ok(())
            }
        }
    }

    fn hold_now(&mut self) -> Result<(), HalError> {
        match self.last_target.clone() {
            Some(t) => self.inner.command_positions(&t),
            None => self.inner.hold(),
        }
    }

    fn disable_now(&mut self) -> Result<(), HalError> {
        let reason = self.tripped().cloned().unwrap_or(TripReason::Interrupted);
        if matches!(self.mode, Mode::Disabled { .. }) {
            return Ok(());
        }
        let time = self.inner.now();
        tracing::warn!(%reason, time, "watchdog: disabling the motors");
        self.events.push(WatchdogEvent::Disable {
            time,
            reason: reason.clone(),
        });
        self.mode = Mode::Disabled { reason };
        self.inner.disable()
    }

    fn check_stop_flag(&mut self) -> Result<(), HalError> {
        if self.stop.load(Ordering::SeqCst) {
            self.trip(TripReason::Interrupted)?;
        }
        Ok(())
    }

    fn check_state_age(&mut self) -> Result<(), HalError> {
        if let Some(stamp) = self.last_state_stamp {
            let age = self.inner.now() - stamp;
            if age > self.config.state_max_age {
                self.trip(TripReason::StaleState {
                    age,
                    limit: self.config.state_max_age,
                })?;
            }
        }
        Ok(())
    }
}

/// The clean stop outside the watchdog (Ctrl-C, a lost connection, any error): hold position
/// with the motors on, then escalate as `escalation` says. Errors while holding (the link may be
/// gone) do not prevent a disable attempt; the first error is returned.
pub fn safe_stop<B: MotorPower + ?Sized>(
    backend: &mut B,
    reason: &TripReason,
    escalation: Escalation,
) -> Result<(), HalError> {
    tracing::warn!(%reason, ?escalation, "clean stop: hold");
    let held = backend.hold();
    match escalation {
        Escalation::Hold => held,
        Escalation::Disable => held.and(backend.disable()),
    }
}

impl<B: RobotBackend + MotorPower> JointStateReader for Watchdog<B> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.check_stop_flag()?;
        let state = match self.inner.read_joint_state() {
            Ok(s) => s,
            Err(e) => {
                if let HalError::Disconnected { message, .. } = &e {
                    let reason = TripReason::ConnectionLost {
                        message: message.clone(),
                    };
                    // Best effort: the hold may not reach a robot whose link is gone.
                    let _ = self.trip(reason);
                    let _ = self.escalate();
                }
                return Err(e);
            }
        };
        if self.last_state_stamp.is_none_or(|s| state.stamp > s) {
            self.last_state_stamp = Some(state.stamp);
        }
        self.check_state_age()?;
        if matches!(self.mode, Mode::Running) {
            if let Some(reason) = self.frozen.observe(
                &state.positions,
                self.last_target.as_ref(),
                self.config.frozen_state_reads,
                self.config.frozen_command_change,
            ) {
                self.trip(reason)?;
            }
        }
        if matches!(self.mode, Mode::Running) {
            if let Some(target) = &self.last_target {
                let names = self.inner.layout().names();
                if let Some(reason) = self.tracking.observe(
                    &state.positions,
                    target,
                    &names,
                    self.config.tracking_tolerance,
                    self.config.tracking_reads,
                ) {
                    self.trip(reason)?;
                }
            }
        }
        Ok(state)
    }
}

impl<B: RobotBackend + MotorPower> JointCommander for Watchdog<B> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        self.check_stop_flag()?;
        self.check_state_age()?;
        match &self.mode {
            Mode::Running => {
                self.inner.command_positions(targets)?;
                self.last_target = Some(targets.to_vec());
                Ok(())
            }
            Mode::Holding { .. } => self.hold_now(),
            Mode::Held { reason } | Mode::Disabled { reason } => Err(HalError::SafetyStop {
                reason: reason.to_string(),
            }),
        }
    }
}

impl<B: RobotBackend + MotorPower> Clock for Watchdog<B> {
    fn now(&self) -> f64 {
        self.inner.now()
    }

    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)?;
        let now = self.inner.now();
        if now + self.config.clock_tolerance < t {
            self.trip(TripReason::ClockStalled { now, awaited: t })?;
        }
        if let Mode::Holding { ticks, .. } = &mut self.mode {
            *ticks += 1;
            if *ticks >= self.config.hold_ticks {
                self.escalate()?;
            }
        }
        Ok(())
    }
}

impl<B: RobotBackend + MotorPower> RobotBackend for Watchdog<B> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn layout(&self) -> &JointLayout {
        self.inner.layout()
    }
}

impl<B: RobotBackend + MotorPower + DepthCamera> DepthCamera for Watchdog<B> {
    fn camera_names(&self) -> Vec<String> {
        self.inner.camera_names()
    }

    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        let frame = self.inner.capture(camera)?;
        let age = self.inner.now() - frame.stamp;
        if age > self.config.frame_max_age {
            self.trip(TripReason::StaleFrame {
                camera: camera.into(),
                age,
                limit: self.config.frame_max_age,
            })?;
        }
        Ok(frame)
    }
}

impl<B: RobotBackend + MotorPower> MotorPower for Watchdog<B> {
    fn enable(&mut self) -> Result<(), HalError> {
        if let Mode::Held { reason } | Mode::Disabled { reason } = &self.mode {
            return Err(HalError::SafetyStop {
                reason: reason.to_string(),
            });
        }
        self.inner.enable()
    }

    /// Re-commands the last target (a normal end of run); not a trip, so no event.
    fn hold(&mut self) -> Result<(), HalError> {
        self.hold_now()
    }

    fn disable(&mut self) -> Result<(), HalError> {
        self.disable_now()
    }

    fn power(&self) -> PowerState {
        match self.mode {
            Mode::Running => self.inner.power(),
            Mode::Holding { .. } | Mode::Held { .. } => PowerState::Holding,
            Mode::Disabled { .. } => PowerState::Disabled,
        }
    }
}

impl<B: super::GroundTruth> super::GroundTruth for Watchdog<B> {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        self.inner.ground_truth()
    }
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        self.inner.ground_truth_mut()
    }
}

impl<B: super::Diagnostics> super::Diagnostics for Watchdog<B> {
    fn health(&self) -> Option<serde_json::Value> {
        self.inner.health()
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        self.inner.link_stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frozen_positions_trip_only_while_the_commands_move() {
        let frozen = [0.1f32, -0.2, 0.3];
        // Commands standing still: a robot at rest whose state repeats is not a fault.
        let mut w = FrozenWatch::default();
        let still = vec![0.0f32; 3];
        for _ in 0..20 {
            assert_eq!(w.observe(&frozen, Some(&still), 6, 0.01), None);
        }
        // Commands moving while the positions repeat: trips on the sixth identical read.
        let mut w = FrozenWatch::default();
        let mut trips = Vec::new();
        for k in 0..10 {
            let target = vec![0.005 * k as f32; 3];
            trips.push(w.observe(&frozen, Some(&target), 6, 0.01));
        }
        let first = trips.iter().position(Option::is_some).unwrap();
        assert_eq!(first, 5, "{trips:?}");
        assert!(matches!(
            trips[first],
            Some(TripReason::FrozenState { reads: 6, .. })
        ));
        // Positions that change by one bit are live.
        let mut w = FrozenWatch::default();
        for k in 0..20 {
            let p = [f32::from_bits(0.1f32.to_bits() + (k % 2)), -0.2, 0.3];
            let target = vec![0.01 * k as f32; 3];
            assert_eq!(w.observe(&p, Some(&target), 6, 0.01), None);
        }
        // 0 turns the check off.
        let mut w = FrozenWatch::default();
        for k in 0..20 {
            let target = vec![0.01 * k as f32; 3];
            assert_eq!(w.observe(&frozen, Some(&target), 0, 0.01), None);
        }
    }

    #[test]
    fn a_tracking_error_trips_only_when_it_persists_on_an_angle_channel() {
        let names = ["elbow", "hand"];
        let mut w = TrackingWatch {
            angles: vec![0],
            over: 0,
        };
        let target = [1.0f32, 1.0];
        // A lag that recovers never trips; nor does any error on the hand channel.
        for k in 0..30 {
            let lag = if k % 5 == 4 { 0.1 } else { 0.8 };
            assert_eq!(w.observe(&[1.0 - lag, 0.0], &target, &names, 0.5, 5), None);
        }
        // Blocked: the fifth read in a row beyond the tolerance trips, naming the joint.
        let trips: Vec<_> = (0..6)
            .map(|_| w.observe(&[0.3, 0.0], &target, &names, 0.5, 5))
            .collect();
        assert!(trips[..4].iter().all(Option::is_none), "{trips:?}");
        match &trips[4] {
            Some(TripReason::TrackingError {
                channel,
                reads: 5,
                error,
            }) => {
                assert_eq!(channel, "elbow");
                assert!((error - 0.7).abs() < 1e-6);
            }
            other => panic!("{other:?}"),
        }
        // 0 turns it off.
        let mut w = TrackingWatch {
            angles: vec![0],
            over: 0,
        };
        for _ in 0..20 {
            assert_eq!(w.observe(&[0.3, 0.0], &target, &names, 0.0, 5), None);
        }
    }
}
