//! The safety layer: a decorator between any controller and any backend. Every command passes
//! through it: non-finite values are rejected with an error naming the channel (the previous target
//! stays in force), targets are clamped to the joint position limits (optionally tighter practical
//! limits), to a per-tick step derived from the joint speed limits and, when
//! [`SafetyConfig::max_acceleration`] is set, to a speed-up of at most that acceleration on every
//! joint angle (braking is never limited: a limiter that delayed a stop would carry the arm past
//! the target it was told to stop at). What it changed is recorded as [`SafetyEvent`]s.
//!
//! [`SafetyConfig::gr1_practical`] is the profile for the real robot: the narrower position and
//! velocity limits Fourier's own GR1T2 teleoperation uses (reference section 1.7) on top of the
//! URDF ones, and half the URDF speed per tick.

use crate::util::InvalidConfig;
use serde::{Deserialize, Serialize};

use super::{Clock, HalError, JointCommander, JointState, JointStateReader, RobotBackend};
use crate::robot::{ChannelUnit, JointLayout};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Control period (s), to turn speed limits into per-tick steps.
    pub period: f64,
    /// Fraction of each joint's URDF speed limit a single tick may use.
    pub speed_fraction: f32,
    /// Tighter position limits by channel name: (name, low, high).
    pub position_overrides: Vec<(String, f32, f32)>,
    /// Tighter speed limits (channel units per second) by channel name: (name, max speed).
    pub velocity_overrides: Vec<(String, f32)>,
    /// Largest speed-up (rad/s^2) of any joint angle from one tick to the next; 0 = unlimited.
    /// Hand openings are not limited (the Inspire hand ramps its own speed).
    pub max_acceleration: f32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            period: 1.0 / 15.0,
            speed_fraction: 1.0,
            position_overrides: Vec::new(),
            velocity_overrides: Vec::new(),
            max_acceleration: 0.0,
        }
    }
}

