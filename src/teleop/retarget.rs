//! Whole-upper-body retargeting: a human head pose, two tool-point targets and two hand closures
//! become the 25-d iDP3 action, as iDP3's teleoperation (`teleop-zenoh/retarget.py` and the main
//! loop) does it.
//!
//! * Head → waist pitch, head pitch, head yaw ([`UpperBodyRetarget`]).
//! * Tool targets → five joints per arm ([`ArmIk`]).
//! * Hand closure → six Inspire opening values per hand ([`HandRetarget`]).
//! * The 13 body channels pass through a One-Euro filter on the caller's simulated time; the
//!   hands are not filtered (as in the reference).
//!
//! ## Frames
//!
//! The reference works in a Vision-Pro frame converted to z-up with x to the operator's right and
//! y forward (`T_robot_vr` maps it to the robot: robot x = VR y, robot y = −VR x). It reads
//! `as_euler('xyz')` (extrinsic x, then y, then z), takes `pitch` about the right-pointing x axis
//! (positive = looking up), `yaw` about z, and computes
//! `waist_pitch = atan2(forward offset, height − 1.70·0.530)`, `head_pitch = −pitch − waist_pitch`,
//! `head_yaw = yaw`, then clips all three to ±π/6.
//!
//! Here everything is in the robot's convention, x forward, y left, z up. The head pose is given
//! in the robot's **base frame** (`base_link`, the pelvis: it rides the cart lift but does not lean
//! with the waist, so the operator's lean shows up in it). The reference's extrinsic x-y-z order
//! about (right, forward, up) becomes extrinsic y-x-z about our (left, forward, up) axes:
//! `R = Rz(yaw) · Rx(roll) · Ry(pitch)`, with `pitch` positive looking *down* (rotation about +y
//! turns +x towards −z), which is the reference's `−pitch`. The robot's waist-pitch and head-pitch
//! joints turn about +y as well, so positive values lean forward and look down, and the head's
//! total pitch is their sum. Hence
//!
//! * `waist_pitch = atan2(dx, dz)`, `d = head position − waist pivot` (default pivot: the
//!   waist-pitch joint at the zero pose; the reference's pivot is the human hip, 0.53 of a 1.70 m
//!   body, and only the ratio matters);
//! * `head_pitch = pitch − waist_pitch` (so the camera keeps the human's gaze pitch; computed from
//!   the unclipped waist pitch, as the reference does);
//! * `head_yaw = yaw`;
//!
//! each clipped to ±`clip` (π/6) and to the URDF limits. Roll is ignored. Note that the robot's
//! camera is mounted pitched down 0.55 rad on the head, so head pitch 0 already looks at the
//! table.
//!
//! Tool targets are world-frame poses of the [`ArmIk`] tool frame. The arm IK sees the trunk as
//! it will be once this tick's (filtered) waist command is reached: the reference likewise rotates
//! the wrist targets by the commanded waist pitch.

use rapier3d::math::{Pose, Rotation, Vector};
use serde::{Deserialize, Serialize};

use super::ik::{ArmIk, IkConfig, IkSolution, ARM_JOINTS};
use super::one_euro::{OneEuroConfig, OneEuroFilter};
use super::{Side, TeleopError};
use crate::robot::layout::ACTION_CHANNELS;
use crate::robot::{JointId, JointLayout, LinkId, RobotModel};

/// Splits a rotation into `R = Rz(yaw) · Rx(roll) · Ry(pitch)` (robot axes: pitch about +y,
/// positive looking down; roll about +x; yaw about +z, positive looking left). Returns
/// `(pitch, roll, yaw)`. This is the reference's `as_euler('xyz')` moved into robot axes.
pub fn head_angles(rotation: Rotation) -> (f32, f32, f32) {
    let m = rapier3d::math::Matrix::from_quat(rotation.normalize());
    // Column-major: m.col(c)[r] is element (r, c).
    let e = |r: usize, c: usize| m.col(c)[r];
    let roll = e(2, 1).clamp(-1.0, 1.0).asin();
    let pitch = (-e(2, 0)).atan2(e(2, 2));
    let yaw = (-e(0, 1)).atan2(e(1, 1));
    (pitch, roll, yaw)
}

