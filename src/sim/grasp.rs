//! Grasp assist: how a closed Inspire hand holds an object.
//!
//! Rapier with one solver iteration (the speed recipe) cannot hold an 80 g cup by finger friction
//! reliably: five 7 mm capsules on a 5-DoF arm whose wrist pitch and roll iDP3 never commands give
//! a grasp that depends on millimetre-level finger placement. The harness therefore uses the
//! common simulator rule of a "weld on closure": when a hand's *commanded* closure passes
//! [`GraspConfig::close_at`] while its grasp point lies within [`GraspConfig::capture_distance`]
//! of an object's surface, the object turns kinematic and follows the hand rigidly; when the
//! commanded closure falls below [`GraspConfig::release_at`], it turns dynamic again with the
//! hand's velocity. The fingers still move and collide physically, the rule never moves an object
//! the hand is not at, and it is deterministic. Task monitors read grasps from here.

use rapier3d::math::{Pose, Vector};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::robot::{LinkId, RobotError, RobotModel, Side};

/// Grasp-point offset in each hand's base link (`R_hand_base_link`; the left hand mirrors y): the
/// centre of a 7 cm cup in a power grasp, 6 cm in front of the palm (the palm faces +y on the
/// right hand) and 11 cm down the hand, between the finger roots and the thumb.
pub const GRASP_OFFSET_RIGHT: [f32; 3] = [0.0, 0.06, -0.11];

/// The grasp point offset of one hand in its base link frame.
pub fn grasp_offset(side: Side) -> Vector {
    let [x, y, z] = GRASP_OFFSET_RIGHT;
    match side {
        Side::Right => Vector::new(x, y, z),
        Side::Left => Vector::new(x, -y, z),
    }
}

/// The base link of one Inspire hand.
pub fn hand_link_name(side: Side) -> &'static str {
    match side {
        Side::Left => "L_hand_base_link",
        Side::Right => "R_hand_base_link",
    }
}

/// When a hand takes and lets go of an object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspConfig {
    /// Off: objects move only by contact forces.
    pub enabled: bool,
    /// Commanded closure (0 open, 1 closed) above which a hand takes an object.
    pub close_at: f32,
    /// Commanded closure below which a held object is let go.
    pub release_at: f32,
    /// Largest distance (m) from the grasp point to the object's surface at which it is taken
    /// (0 = the grasp point inside solid material). A cup is hollow: on its axis the grasp point
    /// is a wall's distance, 3 cm for the lab cup, from the nearest surface.
    pub capture_distance: f32,
    /// Whether a held object turns with the hand. Off (the default), it keeps the orientation it
    /// had when taken and only follows the grasp point, as a person keeps a cup level whatever
    /// their wrist does; the Pour task turns it on, since tipping the cup is the point.
    pub follow_rotation: bool,
}

impl Default for GraspConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            close_at: 0.3,
            release_at: 0.2,
            capture_distance: 0.04,
            follow_rotation: false,
        }
    }
}

impl GraspConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.close_at > 0.0 && self.close_at <= 1.0) {
            return Err(format!(
                "grasp.close_at = {} is not in (0, 1]",
                self.close_at
            ));
        }
        if !(self.release_at >= 0.0 && self.release_at < self.close_at) {
            return Err(format!(
                "grasp.release_at = {} is not in [0, close_at = {})",
                self.release_at, self.close_at
            ));
        }
        if !(self.capture_distance >= 0.0 && self.capture_distance < 0.2) {
            return Err(format!(
                "grasp.capture_distance = {} m is not in [0, 0.2)",
                self.capture_distance
            ));
        }
        Ok(())
    }
}

/// An object held by a hand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Held {
    pub object: usize,
    /// Object pose in the hand base link frame, fixed at the moment of capture.
    pub relative: Pose,
    /// World offset of the object's frame from the grasp point at capture (level carry).
    pub offset: Vector,
}

/// Per-hand grasp state.
#[derive(Clone, Debug)]
pub(crate) struct GraspState {
    pub config: GraspConfig,
    pub hands: [HandSlot; 2],
}

#[derive(Clone, Debug)]
pub(crate) struct HandSlot {
    pub side: Side,
    pub link: LinkId,
    /// The four finger joints (little, ring, middle, index) whose mean commanded opening is the
    /// hand's closure.
    pub fingers: [(usize, f32, f32); 4],
    pub held: Option<Held>,
}

impl GraspState {
    pub fn new(model: &RobotModel, config: GraspConfig) -> Result<Self, RobotError> {
        let slot = |side: Side| -> Result<HandSlot, RobotError> {
            let p = match side {
                Side::Left => "L_",
                Side::Right => "R_",
            };
            let mut fingers = [(0usize, 0.0f32, 1.0f32); 4];
            for (k, f) in ["pinky", "ring", "middle", "index"].iter().enumerate() {
                let j = model.require_joint(&format!("{p}{f}_proximal_joint"))?;
                let l = model.joints[j].limits.ok_or_else(|| RobotError::Invalid {
                    file: model.name.clone(),
                    item: model.joints[j].name.clone(),
                    message: "a finger joint needs limits".into(),
                })?;
                fingers[k] = (j, l.lower, l.upper);
            }
            Ok(HandSlot {
                side,
                link: model.require_link(hand_link_name(side))?,
                fingers,
                held: None,
            })
        };
        Ok(Self {
            config,
            hands: [slot(Side::Left)?, slot(Side::Right)?],
        })
    }
}

impl HandSlot {
    /// Closure (0 open, 1 closed) of joint targets `q`: the mean finger flexion over its range.
    pub fn closure(&self, q_target: impl Fn(usize) -> f32) -> f32 {
        let s: f32 = self
            .fingers
            .iter()
            .map(|&(j, lo, hi)| ((q_target(j) - lo) / (hi - lo)).clamp(0.0, 1.0))
            .sum();
        s / 4.0
    }
}

/// Distance from a world point to a collider's surface (0 inside) with the collider at `pose`.
pub(crate) fn distance_to(collider: &Collider, pose: Pose, point: Vector) -> f32 {
    collider.shape().distance_to_point(&pose, point, true)
}