impl SafetyConfig {
    /// The real robot's profile (reference 1.7, Fourier `gr1t2_legacy_inspire.yaml`): shoulder
    /// pitch [-2.27, 0.3], shoulder roll L [0, 1.57] / R [-1.57, 0], shoulder yaw [-2.09, 2.09],
    /// elbow [-2.27, 0.3], waist yaw [-0.5, 0.5], waist pitch [-0.08, 0.35], wrist pitch
    /// [-0.6, 0.6], wrist roll [-0.87, 0.87]; speeds waist yaw 1.0, waist pitch 0.3, head 1.0,
    /// arms 2 pi rad/s; half the URDF speed at most; and a speed-up of at most 8 rad/s^2 (our
    /// choice, not Fourier's: no public source gives one; at 15 Hz an arm joint reaches its
    /// largest step in about 0.4 s).
    pub fn gr1_practical(period: f64) -> Self {
        let mut position_overrides = vec![
            ("waist_yaw".to_string(), -0.5, 0.5),
            ("waist_pitch".to_string(), -0.08, 0.35),
        ];
        let mut velocity_overrides = vec![
            ("waist_yaw".to_string(), 1.0),
            ("waist_pitch".to_string(), 0.3),
            ("head_pitch".to_string(), 1.0),
            ("head_roll".to_string(), 1.0),
            ("head_yaw".to_string(), 1.0),
        ];
        for side in ["left", "right"] {
            let roll = if side == "left" {
                (0.0, 1.57)
            } else {
                (-1.57, 0.0)
            };
            for (joint, lo, hi) in [
                ("shoulder_pitch", -2.27, 0.3),
                ("shoulder_roll", roll.0, roll.1),
                ("shoulder_yaw", -2.09, 2.09),
                ("elbow_pitch", -2.27, 0.3),
                ("wrist_pitch", -0.6, 0.6),
                ("wrist_roll", -0.87, 0.87),
            ] {
                position_overrides.push((format!("{side}_{joint}"), lo, hi));
            }
            for joint in [
                "shoulder_pitch",
                "shoulder_roll",
                "shoulder_yaw",
                "elbow_pitch",
                "wrist_yaw",
                "wrist_roll",
                "wrist_pitch",
            ] {
                velocity_overrides.push((format!("{side}_{joint}"), std::f32::consts::TAU));
            }
        }
        Self {
            period,
            speed_fraction: 0.5,
            position_overrides,
            velocity_overrides,
            max_acceleration: 8.0,
        }
    }

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        if !(self.period > 0.0 && self.period.is_finite()) {
            return Err(InvalidConfig::new(
                "period",
                self.period,
                "must be positive",
            ));
        }
        if !(self.speed_fraction > 0.0 && self.speed_fraction <= 1.0) {
            return Err(InvalidConfig::new(
                "speed_fraction",
                self.speed_fraction,
                "must lie in (0, 1]",
            ));
        }
        if !(self.max_acceleration >= 0.0 && self.max_acceleration.is_finite()) {
            return Err(InvalidConfig::new(
                "max_acceleration",
                self.max_acceleration,
                "must be >= 0 rad/s^2 (0: unlimited)",
            ));
        }
        for (name, v) in &self.velocity_overrides {
            if !(*v > 0.0 && v.is_finite()) {
                return Err(InvalidConfig::new(
                    format!("velocity_overrides.{name}"),
                    v,
                    "must be positive",
                ));
            }
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum SafetyEvent {
    /// A target outside the position limits was clamped.
    PositionClamped {
        channel: String,
        requested: f32,
        sent: f32,
    },
    /// A target further than one tick's step from the previous target was limited.
    StepLimited {
        channel: String,
        requested: f32,
        sent: f32,
    },
    /// A target whose step grew faster than the acceleration limit allows was held back.
    AccelerationLimited {
        channel: String,
        requested: f32,
        sent: f32,
    },
    /// A command with a NaN or infinite value was rejected.
    RejectedNonFinite { channel: String, value: f32 },
}

impl SafetyEvent {
    /// The channel the event is about.
    pub fn channel(&self) -> &str {
        match self {
            SafetyEvent::PositionClamped { channel, .. }
            | SafetyEvent::StepLimited { channel, .. }
            | SafetyEvent::AccelerationLimited { channel, .. }
            | SafetyEvent::RejectedNonFinite { channel, .. } => channel,
        }
    }
}

/// How often and how much the safety layer changed one channel's commands over a run: which
/// limit a controller leans on tells a clamp at rest on a joint limit (many events, tiny
/// changes) from commands the limits reshape (large changes).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelSafety {
    pub position_clamped: usize,
    pub step_limited: usize,
    pub acceleration_limited: usize,
    pub rejected_non_finite: usize,
    /// Sum of `|requested - sent|` over the limited events (channel units).
    pub total_change: f64,
    /// Largest `|requested - sent|` of one event (channel units).
    pub max_change: f32,
}

impl ChannelSafety {
    /// Events of every kind.
    pub fn events(&self) -> usize {
        self.position_clamped
            + self.step_limited
            + self.acceleration_limited
            + self.rejected_non_finite
    }
}

/// Events per channel (channels without events left out), in channel-name order.
pub fn tally_by_channel(
    events: &[SafetyEvent],
) -> std::collections::BTreeMap<String, ChannelSafety> {
    let mut out = std::collections::BTreeMap::<String, ChannelSafety>::new();
    for e in events {
        let t = out.entry(e.channel().to_owned()).or_default();
        let change = match e {
            SafetyEvent::PositionClamped {
                requested, sent, ..
            } => {
                t.position_clamped += 1;
                (requested - sent).abs()
            }
            SafetyEvent::StepLimited {
                requested, sent, ..
            } => {
                t.step_limited += 1;
                (requested - sent).abs()
            }
            SafetyEvent::AccelerationLimited {
                requested, sent, ..
            } => {
                t.acceleration_limited += 1;
                (requested - sent).abs()
            }
            SafetyEvent::RejectedNonFinite { .. } => {
                t.rejected_non_finite += 1;
                continue;
            }
        };
        t.total_change += f64::from(change);
        t.max_change = t.max_change.max(change);
    }
    out
}

/// The limits a [`SafetyConfig`] gives on a layout, per channel.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
    /// Largest change per tick.
    pub max_step: Vec<f32>,
}

