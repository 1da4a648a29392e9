//! Open-loop replay of a recorded episode's actions: the control that shows how much closed-loop
//! feedback matters (the same actions, with the perception and the scene instance the replay
//! meets). It sees nothing; after the last recorded action it holds that action.

use std::path::Path;

use super::Agent;
use crate::hardware::{Controller, ControllerError, JointState};
use crate::record::RecordError;
use crate::robot::JointLayout;

#[derive(Clone, Debug)]
pub struct ReplayController {
    actions: Vec<Vec<f32>>,
    state_layout: JointLayout,
    action_layout: JointLayout,
    next: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("{file}: {message}")]
    Layout { file: String, message: String },
}

impl ReplayController {
    /// Replays `actions` (in `action_layout`), commanding the channels they do not cover to zero
    /// as the demonstrations did.
    pub fn new(
        actions: Vec<Vec<f32>>,
        state_layout: JointLayout,
        action_layout: JointLayout,
    ) -> Self {
        Self {
            actions,
            state_layout,
            action_layout,
            next: 0,
        }
    }

    /// The actions of a recorded episode (demonstration or evaluation), checked against
    /// `action_layout` by channel name.
    pub fn load_actions(
        path: &Path,
        action_layout: &JointLayout,
    ) -> Result<Vec<Vec<f32>>, ReplayError> {
        let (meta, frames) = crate::record::read_episode(path)?;
        let bad = |message: String| ReplayError::Layout {
            file: path.display().to_string(),
            message,
        };
        let ours = action_layout.names();
        if meta.action_names != ours {
            return Err(bad(format!(
                "its action channels {:?} are not the robot's {:?}",
                meta.action_names, ours
            )));
        }
        if frames.is_empty() {
            return Err(bad("it holds no frames".into()));
        }
        if let Some(f) = frames.iter().find(|f| f.action.len() != ours.len()) {
            return Err(bad(format!(
                "tick {} has {} action values; the layout has {}",
                f.tick,
                f.action.len(),
                ours.len()
            )));
        }
        Ok(frames.into_iter().map(|f| f.action).collect())
    }
}

impl Controller for ReplayController {
    fn reset(&mut self, _state: &JointState) {
        self.next = 0;
    }

    fn act(
        &mut self,
        _tick: u64,
        _time: f64,
        _state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        let i = self.next.min(self.actions.len().saturating_sub(1));
        let action = self
            .actions
            .get(i)
            .ok_or(ControllerError::Missing("nothing to replay"))?;
        self.next += 1;
        let mut targets = vec![0.0f32; self.state_layout.len()];
        self.action_layout
            .scatter_into(action, &self.state_layout, &mut targets);
        Ok(targets)
    }
}

impl Agent for ReplayController {}