/// Head retargeting parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeadRetargetConfig {
    /// The point the lean is measured about, in the base frame; absent = the waist-pitch joint at
    /// the zero pose.
    pub waist_pivot: Option<[f32; 3]>,
    /// Symmetric clip (rad) on waist pitch, head pitch and head yaw. iDP3: π/6.
    pub clip: f32,
}

impl Default for HeadRetargetConfig {
    fn default() -> Self {
        Self {
            waist_pivot: None,
            clip: std::f32::consts::FRAC_PI_6,
        }
    }
}

/// Waist and head joint targets (rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpperBodyCommand {
    pub waist_pitch: f32,
    pub head_pitch: f32,
    pub head_yaw: f32,
}

/// Human head pose (base frame) → waist pitch, head pitch, head yaw.
#[derive(Clone, Debug)]
pub struct UpperBodyRetarget {
    config: HeadRetargetConfig,
    pivot: Vector,
    base_link: LinkId,
    /// (lower, upper) for waist pitch, head pitch, head yaw: ±clip ∩ URDF.
    limits: [(f32, f32); 3],
    joints: [JointId; 3],
}

impl UpperBodyRetarget {
    pub fn new(model: &RobotModel, config: HeadRetargetConfig) -> Result<Self, TeleopError> {
        if !(config.clip > 0.0 && config.clip.is_finite()) {
            return Err(TeleopError::Config {
                field: "head.clip".into(),
                message: format!("must be positive and finite, got {}", config.clip),
            });
        }
        let waist_yaw = model.require_joint("waist_yaw_joint")?;
        let joints = [
            model.require_joint("waist_pitch_joint")?,
            model.require_joint("head_pitch_joint")?,
            model.require_joint("head_yaw_joint")?,
        ];
        let base_link = model.joints[waist_yaw].parent;
        let pivot = match config.waist_pivot {
            Some(p) => {
                if p.iter().any(|v| !v.is_finite()) {
                    return Err(TeleopError::Config {
                        field: "head.waist_pivot".into(),
                        message: "is not finite".into(),
                    });
                }
                Vector::from(p)
            }
            None => {
                let poses =
                    model.forward_kinematics(Pose::IDENTITY, &vec![0.0; model.joints.len()]);
                let pitch_link = model.joints[joints[0]].child;
                poses[base_link].inverse_transform_point(poses[pitch_link].translation)
            }
        };
        let mut limits = [(0.0f32, 0.0f32); 3];
        for (l, &j) in limits.iter_mut().zip(&joints) {
            let (lo, hi) = model.joints[j]
                .limits
                .map_or((f32::NEG_INFINITY, f32::INFINITY), |l| (l.lower, l.upper));
            *l = ((-config.clip).max(lo), config.clip.min(hi));
            if !(l.0 <= l.1) {
                return Err(TeleopError::Config {
                    field: "head.clip".into(),
                    message: format!(
                        "±{} leaves no range within the limits of '{}'",
                        config.clip, model.joints[j].name
                    ),
                });
            }
        }
        Ok(Self {
            config,
            pivot,
            base_link,
            limits,
            joints,
        })
    }

    pub fn config(&self) -> &HeadRetargetConfig {
        &self.config
    }

    /// The lean pivot in the base frame.
    pub fn pivot(&self) -> Vector {
        self.pivot
    }

    /// The link whose frame the head pose is expressed in (`base_link`).
    pub fn base_link(&self) -> LinkId {
        self.base_link
    }

    /// URDF ids of waist pitch, head pitch, head yaw.
    pub fn joint_ids(&self) -> [JointId; 3] {
        self.joints
    }

    /// The (lower, upper) clip of waist pitch, head pitch and head yaw.
    pub fn limits(&self) -> [(f32, f32); 3] {
        self.limits
    }

    /// Retargets a head pose given in the base frame (see the module docs for the formulas).
    pub fn solve(&self, head: &Pose) -> Result<UpperBodyCommand, TeleopError> {
        if !head.is_finite() || !(head.rotation.length() > 1e-6) {
            return Err(TeleopError::Input {
                input: "head".into(),
                message: "pose is not finite or has a zero rotation".into(),
            });
        }
        let (pitch, _roll, yaw) = head_angles(head.rotation);
        let d = head.translation - self.pivot;
        let waist = d.x.atan2(d.z);
        let head_pitch = pitch - waist;
        let clip = |v: f32, (lo, hi): (f32, f32)| v.clamp(lo, hi);
        Ok(UpperBodyCommand {
            waist_pitch: clip(waist, self.limits[0]),
            head_pitch: clip(head_pitch, self.limits[1]),
            head_yaw: clip(yaw, self.limits[2]),
        })
    }
}