/// Resolves the URDF limits of `layout` with the config's overrides; errors name the channel.
pub fn resolve_limits(
    layout: &JointLayout,
    config: &SafetyConfig,
    backend: &str,
) -> Result<Limits, HalError> {
    let err = |message: String| HalError::Backend {
        backend: backend.into(),
        message,
    };
    config
        .validate()
        .map_err(|m| err(format!("safety config: {m}")))?;
    let mut lower: Vec<f32> = layout.channels().iter().map(|c| c.lower).collect();
    let mut upper: Vec<f32> = layout.channels().iter().map(|c| c.upper).collect();
    for (name, lo, hi) in &config.position_overrides {
        let i = layout
            .index_of(name)
            .ok_or_else(|| err(format!("safety override names unknown channel '{name}'")))?;
        if !(lo <= hi) {
            return Err(err(format!(
                "safety override for '{name}' has low {lo} above high {hi}"
            )));
        }
        let (l, u) = (lower[i].max(*lo), upper[i].min(*hi));
        if !(l <= u) {
            return Err(err(format!(
                "safety override for '{name}' [{lo}, {hi}] does not overlap its limits [{}, {}]",
                lower[i], upper[i]
            )));
        }
        lower[i] = l;
        upper[i] = u;
    }
    let mut speed: Vec<f32> = layout
        .channels()
        .iter()
        .map(|c| c.max_speed * config.speed_fraction)
        .collect();
    for (name, v) in &config.velocity_overrides {
        let i = layout.index_of(name).ok_or_else(|| {
            err(format!(
                "safety velocity override names unknown channel '{name}'"
            ))
        })?;
        speed[i] = speed[i].min(*v);
    }
    let max_step = speed.iter().map(|v| v * config.period as f32).collect();
    Ok(Limits {
        lower,
        upper,
        max_step,
    })
}

pub struct SafetyLayer<B> {
    inner: B,
    lower: Vec<f32>,
    upper: Vec<f32>,
    max_step: Vec<f32>,
    /// Largest growth of a step from one tick to the next, per channel (0: unlimited).
    max_step_change: Vec<f32>,
    /// The step of the last command per channel (zero after anchoring).
    last_step: Vec<f32>,
    names: Vec<&'static str>,
    last_target: Option<Vec<f32>>,
    events: Vec<SafetyEvent>,
}

impl<B: RobotBackend> SafetyLayer<B> {
    pub fn new(inner: B, config: &SafetyConfig) -> Result<Self, HalError> {
        let limits = resolve_limits(inner.layout(), config, inner.name())?;
        let names = inner.layout().names();
        let dv = config.max_acceleration * (config.period * config.period) as f32;
        let max_step_change = inner
            .layout()
            .channels()
            .iter()
            .map(|c| match c.unit {
                ChannelUnit::Radians => dv,
                ChannelUnit::HandOpening { .. } => 0.0,
            })
            .collect();
        let n = names.len();
        Ok(Self {
            inner,
            lower: limits.lower,
            upper: limits.upper,
            max_step: limits.max_step,
            max_step_change,
            last_step: vec![0.0; n],
            names,
            last_target: None,
            events: Vec::new(),
        })
    }

    pub fn inner(&self) -> &B {
        &self.inner
    }

    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    pub fn into_inner(self) -> B {
        self.inner
    }

    /// Events recorded so far.
    pub fn events(&self) -> &[SafetyEvent] {
        &self.events
    }

