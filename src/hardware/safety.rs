//! The safety layer: a decorator between any controller and any backend. Every command passes
//! through it: non-finite values are rejected with an error naming the channel (the previous target
//! stays in force), targets are clamped to the joint position limits (optionally tighter practical
//! limits) and to a per-tick step derived from the joint speed limits. What it changed is recorded
//! as [`SafetyEvent`]s.

use serde::{Deserialize, Serialize};

use super::{Clock, HalError, JointCommander, JointState, JointStateReader, RobotBackend};
use crate::robot::JointLayout;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Control period (s), to turn speed limits into per-tick steps.
    pub period: f64,
    /// Fraction of each joint's URDF speed limit a single tick may use.
    pub speed_fraction: f32,
    /// Tighter position limits by channel name: (name, low, high).
    pub position_overrides: Vec<(String, f32, f32)>,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            period: 1.0 / 15.0,
            speed_fraction: 1.0,
            position_overrides: Vec::new(),
        }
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
    /// A command with a NaN or infinite value was rejected.
    RejectedNonFinite { channel: String, value: f32 },
}

pub struct SafetyLayer<B> {
    inner: B,
    lower: Vec<f32>,
    upper: Vec<f32>,
    max_step: Vec<f32>,
    names: Vec<&'static str>,
    last_target: Option<Vec<f32>>,
    events: Vec<SafetyEvent>,
}

impl<B: RobotBackend> SafetyLayer<B> {
    pub fn new(inner: B, config: &SafetyConfig) -> Result<Self, HalError> {
        let layout = inner.layout();
        let mut lower: Vec<f32> = layout.channels().iter().map(|c| c.lower).collect();
        let mut upper: Vec<f32> = layout.channels().iter().map(|c| c.upper).collect();
        for (name, lo, hi) in &config.position_overrides {
            let i = layout.index_of(name).ok_or_else(|| HalError::Backend {
                backend: inner.name().into(),
                message: format!("safety override names unknown channel '{name}'"),
            })?;
            if !(lo <= hi) {
                return Err(HalError::Backend {
                    backend: inner.name().into(),
                    message: format!("safety override for '{name}' has low {lo} above high {hi}"),
                });
            }
            lower[i] = lower[i].max(*lo);
            upper[i] = upper[i].min(*hi);
        }
        let max_step = layout
            .channels()
            .iter()
            .map(|c| c.max_speed * config.speed_fraction * config.period as f32)
            .collect();
        let names = layout.names();
        Ok(Self {
            inner,
            lower,
            upper,
            max_step,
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
            let clamped = out[i].clamp(self.lower[i], self.upper[i]);
            if clamped != out[i] {
                self.events.push(SafetyEvent::PositionClamped {
                    channel: self.names[i].into(),
                    requested: out[i],
                    sent: clamped,
                });
                out[i] = clamped;
            }
            if let Some(prev) = &self.last_target {
                let stepped = out[i].clamp(prev[i] - self.max_step[i], prev[i] + self.max_step[i]);
                if stepped != out[i] {
                    self.events.push(SafetyEvent::StepLimited {
                        channel: self.names[i].into(),
                        requested: out[i],
                        sent: stepped,
                    });
                    out[i] = stepped;
                }
            }
        }
        Ok(out)
    }

    /// Starts the step limiter from the measured state (call before the first command).
    pub fn anchor_to(&mut self, state: &JointState) {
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
}

impl<B> SafetyLayer<B> {
    /// The last target the layer let through, if any.
    pub fn last_target(&self) -> Option<&[f32]> {
        self.last_target.as_deref()
    }
}