/// Hand retargeting parameters: the opening values at full closure, in the Inspire register order
/// `[little, ring, middle, index, thumb_bend, thumb_rotation]` (1 = open, 0 = closed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandRetargetConfig {
    /// Power grasp at closure 1: everything shut, thumb rotated fully into opposition.
    pub power_closed: [f32; 6],
    /// Pinch at closure 1: index and thumb meet, the other three fingers stay open. Thumb
    /// rotation 0.15 is the reference's pinch-mode rotation (150/1000), bend 0.5 and index 0.5
    /// put the finger tips within about 5 mm in URDF forward kinematics.
    pub pinch_closed: [f32; 6],
    /// Closure at which the thumb rotation reaches its closed value. The thumb must swing into
    /// opposition before the fingers meet the object, or it folds onto the side of it.
    pub thumb_rotation_lead: f32,
}

impl Default for HandRetargetConfig {
    fn default() -> Self {
        Self {
            power_closed: [0.0; 6],
            pinch_closed: [1.0, 1.0, 1.0, 0.5, 0.5, 0.15],
            thumb_rotation_lead: 0.25,
        }
    }
}

/// Index of thumb rotation in the register order.
const THUMB_ROTATION: usize = 5;

/// Closure (0 open … 1 closed) and grasp type → six Inspire opening values.
///
/// iDP3 measures finger angles on the tracked human hand; a scripted operator has no such hand, so
/// this maps one closure value onto the six DoF: every channel moves linearly from 1 (open) to its
/// closed value, except the thumb rotation, which completes by `thumb_rotation_lead`.
#[derive(Clone, Debug)]
pub struct HandRetarget {
    config: HandRetargetConfig,
}

impl HandRetarget {
    pub fn new(config: HandRetargetConfig) -> Result<Self, TeleopError> {
        for (field, v) in [
            ("hand.power_closed", &config.power_closed),
            ("hand.pinch_closed", &config.pinch_closed),
        ] {
            if let Some(i) = v.iter().position(|x| !(0.0..=1.0).contains(x)) {
                return Err(TeleopError::Config {
                    field: field.into(),
                    message: format!("entry {i} must lie in [0, 1], got {}", v[i]),
                });
            }
        }
        if !(0.0..=1.0).contains(&config.thumb_rotation_lead) {
            return Err(TeleopError::Config {
                field: "hand.thumb_rotation_lead".into(),
                message: format!("must lie in [0, 1], got {}", config.thumb_rotation_lead),
            });
        }
        Ok(Self { config })
    }

    pub fn config(&self) -> &HandRetargetConfig {
        &self.config
    }

    /// Opening values `[little, ring, middle, index, thumb_bend, thumb_rotation]` for `closure`
    /// (clamped to [0, 1]; NaN is an error). `pinch` selects the pinch targets instead of the
    /// power grasp.
    pub fn opening(&self, closure: f32, pinch: bool) -> Result<[f32; 6], TeleopError> {
        if !closure.is_finite() {
            return Err(TeleopError::Input {
                input: "hand closure".into(),
                message: format!("must be finite, got {closure}"),
            });
        }
        let c = closure.clamp(0.0, 1.0);
        let closed = if pinch {
            &self.config.pinch_closed
        } else {
            &self.config.power_closed
        };
        let lead = self.config.thumb_rotation_lead;
        let mut out = [1.0f32; 6];
        for (k, o) in out.iter_mut().enumerate() {
            let s = if k == THUMB_ROTATION {
                if lead > 0.0 {
                    (c / lead).min(1.0)
                } else if c > 0.0 {
                    1.0
                } else {
                    0.0
                }
            } else {
                c
            };
            *o = 1.0 - s * (1.0 - closed[k]);
        }
        Ok(out)
    }
}