    /// Applies the limits to `targets`; `Err` (with an event) when a value is not finite.
    pub fn filter(&mut self, targets: &[f32]) -> Result<Vec<f32>, HalError> {
        if targets.len() != self.names.len() {
            return Err(HalError::WidthMismatch {
                expected: self.names.len(),
                got: targets.len(),
            });
        }
        if let Some(i) = targets.iter().position(|v| !v.is_finite()) {
            tracing::warn!(
                channel = self.names[i],
                value = targets[i],
                "safety: rejected a non-finite target"
            );
            self.events.push(SafetyEvent::RejectedNonFinite {
                channel: self.names[i].into(),
                value: targets[i],
            });
            return Err(HalError::NonFiniteTarget {
                channel: self.names[i].into(),
                value: targets[i],
            });
        }
        let mut out = targets.to_vec();
        for i in 0..out.len() {
            let channel = self.names[i];
            let events = &mut self.events;
            let clamped = out[i].clamp(self.lower[i], self.upper[i]);
            apply(
                events,
                channel,
                &mut out[i],
                clamped,
                "position clamped",
                |c, r, s| SafetyEvent::PositionClamped {
                    channel: c,
                    requested: r,
                    sent: s,
                },
            );
            if let Some(prev) = &self.last_target {
                let stepped = out[i].clamp(prev[i] - self.max_step[i], prev[i] + self.max_step[i]);
                apply(
                    events,
                    channel,
                    &mut out[i],
                    stepped,
                    "step limited",
                    |c, r, s| SafetyEvent::StepLimited {
                        channel: c,
                        requested: r,
                        sent: s,
                    },
                );
                let dv = self.max_step_change[i];
                if dv > 0.0 {
                    let limited = prev[i] + limit_speed_up(out[i] - prev[i], self.last_step[i], dv);
                    apply(
                        events,
                        channel,
                        &mut out[i],
                        limited,
                        "acceleration limited",
                        |c, r, s| SafetyEvent::AccelerationLimited {
                            channel: c,
                            requested: r,
                            sent: s,
                        },
                    );
                }
            }
        }
        Ok(out)
    }

    /// Starts the step limiter from the measured state (call before the first command), at rest.
    pub fn anchor_to(&mut self, state: &JointState) {
        self.last_step.iter_mut().for_each(|v| *v = 0.0);
        let anchored = state
            .positions
            .iter()
            .zip(self.lower.iter().zip(&self.upper))
            .map(|(q, (lo, hi))| q.clamp(*lo, *hi))
            .collect();
        self.last_target = Some(anchored);
    }
}

impl<B: RobotBackend> JointStateReader for SafetyLayer<B> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.inner.read_joint_state()
    }
}

impl<B: RobotBackend> JointCommander for SafetyLayer<B> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        let safe = self.filter(targets)?;
        self.inner.command_positions(&safe)?;
        if let Some(prev) = &self.last_target {
            for (s, (a, b)) in self.last_step.iter_mut().zip(safe.iter().zip(prev)) {
                *s = a - b;
            }
        }
        self.last_target = Some(safe);
        Ok(())
    }
}

impl<B: RobotBackend> Clock for SafetyLayer<B> {
    fn now(&self) -> f64 {
        self.inner.now()
    }

    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)
    }
}

impl<B: RobotBackend> RobotBackend for SafetyLayer<B> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn layout(&self) -> &JointLayout {
        self.inner.layout()
    }
}

impl<B: super::DepthCamera> super::DepthCamera for SafetyLayer<B> {
    fn camera_names(&self) -> Vec<String> {
        self.inner.camera_names()
    }

    fn capture(&mut self, camera: &str) -> Result<crate::sensor::DepthFrame, HalError> {
        self.inner.capture(camera)
    }

    fn capture_set(
        &mut self,
        cameras: &[&str],
    ) -> Result<Vec<crate::sensor::DepthFrame>, HalError> {
        self.inner.capture_set(cameras)
    }
}

impl<B: RobotBackend + super::MotorPower> super::MotorPower for SafetyLayer<B> {
    fn enable(&mut self) -> Result<(), HalError> {
        self.inner.enable()
    }

    fn hold(&mut self) -> Result<(), HalError> {
        self.inner.hold()
    }

    fn disable(&mut self) -> Result<(), HalError> {
        self.inner.disable()
    }

    fn power(&self) -> super::PowerState {
        self.inner.power()
    }
}

impl<B> SafetyLayer<B> {
    /// The per-channel position limits in force (URDF and overrides), low and high.
    pub fn limits(&self) -> (&[f32], &[f32]) {
        (&self.lower, &self.upper)
    }

    /// The largest change per tick of every channel.
    pub fn max_step(&self) -> &[f32] {
        &self.max_step
    }

