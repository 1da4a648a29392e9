//! The virtual human teleoperator and whole-upper-body retargeting.
//!
//! The operator (who decides: where to look, where the wrists go, when the hands close) is kept
//! apart from retargeting (how a human head, wrist and hand pose becomes the robot's joint
//! targets), so the same retargeting can later take real Apple Vision Pro streams.

pub use crate::robot::Side;

/// Errors from teleoperation and retargeting.
#[derive(Debug, thiserror::Error)]
pub enum TeleopError {
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotError),
    #[error("teleoperation configuration: field '{field}': {message}")]
    Config { field: String, message: String },
    #[error("retargeting input '{input}': {message}")]
    Input { input: String, message: String },
}

pub mod ik;
pub mod one_euro;
pub mod operator;
pub mod retarget;

pub use ik::{ArmIk, IkConfig, IkSolution};
pub use one_euro::{OneEuroConfig, OneEuroFilter};
pub use retarget::{
    HandRetarget, HandRetargetConfig, HeadRetargetConfig, HumanPose, RetargetConfig,
    RetargetOutput, Retargeter, UpperBodyCommand, UpperBodyRetarget,
};
