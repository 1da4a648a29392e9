//! A learned policy as a HAL controller, shared by evaluation and deployment so the simulated and
//! the real robot are driven by the same code: it plays its action chunk tick by tick, asks for a
//! new chunk when the queue runs out, and feeds the frames between chunks to `Policy::observe`, so
//! each call conditions on consecutive control ticks as the training windows did.

use std::collections::VecDeque;
use std::time::Instant;

use crate::hardware::{Controller, ControllerError, JointState};
use crate::policy::{Observation, Policy};
use crate::record::RgbImage;
use crate::robot::JointLayout;

/// What the state channels the action does not cover are commanded to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Uncommanded {
    /// Zero, as the demonstrations commanded them (evaluation replays their conditions).
    Zero,
    /// The position measured at start (deployment: never move a joint the policy does not drive).
    HoldStart,
}

pub struct PolicyController<'a> {
    pub policy: &'a mut dyn Policy,
    pub state_layout: JointLayout,
    pub action_layout: JointLayout,
    uncommanded: Uncommanded,
    queue: VecDeque<Vec<f32>>,
    /// This tick's observation (points, image), set by the caller when [`Self::needs_frame`].
    frame: Option<(Vec<[f32; 3]>, Option<RgbImage>)>,
    rest: Vec<f32>,
    last_action: Vec<f32>,
    calls: u64,
    ms_sum: f64,
    ms_max: f64,
}

impl<'a> PolicyController<'a> {
    pub fn new(
        policy: &'a mut dyn Policy,
        state_layout: JointLayout,
        action_layout: JointLayout,
        uncommanded: Uncommanded,
    ) -> Self {
        Self {
            policy,
            rest: vec![0.0; state_layout.len()],
            state_layout,
            action_layout,
            uncommanded,
            queue: VecDeque::new(),
            frame: None,
            last_action: Vec::new(),
            calls: 0,
            ms_sum: 0.0,
            ms_max: 0.0,
        }
    }

    /// Whether this tick's frame is needed: a chunk is due now or within the observation window.
    pub fn needs_frame(&self) -> bool {
        self.queue.len() < self.policy.n_obs_steps()
    }

    /// The observation of the coming tick.
    pub fn set_frame(&mut self, points: Vec<[f32; 3]>, image: Option<RgbImage>) {
        self.frame = Some((points, image));
    }

    /// Policy calls so far, their mean and longest wall time (ms).
    pub fn calls(&self) -> u64 {
        self.calls
    }

    pub fn ms_mean(&self) -> f64 {
        self.ms_sum / self.calls.max(1) as f64
    }

    pub fn ms_max(&self) -> f64 {
        self.ms_max
    }

    /// The action of the last tick, in the action layout.
    pub fn last_action(&self) -> &[f32] {
        &self.last_action
    }
}

impl Controller for PolicyController<'_> {
    fn reset(&mut self, state: &JointState) {
        self.policy.reset();
        self.queue.clear();
        self.rest = match self.uncommanded {
            Uncommanded::Zero => vec![0.0; self.state_layout.len()],
            Uncommanded::HoldStart => state.positions.clone(),
        };
    }

    fn act(
        &mut self,
        _tick: u64,
        _time: f64,
        state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        let frame = self.frame.take();
        if self.queue.is_empty() {
            let (points, image) = frame.ok_or(ControllerError::Missing(
                "no camera frame for a policy call",
            ))?;
            let obs = Observation {
                points,
                state: state.positions.clone(),
                image,
            };
            let t0 = Instant::now();
            let chunk = self.policy.act(&obs).map_err(ControllerError::failed)?;
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            self.calls += 1;
            self.ms_sum += ms;
            self.ms_max = self.ms_max.max(ms);
            if chunk.is_empty() {
                return Err(ControllerError::Output(
                    "the policy returned an empty action chunk".into(),
                ));
            }
            if let Some(a) = chunk.iter().find(|a| a.len() != self.action_layout.len()) {
                return Err(ControllerError::Output(format!(
                    "the policy emits {}-d actions; the action layout has {}",
                    a.len(),
                    self.action_layout.len()
                )));
            }
            self.queue.extend(chunk);
        } else if let Some((points, image)) = frame {
            self.policy
                .observe(&Observation {
                    points,
                    state: state.positions.clone(),
                    image,
                })
                .map_err(ControllerError::failed)?;
        }
        let action = self
            .queue
            .pop_front()
            .ok_or(ControllerError::Missing("empty action queue"))?;
        let mut targets = self.rest.clone();
        self.action_layout
            .scatter_into(&action, &self.state_layout, &mut targets);
        self.last_action = action;
        Ok(targets)
    }
}

impl super::Agent for PolicyController<'_> {
    fn wants(&self) -> Option<crate::policy::PolicyInputs> {
        self.needs_frame().then(|| self.policy.inputs())
    }

    fn see(&mut self, points: Vec<[f32; 3]>, image: Option<RgbImage>) {
        self.set_frame(points, image);
    }
}
