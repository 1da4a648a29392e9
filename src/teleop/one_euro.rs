//! The One-Euro filter (Casiez, Roussel and Vogel, CHI 2012) over a vector, as iDP3's
//! teleoperation applies it to the retargeted body command.
//!
//! Each element is filtered on its own: a first-order low-pass whose cutoff rises with the
//! element's (itself low-passed) speed, `cutoff = min_cutoff + beta * |dx|`. Slow motion is
//! smoothed hard (jitter of a tracked head or wrist disappears), fast motion passes with little
//! lag. The update follows the reference (`teleop-zenoh/filter.py`): the derivative is taken
//! against the previous *filtered* value, and the smoothing factor is `r / (r + 1)` with
//! `r = 2π · cutoff · dt`.
//!
//! Time always comes from the caller (simulated seconds in this harness), never from a clock, so a
//! replayed episode filters identically.

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use super::TeleopError;

/// Filter parameters. Defaults are iDP3's (`min_cutoff 0.05 Hz, beta 1.5, d_cutoff 1.0 Hz`).
///
/// With `min_cutoff = 0.05 Hz` a command at rest settles with a time constant of about 3 s; the
/// `beta` term is what lets deliberate motion through (a joint moving at 0.5 rad/s raises the
/// cutoff to 0.8 Hz). Expect the filtered command to trail the raw one by a few tenths of a
/// second while moving and to creep over the last millimetres once the motion stops.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OneEuroConfig {
    /// Cutoff (Hz) of the value low-pass at zero speed. Must be positive.
    pub min_cutoff: f64,
    /// Cutoff increase per unit of speed (Hz per unit/s). Must be non-negative.
    pub beta: f64,
    /// Cutoff (Hz) of the derivative low-pass. Must be positive.
    pub d_cutoff: f64,
}

impl Default for OneEuroConfig {
    fn default() -> Self {
        Self {
            min_cutoff: 0.05,
            beta: 1.5,
            d_cutoff: 1.0,
        }
    }
}

impl OneEuroConfig {
    pub fn validate(&self) -> Result<(), TeleopError> {
        let bad = |field: &str, message: String| {
            Err(TeleopError::Config {
                field: format!("filter.{field}"),
                message,
            })
        };
        if !(self.min_cutoff > 0.0 && self.min_cutoff.is_finite()) {
            return bad(
                "min_cutoff",
                format!("must be positive and finite, got {}", self.min_cutoff),
            );
        }
        if !(self.beta >= 0.0 && self.beta.is_finite()) {
            return bad(
                "beta",
                format!("must be non-negative and finite, got {}", self.beta),
            );
        }
        if !(self.d_cutoff > 0.0 && self.d_cutoff.is_finite()) {
            return bad(
                "d_cutoff",
                format!("must be positive and finite, got {}", self.d_cutoff),
            );
        }
        Ok(())
    }
}

/// `r / (r + 1)` with `r = 2π f dt`: the exponential-smoothing weight of a first-order low-pass
/// with cutoff `f` sampled every `dt` seconds.
fn smoothing_factor(dt: f64, cutoff: f64) -> f64 {
    let r = 2.0 * PI * cutoff * dt;
    r / (r + 1.0)
}

/// A One-Euro filter over a fixed-length vector. State is kept in f64 so that long runs of tiny
/// updates (the slow tail of `min_cutoff`) do not stall on f32 rounding.
#[derive(Clone, Debug)]
pub struct OneEuroFilter {
    config: OneEuroConfig,
    x_prev: Vec<f64>,
    dx_prev: Vec<f64>,
    t_prev: Option<f64>,
}

impl OneEuroFilter {
    /// A filter over vectors of length `dim`, with no history yet.
    pub fn new(config: OneEuroConfig, dim: usize) -> Result<Self, TeleopError> {
        config.validate()?;
        Ok(Self {
            config,
            x_prev: vec![0.0; dim],
            dx_prev: vec![0.0; dim],
            t_prev: None,
        })
    }

    pub fn config(&self) -> &OneEuroConfig {
        &self.config
    }

    pub fn dim(&self) -> usize {
        self.x_prev.len()
    }

    /// Forgets the history: the next sample passes through unchanged.
    pub fn reset(&mut self) {
        self.t_prev = None;
        self.x_prev.iter_mut().for_each(|v| *v = 0.0);
        self.dx_prev.iter_mut().for_each(|v| *v = 0.0);
    }

    /// Whether a sample has been seen since construction or the last [`Self::reset`].
    pub fn is_primed(&self) -> bool {
        self.t_prev.is_some()
    }

    /// The last filtered value (zeros before the first sample).
    pub fn last(&self) -> &[f64] {
        &self.x_prev
    }

    /// Filters `x`, taken at time `t` (seconds), in place.
    ///
    /// The first sample after construction or [`Self::reset`] passes through unchanged (the
    /// reference initialises its filter with the first command). A sample at the same time as the
    /// previous one (`dt = 0`) cannot be differentiated: it leaves the state alone and returns the
    /// previous output, so calling twice in one tick is harmless. Time going backwards, a length
    /// mismatch or a non-finite value is an error and leaves the state and `x` untouched.
    pub fn apply(&mut self, t: f64, x: &mut [f32]) -> Result<(), TeleopError> {
        if x.len() != self.x_prev.len() {
            return Err(TeleopError::Input {
                input: "filter sample".into(),
                message: format!("expected {} values, got {}", self.x_prev.len(), x.len()),
            });
        }
        if !t.is_finite() {
            return Err(TeleopError::Input {
                input: "filter time".into(),
                message: format!("must be finite, got {t}"),
            });
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(TeleopError::Input {
                input: "filter sample".into(),
                message: format!("value {i} is not finite ({})", x[i]),
            });
        }
        let Some(t_prev) = self.t_prev else {
            for (p, v) in self.x_prev.iter_mut().zip(x.iter()) {
                *p = f64::from(*v);
            }
            self.dx_prev.iter_mut().for_each(|v| *v = 0.0);
            self.t_prev = Some(t);
            return Ok(());
        };
        let dt = t - t_prev;
        if dt < 0.0 {
            return Err(TeleopError::Input {
                input: "filter time".into(),
                message: format!("time went backwards from {t_prev} s to {t} s"),
            });
        }
        if dt == 0.0 {
            for (v, p) in x.iter_mut().zip(&self.x_prev) {
                *v = *p as f32;
            }
            return Ok(());
        }
        let a_d = smoothing_factor(dt, self.config.d_cutoff);
        for ((v, xp), dxp) in x.iter_mut().zip(&mut self.x_prev).zip(&mut self.dx_prev) {
            let raw = f64::from(*v);
            let dx = (raw - *xp) / dt;
            let dx_hat = a_d * dx + (1.0 - a_d) * *dxp;
            let cutoff = self.config.min_cutoff + self.config.beta * dx_hat.abs();
            let a = smoothing_factor(dt, cutoff);
            let x_hat = a * raw + (1.0 - a) * *xp;
            *xp = x_hat;
            *dxp = dx_hat;
            *v = x_hat as f32;
        }
        self.t_prev = Some(t);
        Ok(())
    }
}
