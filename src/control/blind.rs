//! The blind control: an agent whose camera observations are frozen at the first frame it is
//! shown. It still reads the live joint state, so what it achieves is what the task gives away
//! without vision (the negative control of every table: a policy that ignores where the cup is).
//!
//! Evaluation shows it the first frame of *another* episode of the same scene (a decoy seed:
//! the same table, robot and object, placed independently), through
//! [`Rollout::show`](crate::rollout::Rollout::show), before the episode starts. Frozen at its own
//! episode's first frame it would see where the first round's object stands and solve that round
//! by sight: a third of the rounds of a three-round episode, credited to "no vision".

use super::Agent;
use crate::hardware::{Controller, ControllerError, JointState};
use crate::policy::PolicyInputs;
use crate::record::RgbImage;
use crate::sim::task::Task;
use crate::sim::Simulator;

pub struct Blind<A> {
    inner: A,
    first: Option<(Vec<[f32; 3]>, Option<RgbImage>)>,
}

impl<A: Agent> Blind<A> {
    pub fn new(inner: A) -> Self {
        Self { inner, first: None }
    }

    pub fn inner(&self) -> &A {
        &self.inner
    }
}

impl<A: Agent> Controller for Blind<A> {
    fn reset(&mut self, state: &JointState) {
        // The frozen frame outlives the reset: it may have been shown before the episode began.
        // A new episode takes a new `Blind`.
        self.inner.reset(state);
    }

    fn act(
        &mut self,
        tick: u64,
        time: f64,
        state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        // The frozen frame stands in for every later one the inner agent asks for.
        if let (Some(_), Some((points, image))) = (self.inner.wants(), &self.first) {
            self.inner.see(points.clone(), image.clone());
        }
        self.inner.act(tick, time, state)
    }
}

impl<A: Agent> Agent for Blind<A> {
    fn wants(&self) -> Option<PolicyInputs> {
        // Only the first frame is ever looked at; later ones are replaced by it.
        match &self.first {
            None => self.inner.wants(),
            Some(_) => None,
        }
    }

    fn see(&mut self, points: Vec<[f32; 3]>, image: Option<RgbImage>) {
        self.first = Some((points.clone(), image.clone()));
        self.inner.see(points, image);
    }

    fn wants_ground_truth(&self) -> bool {
        self.inner.wants_ground_truth()
    }

    fn perceive(
        &mut self,
        sim: &Simulator,
        task: Option<&dyn Task>,
    ) -> Result<(), ControllerError> {
        self.inner.perceive(sim, task)
    }
}