/// Everything the retargeter needs to know about the operator at one tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HumanPose {
    /// Head pose in the robot's base frame (`base_link`; see the module docs).
    pub head: Pose,
    /// World-frame target of the left [`ArmIk`] tool frame.
    pub left_wrist: Pose,
    /// World-frame target of the right [`ArmIk`] tool frame.
    pub right_wrist: Pose,
    /// Left hand closure, 0 open … 1 closed.
    pub left_closure: f32,
    /// Right hand closure, 0 open … 1 closed.
    pub right_closure: f32,
    /// Left hand pinches (index–thumb) instead of a power grasp.
    pub left_pinch: bool,
    /// Right hand pinches instead of a power grasp.
    pub right_pinch: bool,
}

/// All retargeting parameters.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetargetConfig {
    /// Arm IK, shared by both arms (the bounds default per side).
    pub ik: IkConfig,
    pub head: HeadRetargetConfig,
    pub hand: HandRetargetConfig,
    /// One-Euro filter on the 13 body channels.
    pub filter: OneEuroConfig,
}

/// One retargeted tick.
#[derive(Clone, Debug, PartialEq)]
pub struct RetargetOutput {
    /// The 25-d action in [`ACTION_CHANNELS`] order: filtered body, unfiltered hands.
    pub action: [f32; 25],
    /// The same before filtering.
    pub raw: [f32; 25],
    /// Head retargeting before filtering.
    pub upper_body: UpperBodyCommand,
    pub left_ik: IkSolution,
    pub right_ik: IkSolution,
}

/// Head, arm and hand retargeting plus filtering: [`HumanPose`] → 25-d action. Deterministic: the
/// output depends only on the inputs and the state built from earlier calls.
#[derive(Clone, Debug)]
pub struct Retargeter {
    upper: UpperBodyRetarget,
    left: ArmIk,
    right: ArmIk,
    hand: HandRetarget,
    /// Filters waist pitch, head pitch, head yaw.
    head_filter: OneEuroFilter,
    /// Filters the ten arm channels (left five, right five). The One-Euro filter is elementwise,
    /// so two filters equal one over the 13 body channels; the split lets the arm IK use the
    /// filtered waist pitch of the same tick.
    arm_filter: OneEuroFilter,
    /// Action index of waist pitch, head pitch, head yaw.
    head_idx: [usize; 3],
    /// Action index of each arm's five joints, [left, right].
    arm_idx: [[usize; 5]; 2],
    /// Action index of each hand's six values, [left, right].
    hand_idx: [[usize; 6]; 2],
    n_joints: usize,
}

const HAND_DOF: [&str; 6] = [
    "little",
    "ring",
    "middle",
    "index",
    "thumb_bend",
    "thumb_rotation",
];

