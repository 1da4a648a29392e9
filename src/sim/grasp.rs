//! How a closed Inspire hand holds an object: one grasp model for every task, read by
//! demonstrations, evaluation and deployment alike.
//!
//! Rapier with one solver iteration (the speed recipe) cannot hold an 80 g cup by finger friction
//! reliably: five 7 mm capsules on a 5-DoF arm whose wrist pitch and roll iDP3 never commands give
//! a grasp that depends on millimetre-level finger placement. The harness therefore assists a
//! grasp, but only one a hand really makes:
//! - **Taking** needs contact: during [`GraspConfig::close_window`] seconds after the hand's
//!   *commanded* closure rises through [`GraspConfig::close_at`], an object is taken once the
//!   thumb and at least one finger touch it (Rapier's contact graph) with the grasp point within
//!   [`GraspConfig::capture_distance`] of its surface. A hand that closed before it arrived, or
//!   that hovers half-closed, takes nothing; Pour's particles never touch the hand and are never
//!   taken.
//! - **Holding** is a force-limited attachment, not a weld: the object stays a dynamic body
//!   driven each step toward its pose in the hand (taken at the moment of capture, so it turns
//!   with the wrist in every task) by at most [`GraspConfig::hold_force`] and
//!   [`GraspConfig::hold_torque`], the Inspire RH56's grip, pulled back over
//!   [`GraspConfig::hold_response`] (the fingers' compliance). It still collides with the world:
//!   pressed into the table it stops there. When contact or load holds it back by more than
//!   [`GraspConfig::slip_distance`], it slides in the fingers (its place in the hand is taken
//!   anew), and when the grasp point has slid off it by more than the capture distance it slips
//!   out; when it is twisted by more than [`GraspConfig::slip_angle`] it pivots in the grasp, so
//!   a tilted cup pressed onto the table rights itself as it would between real fingers.
//! - **Letting go**: the commanded closure falls below [`GraspConfig::release_at`]. A released
//!   object keeps the motion it shared with the hand (not the attachment's corrections) and
//!   touches the robot again once it is clear of the hand.
//!
//! With `enabled = false` there is no assist at all: objects move only by the fingers' contact
//! and friction (the friction-only mode). The rules are deterministic. Task monitors read grasps
//! from here.

use crate::util::InvalidConfig;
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

/// When a hand takes and lets go of an object, and how firmly it holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspConfig {
    /// Off: no assist; objects move only by contact forces and friction (friction-only mode).
    pub enabled: bool,
    /// Commanded closure (0 open, 1 closed) the hand must rise through to take an object.
    pub close_at: f32,
    /// Commanded closure below which a held object is let go.
    pub release_at: f32,
    /// Largest distance (m) from the grasp point to the object's surface at which it is taken
    /// (0 = the grasp point inside solid material). A cup is hollow: on its axis the grasp point
    /// is a wall's distance, 3 cm for the lab cup, from the nearest surface.
    pub capture_distance: f32,
    /// Seconds after the closure rose through `close_at` during which the closing fingers may
    /// take an object they touch; later, the hand is closed and sweeping, and takes nothing.
    pub close_window: f64,
    /// Whether the thumb and a finger must touch the object to take it (off: the grasp point's
    /// distance alone decides, the old weld-on-closure rule, kept for comparison).
    pub require_contact: bool,
    /// Largest force (N) the grasp applies to keep the object in the hand. The RH56's rated grip
    /// is 10 N per finger and 15 N at the thumb; with a friction coefficient near 0.5 that holds
    /// about 25 N against slipping.
    pub hold_force: f32,
    /// Largest torque (N m) the grasp applies against twisting: a few newtons of grip at the ~3 cm
    /// lever of the contacts, enough to carry a 0.3 kg bottle tilted by 20 degrees, not enough to
    /// keep a cup tilted that is pressed onto the table by its rim.
    pub hold_torque: f32,
    /// Time (s) over which the grasp pulls a displaced object back to its place in the hand (the
    /// fingers' compliance); 0 = within one physics step, a rigid pull. Measured (operator through
    /// evaluation, 3 episodes x 1000 ticks, seed 0; 2026-12-17): at the default 0.05 s the operator
    /// places 68 of 69 Pick&Place rounds over the seven Pick&Place scenes, and the tall
    /// `lab_bottle` 29-30 of 30 over 9 episodes, where the rigid pull placed it in 18 of 29 (it
    /// fights the table's contact while the bottle is taken or set down and throws it flat in the
    /// hand); Pour scores 0.78-1.00 per scene, Wipe 0.78. The frozen-sight operator, shown a decoy
    /// episode's first frame, places 12 of 48 rounds with it and 10 of 47 rigid: compliance does
    /// not forgive a grasp aimed where the object is not.
    pub hold_response: f32,
    /// The object slides in the fingers when held back from its place in the hand by more than
    /// this (m).
    pub slip_distance: f32,
    /// The object pivots in the grasp when twisted from its place in the hand by more than this (rad).
    pub slip_angle: f32,
}