    /// The last target the layer let through, if any.
    pub fn last_target(&self) -> Option<&[f32]> {
        self.last_target.as_deref()
    }
}

impl<B: super::GroundTruth> super::GroundTruth for SafetyLayer<B> {
    fn ground_truth(&self) -> Option<&crate::sim::Simulator> {
        self.inner.ground_truth()
    }
    fn ground_truth_mut(&mut self) -> Option<&mut crate::sim::Simulator> {
        self.inner.ground_truth_mut()
    }
}

impl<B: super::Diagnostics> super::Diagnostics for SafetyLayer<B> {
    fn health(&self) -> Option<serde_json::Value> {
        self.inner.health()
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        self.inner.link_stats()
    }
}

/// Replaces `value` by `sent` where they differ, recording the change as `event(channel,
/// requested, sent)`.
fn apply(
    events: &mut Vec<SafetyEvent>,
    channel: &'static str,
    value: &mut f32,
    sent: f32,
    what: &str,
    event: fn(String, f32, f32) -> SafetyEvent,
) {
    if sent != *value {
        tracing::debug!(channel, requested = *value, sent, "safety: {what}");
        events.push(event(channel.into(), *value, sent));
        *value = sent;
    }
}

/// The step actually taken when `step` is asked after `last`: it may grow along `last`'s direction
/// by at most `dv` per tick, start from rest or reverse by at most `dv`, and shrink freely.
fn limit_speed_up(step: f32, last: f32, dv: f32) -> f32 {
    if last == 0.0 {
        return step.clamp(-dv, dv);
    }
    let dir = last.signum();
    (step * dir).clamp(-dv, last.abs() + dv) * dir
}

#[cfg(test)]
mod tests {
    use super::{limit_speed_up, tally_by_channel, SafetyEvent};

    #[test]
    fn events_are_tallied_per_channel_and_kind() {
        let ev = |c: &str| c.to_string();
        let events = vec![
            SafetyEvent::PositionClamped {
                channel: ev("a"),
                requested: 1.5,
                sent: 1.0,
            },
            SafetyEvent::StepLimited {
                channel: ev("a"),
                requested: 0.2,
                sent: 0.1,
            },
            SafetyEvent::AccelerationLimited {
                channel: ev("b"),
                requested: -0.3,
                sent: -0.25,
            },
            SafetyEvent::RejectedNonFinite {
                channel: ev("b"),
                value: f32::NAN,
            },
        ];
        let t = tally_by_channel(&events);
        assert_eq!(t.len(), 2);
        assert_eq!((t["a"].position_clamped, t["a"].step_limited), (1, 1));
        assert!((t["a"].total_change - 0.6).abs() < 1e-6);
        assert!((t["a"].max_change - 0.5).abs() < 1e-6);
        assert_eq!(
            (t["b"].acceleration_limited, t["b"].rejected_non_finite),
            (1, 1)
        );
        assert_eq!(t["b"].events(), 2);
        assert!((t["b"].max_change - 0.05).abs() < 1e-6);
        assert!(tally_by_channel(&[]).is_empty());
    }

    #[test]
    fn speed_ups_are_limited_and_stops_are_not() {
        let dv = 0.03;
        // From rest: at most dv, either way.
        assert_eq!(limit_speed_up(0.2, 0.0, dv), dv);
        assert_eq!(limit_speed_up(-0.2, 0.0, dv), -dv);
        // Speeding up along the motion: by dv per tick.
        assert!((limit_speed_up(0.2, 0.1, dv) - 0.13).abs() < 1e-6);
        assert!((limit_speed_up(-0.2, -0.1, dv) + 0.13).abs() < 1e-6);
        // Slowing down or stopping at once is allowed.
        assert_eq!(limit_speed_up(0.02, 0.1, dv), 0.02);
        assert_eq!(limit_speed_up(0.0, 0.1, dv), 0.0);
        // Reversing: through the stop, then at most dv the other way.
        assert_eq!(limit_speed_up(-0.2, 0.1, dv), -dv);
        // Within the limit nothing changes.
        assert_eq!(limit_speed_up(0.11, 0.1, dv), 0.11);
    }
}