impl Retargeter {
    pub fn new(model: &RobotModel, config: RetargetConfig) -> Result<Self, TeleopError> {
        let layout = JointLayout::action25(model)?;
        let idx = |name: String| -> Result<usize, TeleopError> {
            layout.index_of(&name).ok_or_else(|| TeleopError::Config {
                field: "action layout".into(),
                message: format!("has no channel '{name}'"),
            })
        };
        let head_idx = [
            idx("waist_pitch".into())?,
            idx("head_pitch".into())?,
            idx("head_yaw".into())?,
        ];
        let mut arm_idx = [[0usize; 5]; 2];
        let mut hand_idx = [[0usize; 6]; 2];
        for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
            for (k, j) in ARM_JOINTS.iter().enumerate() {
                arm_idx[s][k] = idx(format!("{}_{j}", side.name()))?;
            }
            for (k, d) in HAND_DOF.iter().enumerate() {
                hand_idx[s][k] = idx(format!("{}_hand_{d}", side.name()))?;
            }
        }
        debug_assert_eq!(layout.len(), ACTION_CHANNELS.len());
        Ok(Self {
            upper: UpperBodyRetarget::new(model, config.head.clone())?,
            left: ArmIk::new(model, Side::Left, config.ik.clone())?,
            right: ArmIk::new(model, Side::Right, config.ik.clone())?,
            hand: HandRetarget::new(config.hand.clone())?,
            head_filter: OneEuroFilter::new(config.filter, 3)?,
            arm_filter: OneEuroFilter::new(config.filter, 10)?,
            head_idx,
            arm_idx,
            hand_idx,
            n_joints: model.joints.len(),
        })
    }

    pub fn upper_body(&self) -> &UpperBodyRetarget {
        &self.upper
    }

    pub fn arm(&self, side: Side) -> &ArmIk {
        match side {
            Side::Left => &self.left,
            Side::Right => &self.right,
        }
    }

    pub fn arm_mut(&mut self, side: Side) -> &mut ArmIk {
        match side {
            Side::Left => &mut self.left,
            Side::Right => &mut self.right,
        }
    }

    pub fn hand(&self) -> &HandRetarget {
        &self.hand
    }

    /// Forgets filter history and previous IK solutions (a new episode).
    pub fn reset(&mut self) {
        self.head_filter.reset();
        self.arm_filter.reset();
        self.left.reset();
        self.right.reset();
    }

    /// World pose of the base frame the head pose is expressed in, for joint positions `q_full`.
    /// An operator with a world-frame head pose `h` passes `base.inverse() * h`.
    pub fn base_pose(
        &self,
        model: &RobotModel,
        q_full: &[f32],
        root_pose: Pose,
    ) -> Result<Pose, TeleopError> {
        if q_full.len() != model.joints.len() || q_full.iter().any(|v| !v.is_finite()) {
            return Err(TeleopError::Input {
                input: "q_full".into(),
                message: format!(
                    "expected {} finite joint positions, got {}",
                    model.joints.len(),
                    q_full.len()
                ),
            });
        }
        Ok(model.forward_kinematics(root_pose, q_full)[self.upper.base_link()])
    }

    /// Retargets one tick at simulated time `t` (seconds; must not decrease between calls).
    ///
    /// `q_full` is the robot's current URDF-indexed joint positions, `root_pose` the world pose
    /// of the model root. On error nothing is changed (filters and IK warm starts keep their
    /// state), so the caller can hold the last action.
    pub fn step(
        &mut self,
        t: f64,
        human: &HumanPose,
        q_full: &[f32],
        root_pose: Pose,
    ) -> Result<RetargetOutput, TeleopError> {
        if q_full.len() != self.n_joints {
            return Err(TeleopError::Input {
                input: "q_full".into(),
                message: format!(
                    "expected {} joint positions, got {}",
                    self.n_joints,
                    q_full.len()
                ),
            });
        }
        let upper = self.upper.solve(&human.head)?;
        let hands = [
            self.hand.opening(human.left_closure, human.left_pinch)?,
            self.hand.opening(human.right_closure, human.right_pinch)?,
        ];
        // Work on copies so that a failure part-way leaves the state untouched.
        let mut head_filter = self.head_filter.clone();
        let mut arm_filter = self.arm_filter.clone();
        let mut left = self.left.clone();
        let mut right = self.right.clone();

        let mut raw = [0.0f32; 25];
        let mut head = [upper.waist_pitch, upper.head_pitch, upper.head_yaw];
        for (i, v) in self.head_idx.iter().zip(head) {
            raw[*i] = v;
        }
        head_filter.apply(t, &mut head)?;

        let mut q = q_full.to_vec();
        for (j, v) in self.upper.joint_ids().iter().zip(head) {
            q[*j] = v;
        }
        let left_ik = left.solve(&q, root_pose, &human.left_wrist)?;
        let right_ik = right.solve(&q, root_pose, &human.right_wrist)?;
        let mut arms = [0.0f32; 10];
        arms[..5].copy_from_slice(&left_ik.joints);
        arms[5..].copy_from_slice(&right_ik.joints);
        for (s, sol) in [left_ik, right_ik].iter().enumerate() {
            for (i, v) in self.arm_idx[s].iter().zip(sol.joints) {
                raw[*i] = v;
            }
        }
        arm_filter.apply(t, &mut arms)?;
        for (s, hand) in hands.iter().enumerate() {
            for (i, v) in self.hand_idx[s].iter().zip(hand) {
                raw[*i] = *v;
            }
        }

        let mut action = raw;
        for (i, v) in self.head_idx.iter().zip(head) {
            action[*i] = v;
        }
        for s in 0..2 {
            for (i, v) in self.arm_idx[s].iter().zip(&arms[5 * s..5 * s + 5]) {
                action[*i] = *v;
            }
        }
        self.head_filter = head_filter;
        self.arm_filter = arm_filter;
        self.left = left;
        self.right = right;
        Ok(RetargetOutput {
            action,
            raw,
            upper_body: upper,
            left_ik,
            right_ik,
        })
    }
}