impl Default for GraspConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            close_at: 0.3,
            release_at: 0.2,
            capture_distance: 0.04,
            close_window: 1.0,
            require_contact: true,
            hold_force: 25.0,
            hold_torque: 0.3,
            hold_response: 0.05,
            slip_distance: 0.01,
            slip_angle: 0.5,
        }
    }
}

impl GraspConfig {
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |field, value: f32, reason: String| {
            Err(InvalidConfig::new(field, value, reason).within("grasp"))
        };
        if !(self.close_at > 0.0 && self.close_at <= 1.0) {
            return bad("close_at", self.close_at, "must lie in (0, 1]".into());
        }
        if !(self.release_at >= 0.0 && self.release_at < self.close_at) {
            return bad(
                "release_at",
                self.release_at,
                format!("must lie in [0, close_at = {})", self.close_at),
            );
        }
        if !(self.capture_distance >= 0.0 && self.capture_distance < 0.2) {
            return bad(
                "capture_distance",
                self.capture_distance,
                "must lie in [0, 0.2) m".into(),
            );
        }
        if !(self.close_window > 0.0 && self.close_window.is_finite()) {
            return Err(InvalidConfig::new(
                "close_window",
                self.close_window,
                "must be a positive time (s)",
            )
            .within("grasp"));
        }
        for (name, v) in [
            ("hold_force", self.hold_force),
            ("hold_torque", self.hold_torque),
            ("slip_distance", self.slip_distance),
            ("slip_angle", self.slip_angle),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(name, v, "must be a positive number".into());
            }
        }
        if !(self.hold_response >= 0.0 && self.hold_response.is_finite()) {
            return bad(
                "hold_response",
                self.hold_response,
                "must be a time >= 0 (s)".into(),
            );
        }
        Ok(())
    }
}

/// An object held by a hand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Held {
    pub object: usize,
    /// The hand's capture count when it took the object: a new grasp is a new number, also when
    /// the same object is taken again between two looks.
    pub capture: u32,
    /// Object pose in the hand base link frame: fixed at capture, taken anew when it pivots.
    pub relative: Pose,
}

/// Per-hand grasp state.
#[derive(Clone, Debug)]
pub(crate) struct GraspState {
    pub config: GraspConfig,
    pub hands: [HandSlot; 2],
    /// Released objects that do not touch the robot yet: (object, hand) until clear of that hand.
    pub releasing: Vec<(usize, Side)>,
}

#[derive(Clone, Debug)]
pub(crate) struct HandSlot {
    pub side: Side,
    pub link: LinkId,
    /// The four finger joints (little, ring, middle, index) whose mean commanded opening is the
    /// hand's closure.
    pub fingers: [(usize, f32, f32); 4],
    /// The links of the thumb and of the four fingers (what must touch an object to take it).
    pub thumb_links: Vec<LinkId>,
    pub finger_links: Vec<LinkId>,
    /// When the commanded closure last rose through `close_at` (None while open).
    pub closed_since: Option<f64>,
    /// Objects taken so far.
    pub captures: u32,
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
            let links = |names: &[&str]| -> Result<Vec<LinkId>, RobotError> {
                names
                    .iter()
                    .map(|n| model.require_link(&format!("{p}{n}")))
                    .collect()
            };
            Ok(HandSlot {
                side,
                link: model.require_link(hand_link_name(side))?,
                fingers,
                thumb_links: links(&[
                    "thumb_proximal_base",
                    "thumb_proximal",
                    "thumb_intermediate",
                    "thumb_distal",
                ])?,
                finger_links: links(&[
                    "index_proximal",
                    "index_intermediate",
                    "middle_proximal",
                    "middle_intermediate",
                    "ring_proximal",
                    "ring_intermediate",
                    "pinky_proximal",
                    "pinky_intermediate",
                ])?,
                closed_since: None,
                captures: 0,
                held: None,
            })
        };
        Ok(Self {
            config,
            hands: [slot(Side::Left)?, slot(Side::Right)?],
            releasing: Vec::new(),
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
