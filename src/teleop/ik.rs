//! Arm inverse kinematics for teleoperation, in the style of iDP3's `ArmRetarget`.
//!
//! iDP3 commands five joints per arm (shoulder pitch, roll, yaw, elbow pitch, wrist yaw) and holds
//! wrist roll and pitch at 0 (`use_wrist=False`). Its IK minimises, with SLSQP inside box bounds,
//! a sum of RelaxedIK "groove" losses `g(x) = −exp(−x²/(2c²)) + r·x⁴` (c = 0.2, r = 5) on
//!
//! * the position error of the hand (weight 60),
//! * the orientation error, the rotation angle between target and hand (weight 6: five joints
//!   cannot always meet a full 6-D pose, so orientation gives way to position),
//! * the joint step from the previous solution, with the three shoulder joints counted twice
//!   (weight 2): a smoothness term that keeps consecutive teleoperation frames close and picks,
//!   among equally good solutions, the one nearest the last.
//!
//! [`ArmIk`] minimises the same cost with a projected Levenberg–Marquardt method instead of
//! SLSQP: analytic Jacobians from the joint axes, the groove losses handled by iteratively
//! reweighted least squares (`g(|e|)` has gradient `g'(x)/x · Jᵀe`, and `g'(x)/x` is positive and
//! finite everywhere, so each term acts as a weighted quadratic whose weight follows the current
//! error), box bounds by an active set plus clamping, and every step accepted only if the true
//! cost drops. All arithmetic is f64; a warm-started solve takes a few tens of microseconds.
//!
//! The hand is represented by a *tool point*, the centre of a power grasp, fixed in the hand base
//! link (see [`DEFAULT_TOOL_OFFSET`]). Targets are world-frame poses of that tool frame, whose axes
//! are the hand base link's.

use rapier3d::math::glamx::{DQuat, DVec3};
use rapier3d::math::{Pose, Vector};
use serde::{Deserialize, Serialize};

use super::{Side, TeleopError};
use crate::robot::{JointId, JointKind, LinkId, RobotModel};

/// The five commanded arm joints, in action order (prefix with `left_`/`right_`, suffix `_joint`).
pub const ARM_JOINTS: [&str; 5] = [
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow_pitch",
    "wrist_yaw",
];

/// iDP3's arm IK bounds (`retarget.py`), left arm, in [`ARM_JOINTS`] order. They are tighter than
/// the URDF for the shoulder pitch (at most 0.6 rad backwards), the elbow (never hyper-extended:
/// upper bound 0) and the shoulder and wrist yaw (±2.0).
pub const REFERENCE_LOWER_LEFT: [f32; 5] = [-2.79, -0.30, -2.00, -2.05, -2.00];
pub const REFERENCE_UPPER_LEFT: [f32; 5] = [0.60, 2.90, 2.00, 0.0, 2.00];
/// iDP3's arm IK bounds, right arm (the shoulder roll is mirrored).
pub const REFERENCE_LOWER_RIGHT: [f32; 5] = [-2.79, -2.90, -2.00, -2.05, -2.00];
pub const REFERENCE_UPPER_RIGHT: [f32; 5] = [0.60, 0.30, 2.00, 0.0, 2.00];

/// The default tool point, in the hand base link frame, written as
/// `[x, palm-normal distance, z]`: the y component is measured *out of the palm*, which is +y of
/// `R_hand_base_link` and −y of `L_hand_base_link` (the Inspire fingers of both hands curl towards
/// the palm side, and the two hand frames are not mirrored).
///
/// Why this point: it is where the axis of a 7 cm cup sits when the hand holds it in a power
/// grasp. In the hand base frame the fingers point along −z (knuckle row at z ≈ −0.137, spread
/// along x from −0.026 to +0.032) and the palm box is 5 cm thick (surface at |y| = 0.025). A
/// 3.5 cm-radius cylinder lying against the palm therefore has its axis at |y| = 0.025 + 0.035 =
/// 0.06, and at z = −0.11 (a little above the knuckles) forward kinematics of the URDF shows the
/// finger tips reaching its surface at about half closure and the opposed thumb tip (rotation
/// fully in, bend about 0.6) touching it from the far side. x = 0 is the middle of the knuckle
/// row. The cup axis then runs along the hand's x (knuckle) axis, so an upright cup wants the
/// tool x axis vertical: thumb up, as people hold a cup.
pub const DEFAULT_TOOL_OFFSET: [f32; 3] = [0.0, 0.06, -0.11];

/// IK weights and limits. Defaults are iDP3's; every field is optional in a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IkConfig {
    /// Weight of the groove loss on the tool position error (m). iDP3: 60.
    pub position_weight: f32,
    /// Weight of the groove loss on the tool rotation error (rad). iDP3: 6.
    pub rotation_weight: f32,
    /// Weight of the groove loss on the scaled joint step from the previous solution. iDP3: 2.
    /// Zero turns the solver into a plain (bounded) pose solver.
    pub smoothness_weight: f32,
    /// Per-joint scale of the step in the smoothness term. iDP3 doubles the three shoulder
    /// joints, which makes the solver prefer moving the elbow and wrist.
    pub smoothness_scale: [f32; 5],
    /// Width c of the groove's Gaussian well. iDP3: 0.2.
    pub groove_width: f32,
    /// Coefficient r of the groove's quartic wall. iDP3: 5.
    pub groove_quartic: f32,
    /// The tool point as `[x, out-of-palm distance, z]` in the hand base link (see
    /// [`DEFAULT_TOOL_OFFSET`]), metres.
    pub tool_offset: [f32; 3],
    /// Wrist roll and wrist pitch (rad) the solver assumes. iDP3 commands 0 for both, and so does
    /// the 25-d action, so the arm will really sit there.
    pub fixed_wrist: [f32; 2],
    /// Lower joint bounds; absent = iDP3's for this side. Always intersected with the URDF limits.
    pub lower: Option<[f32; 5]>,
    /// Upper joint bounds; absent = iDP3's for this side. Always intersected with the URDF limits.
    pub upper: Option<[f32; 5]>,
    /// Most linear solves per call. A warm-started solve needs a handful.
    pub max_iterations: u32,
    /// The solve stops once an accepted step moves no joint by more than this (rad).
    pub step_tolerance: f32,
}

impl Default for IkConfig {
    fn default() -> Self {
        Self {
            position_weight: 60.0,
            rotation_weight: 6.0,
            smoothness_weight: 2.0,
            smoothness_scale: [2.0, 2.0, 2.0, 1.0, 1.0],
            groove_width: 0.2,
            groove_quartic: 5.0,
            tool_offset: DEFAULT_TOOL_OFFSET,
            fixed_wrist: [0.0, 0.0],
            lower: None,
            upper: None,
            max_iterations: 60,
            step_tolerance: 1e-6,
        }
    }
}

impl IkConfig {
    /// Checks the values that do not need the robot.
    pub fn validate(&self) -> Result<(), TeleopError> {
        let bad = |field: &str, message: String| {
            Err(TeleopError::Config {
                field: format!("ik.{field}"),
                message,
            })
        };
        for (field, v) in [
            ("position_weight", self.position_weight),
            ("rotation_weight", self.rotation_weight),
            ("smoothness_weight", self.smoothness_weight),
            ("groove_quartic", self.groove_quartic),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(field, format!("must be non-negative and finite, got {v}"));
            }
        }
        if !(self.position_weight > 0.0) {
            return bad(
                "position_weight",
                "must be positive: without it the hand is not steered at all".into(),
            );
        }
        if !(self.groove_width > 0.0 && self.groove_width.is_finite()) {
            return bad(
                "groove_width",
                format!("must be positive and finite, got {}", self.groove_width),
            );
        }
        for (i, v) in self.smoothness_scale.iter().enumerate() {
            if !(*v > 0.0 && v.is_finite()) {
                return bad(
                    "smoothness_scale",
                    format!("entry {i} must be positive and finite, got {v}"),
                );
            }
        }
        if let Some(i) = self.tool_offset.iter().position(|v| !v.is_finite()) {
            return bad("tool_offset", format!("entry {i} is not finite"));
        }
        let reach = Vector::from(self.tool_offset).length();
        if reach > 0.5 {
            return bad(
                "tool_offset",
                format!("{reach:.3} m from the hand base: a tool point must lie on the hand"),
            );
        }
        if let Some(i) = self.fixed_wrist.iter().position(|v| !v.is_finite()) {
            return bad("fixed_wrist", format!("entry {i} is not finite"));
        }
        for (field, b) in [("lower", &self.lower), ("upper", &self.upper)] {
            if let Some(b) = b {
                if let Some(i) = b.iter().position(|v| !v.is_finite()) {
                    return bad(field, format!("entry {i} is not finite"));
                }
            }
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be at least 1".into());
        }
        if !(self.step_tolerance > 0.0 && self.step_tolerance.is_finite()) {
            return bad(
                "step_tolerance",
                format!("must be positive and finite, got {}", self.step_tolerance),
            );
        }
        Ok(())
    }
}

/// The result of one [`ArmIk::solve`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkSolution {
    /// The five commanded joints in [`ARM_JOINTS`] order, always within [`ArmIk::bounds`].
    pub joints: [f32; 5],
    /// Distance (m) between the tool point and the target at `joints`.
    pub position_error: f32,
    /// Rotation angle (rad) between the tool frame and the target at `joints`.
    pub rotation_error: f32,
    /// The optimised cost (iDP3 units; its minimum is −(sum of weights)).
    pub cost: f32,
    /// Linear solves used (accepted and rejected steps).
    pub iterations: u32,
    /// Whether a stopping test was met before `max_iterations`.
    pub converged: bool,
}

/// A rigid transform in f64.
#[derive(Clone, Copy, Debug)]
struct Frame {
    r: DQuat,
    t: DVec3,
}

impl Frame {
    const IDENTITY: Frame = Frame {
        r: DQuat::IDENTITY,
        t: DVec3::ZERO,
    };

    fn from_pose(p: &Pose) -> Frame {
        Frame {
            r: p.rotation.as_dquat().normalize(),
            t: p.translation.as_dvec3(),
        }
    }

    fn to_pose(self) -> Pose {
        Pose::from_parts(self.t.as_vec3(), self.r.as_quat().normalize())
    }

    fn mul(self, o: Frame) -> Frame {
        Frame {
            r: self.r * o.r,
            t: self.t + self.r * o.t,
        }
    }
}

/// How a joint of the arm chain gets its position during a solve.
#[derive(Clone, Copy, Debug)]
enum Motion {
    /// One of the five optimised joints (index into [`ARM_JOINTS`]).
    Commanded(usize),
    /// Held at a configured value (wrist roll and pitch).
    Held(f64),
    /// Any other actuated joint on the chain: read from the caller's joint positions.
    FromState(JointId),
    /// A fixed joint.
    Rigid,
}

#[derive(Clone, Copy, Debug)]
struct ChainJoint {
    origin: Frame,
    axis: DVec3,
    kind: JointKind,
    motion: Motion,
}

impl ChainJoint {
    fn motion_frame(&self, q: f64) -> Frame {
        match self.kind {
            JointKind::Revolute => Frame {
                r: DQuat::from_axis_angle(self.axis, q),
                t: DVec3::ZERO,
            },
            JointKind::Prismatic => Frame {
                r: DQuat::IDENTITY,
                t: self.axis * q,
            },
            JointKind::Fixed => Frame::IDENTITY,
        }
    }
}

/// The groove loss `g(x) = −exp(−x²/(2c²)) + r x⁴` and its IRLS weight `g'(x)/x`.
fn groove(x: f64, c: f64, r: f64) -> (f64, f64) {
    let e = (-x * x / (2.0 * c * c)).exp();
    (-e + r * x.powi(4), e / (c * c) + 4.0 * r * x * x)
}

/// Rotation vector (axis × angle, angle in [0, π]) of a unit quaternion.
fn rotation_log(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        return v * 2.0;
    }
    v * (2.0 * s.atan2(q.w) / s)
}

/// Cost, errors and (optionally) the IRLS gradient and Gauss–Newton Hessian at one point.
struct Evaluation {
    cost: f64,
    position_error: f64,
    rotation_error: f64,
    grad: [f64; 5],
    hess: [[f64; 5]; 5],
}

/// Five-joint arm IK for one side, with the previous solution kept for warm start and smoothness.
#[derive(Clone, Debug)]
pub struct ArmIk {
    side: Side,
    config: IkConfig,
    joints: [JointId; 5],
    lower: [f32; 5],
    upper: [f32; 5],
    n_joints: usize,
    /// Joints from the root link down to the arm's base link (the shoulder pitch's parent).
    prefix: Vec<(JointId, ChainJoint)>,
    /// Joints from the arm's base link down to the hand base link.
    chain: Vec<ChainJoint>,
    tool_link: LinkId,
    /// The tool point in the hand base link frame.
    tool_offset: DVec3,
    previous: Option<[f32; 5]>,
}

/// Joints from `ancestor` (exclusive) down to `link`, parent first.
fn path_between(
    model: &RobotModel,
    ancestor: LinkId,
    link: LinkId,
) -> Result<Vec<JointId>, TeleopError> {
    let mut path = Vec::new();
    let mut l = link;
    while l != ancestor {
        let Some(j) = model.links[l].parent_joint else {
            return Err(TeleopError::Config {
                field: "robot".into(),
                message: format!(
                    "link '{}' does not lie below link '{}'",
                    model.links[link].name, model.links[ancestor].name
                ),
            });
        };
        path.push(j);
        l = model.joints[j].parent;
    }
    path.reverse();
    Ok(path)
}

impl ArmIk {
    /// Resolves the arm of `side` in `model` and checks `config`.
    ///
    /// Fails with a named error when the URDF lacks the GR1 arm joints or the hand base link, when
    /// a commanded joint is not revolute, or when the configured bounds leave no room within the
    /// URDF limits.
    pub fn new(model: &RobotModel, side: Side, config: IkConfig) -> Result<Self, TeleopError> {
        config.validate()?;
        let s = side.name();
        let mut joints = [0usize; 5];
        for (k, name) in ARM_JOINTS.iter().enumerate() {
            joints[k] = model.require_joint(&format!("{s}_{name}_joint"))?;
            if model.joints[joints[k]].kind != JointKind::Revolute {
                return Err(TeleopError::Config {
                    field: "robot".into(),
                    message: format!("joint '{}' must be revolute", model.joints[joints[k]].name),
                });
            }
        }
        let wrist_roll = model.require_joint(&format!("{s}_wrist_roll_joint"))?;
        let wrist_pitch = model.require_joint(&format!("{s}_wrist_pitch_joint"))?;
        let tool_link = model.require_link(match side {
            Side::Left => "L_hand_base_link",
            Side::Right => "R_hand_base_link",
        })?;

        let (ref_lo, ref_hi) = match side {
            Side::Left => (REFERENCE_LOWER_LEFT, REFERENCE_UPPER_LEFT),
            Side::Right => (REFERENCE_LOWER_RIGHT, REFERENCE_UPPER_RIGHT),
        };
        let want_lo = config.lower.unwrap_or(ref_lo);
        let want_hi = config.upper.unwrap_or(ref_hi);
        let mut lower = [0.0f32; 5];
        let mut upper = [0.0f32; 5];
        for k in 0..5 {
            let js = &model.joints[joints[k]];
            let (ul, uu) = js
                .limits
                .map_or((f32::NEG_INFINITY, f32::INFINITY), |l| (l.lower, l.upper));
            lower[k] = want_lo[k].max(ul);
            upper[k] = want_hi[k].min(uu);
            if !(lower[k] <= upper[k]) {
                return Err(TeleopError::Config {
                    field: "ik.lower/upper".into(),
                    message: format!(
                        "joint '{}': bounds [{}, {}] do not overlap the URDF limits [{ul}, {uu}]",
                        js.name, want_lo[k], want_hi[k]
                    ),
                });
            }
        }
        for (v, j) in config.fixed_wrist.iter().zip([wrist_roll, wrist_pitch]) {
            if let Some(l) = model.joints[j].limits {
                if !(l.lower <= *v && *v <= l.upper) {
                    return Err(TeleopError::Config {
                        field: "ik.fixed_wrist".into(),
                        message: format!(
                            "{v} is outside the limits [{}, {}] of '{}'",
                            l.lower, l.upper, model.joints[j].name
                        ),
                    });
                }
            }
        }

        let chain_joint = |j: JointId, motion: Motion| {
            let js = &model.joints[j];
            ChainJoint {
                origin: Frame::from_pose(&js.origin),
                axis: js.axis.as_dvec3().normalize(),
                kind: js.kind,
                motion,
            }
        };
        let arm_base = model.joints[joints[0]].parent;
        let prefix = path_between(model, model.root, arm_base)?
            .into_iter()
            .map(|j| (j, chain_joint(j, Motion::FromState(j))))
            .collect();
        let mut chain = Vec::new();
        let mut seen = [false; 5];
        for j in path_between(model, arm_base, tool_link)? {
            let motion = if let Some(k) = joints.iter().position(|&c| c == j) {
                seen[k] = true;
                Motion::Commanded(k)
            } else if j == wrist_roll {
                Motion::Held(f64::from(config.fixed_wrist[0]))
            } else if j == wrist_pitch {
                Motion::Held(f64::from(config.fixed_wrist[1]))
            } else if model.joints[j].kind == JointKind::Fixed {
                Motion::Rigid
            } else {
                Motion::FromState(j)
            };
            chain.push(chain_joint(j, motion));
        }
        if let Some(k) = seen.iter().position(|s| !s) {
            return Err(TeleopError::Config {
                field: "robot".into(),
                message: format!(
                    "joint '{}' does not lie between the shoulder and '{}'",
                    model.joints[joints[k]].name, model.links[tool_link].name
                ),
            });
        }
        let palm = match side {
            Side::Left => -1.0,
            Side::Right => 1.0,
        };
        let [ox, oy, oz] = config.tool_offset;
        Ok(Self {
            side,
            tool_offset: DVec3::new(f64::from(ox), palm * f64::from(oy), f64::from(oz)),
            config,
            joints,
            lower,
            upper,
            n_joints: model.joints.len(),
            prefix,
            chain,
            tool_link,
            previous: None,
        })
    }

    pub fn side(&self) -> Side {
        self.side
    }

    pub fn config(&self) -> &IkConfig {
        &self.config
    }

    /// URDF ids of the five commanded joints, in [`ARM_JOINTS`] order.
    pub fn joint_ids(&self) -> [JointId; 5] {
        self.joints
    }

    /// The joint bounds the solver keeps to: the configured (default iDP3) bounds intersected with
    /// the URDF limits.
    pub fn bounds(&self) -> ([f32; 5], [f32; 5]) {
        (self.lower, self.upper)
    }

    /// The link the tool point is fixed to (`L_hand_base_link` / `R_hand_base_link`).
    pub fn tool_link(&self) -> LinkId {
        self.tool_link
    }

    /// The tool point in the tool link frame (the side's palm sign applied).
    pub fn tool_offset(&self) -> Vector {
        self.tool_offset.as_vec3()
    }

    /// The solution the next solve starts from and measures smoothness against.
    pub fn previous(&self) -> Option<[f32; 5]> {
        self.previous
    }

    /// Sets (or with `None` forgets) the previous solution. Without one, the next solve starts from
    /// the arm joints in its `q_full`, clamped to the bounds.
    pub fn set_previous(&mut self, previous: Option<[f32; 5]>) {
        self.previous = previous.map(|p| self.clamp(p));
    }

    /// Forgets the previous solution (a new episode).
    pub fn reset(&mut self) {
        self.previous = None;
    }

    fn clamp(&self, q: [f32; 5]) -> [f32; 5] {
        let mut out = q;
        for k in 0..5 {
            out[k] = if q[k].is_finite() {
                q[k].clamp(self.lower[k], self.upper[k])
            } else {
                0.0f32.clamp(self.lower[k], self.upper[k])
            };
        }
        out
    }

    fn check_inputs(&self, q_full: &[f32], root_pose: &Pose) -> Result<(), TeleopError> {
        if q_full.len() != self.n_joints {
            return Err(TeleopError::Input {
                input: "q_full".into(),
                message: format!(
                    "expected {} joint positions (one per URDF joint), got {}",
                    self.n_joints,
                    q_full.len()
                ),
            });
        }
        let used = self
            .prefix
            .iter()
            .map(|(j, _)| *j)
            .chain(self.chain.iter().filter_map(|c| match c.motion {
                Motion::FromState(j) => Some(j),
                _ => None,
            }));
        for j in used {
            if !q_full[j].is_finite() {
                return Err(TeleopError::Input {
                    input: "q_full".into(),
                    message: format!("joint {j} position is not finite ({})", q_full[j]),
                });
            }
        }
        if !root_pose.is_finite() {
            return Err(TeleopError::Input {
                input: "root_pose".into(),
                message: "is not finite".into(),
            });
        }
        Ok(())
    }

    /// World pose of the arm's base link (the torso) for the trunk joints in `q_full`.
    fn base_frame(&self, q_full: &[f32], root_pose: &Pose) -> Frame {
        let mut f = Frame::from_pose(root_pose);
        for (j, c) in &self.prefix {
            f = f.mul(c.origin).mul(c.motion_frame(f64::from(q_full[*j])));
        }
        f
    }

    /// World pose of the tool frame with the arm at `arm` and everything else from `q_full`.
    fn tool_frame(&self, base: Frame, arm: &[f64; 5], q_full: &[f32]) -> Frame {
        let mut f = base;
        for c in &self.chain {
            let q = match c.motion {
                Motion::Commanded(k) => arm[k],
                Motion::Held(v) => v,
                Motion::FromState(j) => f64::from(q_full[j]),
                Motion::Rigid => 0.0,
            };
            f = f.mul(c.origin).mul(c.motion_frame(q));
        }
        Frame {
            r: f.r,
            t: f.t + f.r * self.tool_offset,
        }
    }

    /// World pose of the tool frame for joint positions `q_full` (URDF-indexed, trunk included;
    /// the five arm joints are read from it too, wrist roll and pitch are the configured ones).
    pub fn tool_pose(&self, q_full: &[f32], root_pose: Pose) -> Result<Pose, TeleopError> {
        self.check_inputs(q_full, &root_pose)?;
        let mut arm = [0.0f64; 5];
        for k in 0..5 {
            arm[k] = f64::from(q_full[self.joints[k]]);
        }
        if arm.iter().any(|v| !v.is_finite()) {
            return Err(TeleopError::Input {
                input: "q_full".into(),
                message: "an arm joint position is not finite".into(),
            });
        }
        let base = self.base_frame(q_full, &root_pose);
        Ok(self.tool_frame(base, &arm, q_full).to_pose())
    }

    /// World pose of the tool frame with the five arm joints at `arm` and the rest from `q_full`.
    pub fn tool_pose_at(
        &self,
        q_full: &[f32],
        root_pose: Pose,
        arm: [f32; 5],
    ) -> Result<Pose, TeleopError> {
        let mut q = q_full.to_vec();
        if q.len() == self.n_joints {
            for k in 0..5 {
                q[self.joints[k]] = arm[k];
            }
        }
        self.tool_pose(&q, root_pose)
    }

    fn evaluate(
        &self,
        base: Frame,
        q: &[f64; 5],
        q_full: &[f32],
        target: &Frame,
        anchor: &[f64; 5],
        derivatives: bool,
    ) -> Evaluation {
        let c = f64::from(self.config.groove_width);
        let r = f64::from(self.config.groove_quartic);
        let wp = f64::from(self.config.position_weight);
        let wr = f64::from(self.config.rotation_weight);
        let ws = f64::from(self.config.smoothness_weight);

        // Forward kinematics, recording each commanded joint's world axis and position.
        let mut axes = [DVec3::ZERO; 5];
        let mut pivots = [DVec3::ZERO; 5];
        let mut f = base;
        for cj in &self.chain {
            f = f.mul(cj.origin);
            let qj = match cj.motion {
                Motion::Commanded(k) => {
                    axes[k] = f.r * cj.axis;
                    pivots[k] = f.t;
                    q[k]
                }
                Motion::Held(v) => v,
                Motion::FromState(j) => f64::from(q_full[j]),
                Motion::Rigid => 0.0,
            };
            f = f.mul(cj.motion_frame(qj));
        }
        let p = f.t + f.r * self.tool_offset;
        let e_p = target.t - p;
        let e_r = rotation_log((target.r * f.r.conjugate()).normalize());
        let mut e_s = [0.0f64; 5];
        let mut scale2 = [0.0f64; 5];
        for k in 0..5 {
            let w = f64::from(self.config.smoothness_scale[k]);
            e_s[k] = w * (q[k] - anchor[k]);
            scale2[k] = w * w;
        }
        let xp = e_p.length();
        let xr = e_r.length();
        let xs = e_s.iter().map(|v| v * v).sum::<f64>().sqrt();
        let (gp, pp) = groove(xp, c, r);
        let (gr, pr) = groove(xr, c, r);
        let (gs, ps) = groove(xs, c, r);
        let mut ev = Evaluation {
            cost: wp * gp + wr * gr + ws * gs,
            position_error: xp,
            rotation_error: xr,
            grad: [0.0; 5],
            hess: [[0.0; 5]; 5],
        };
        if !derivatives {
            return ev;
        }
        // d(tool point)/dq_k = a_k × (p − o_k); d(tool rotation)/dq_k = a_k (world frame).
        let jp: [DVec3; 5] = std::array::from_fn(|k| axes[k].cross(p - pivots[k]));
        let (ap, ar, as_) = (wp * pp, wr * pr, ws * ps);
        for a in 0..5 {
            ev.grad[a] =
                -ap * jp[a].dot(e_p) - ar * axes[a].dot(e_r) + as_ * scale2[a] * (q[a] - anchor[a]);
            for b in 0..5 {
                ev.hess[a][b] = ap * jp[a].dot(jp[b]) + ar * axes[a].dot(axes[b]);
            }
            ev.hess[a][a] += as_ * scale2[a];
        }
        ev
    }

    /// Solves for the five arm joints that bring the tool frame to `target` (world frame).
    ///
    /// `q_full` holds the current URDF-indexed joint positions: the trunk (cart lift, waist) places
    /// the shoulder, and on the first call (or after [`Self::reset`]) its arm joints are the warm
    /// start. Later calls start from, and measure smoothness against, the previous solution, which
    /// this call replaces. The result always lies within [`Self::bounds`]; an unreachable target
    /// gives the bounded configuration of least cost near the previous one.
    pub fn solve(
        &mut self,
        q_full: &[f32],
        root_pose: Pose,
        target: &Pose,
    ) -> Result<IkSolution, TeleopError> {
        self.check_inputs(q_full, &root_pose)?;
        if !target.is_finite() {
            return Err(TeleopError::Input {
                input: format!("{} tool target", self.side.name()),
                message: "pose is not finite".into(),
            });
        }
        let qlen = target.rotation.length();
        if !(qlen > 1e-6) {
            return Err(TeleopError::Input {
                input: format!("{} tool target", self.side.name()),
                message: format!("rotation quaternion has length {qlen}"),
            });
        }
        let target = Frame::from_pose(target);
        let start = self.previous.unwrap_or_else(|| {
            let mut s = [0.0f32; 5];
            for k in 0..5 {
                s[k] = q_full[self.joints[k]];
            }
            self.clamp(s)
        });
        let lo: [f64; 5] = std::array::from_fn(|k| f64::from(self.lower[k]));
        let hi: [f64; 5] = std::array::from_fn(|k| f64::from(self.upper[k]));
        let anchor: [f64; 5] = std::array::from_fn(|k| f64::from(start[k]));
        let base = self.base_frame(q_full, &root_pose);

        let mut q = anchor;
        let mut ev = self.evaluate(base, &q, q_full, &target, &anchor, true);
        let mut lambda = 1e-4f64;
        let mut iterations = 0u32;
        let mut converged = false;
        let tol = f64::from(self.config.step_tolerance);
        'outer: while iterations < self.config.max_iterations {
            // Joints pinned at a bound with the descent direction pointing out stay put.
            let free: [bool; 5] = std::array::from_fn(|k| {
                !((q[k] <= lo[k] && ev.grad[k] > 0.0) || (q[k] >= hi[k] && ev.grad[k] < 0.0))
            });
            let gmax = (0..5)
                .filter(|&k| free[k])
                .map(|k| ev.grad[k].abs())
                .fold(0.0f64, f64::max);
            if gmax < 1e-12 {
                converged = true;
                break;
            }
            loop {
                iterations += 1;
                let Some(delta) = damped_step(&ev.hess, &ev.grad, &free, lambda) else {
                    lambda *= 10.0;
                    if lambda > 1e12 || iterations >= self.config.max_iterations {
                        break 'outer;
                    }
                    continue;
                };
                let trial: [f64; 5] =
                    std::array::from_fn(|k| (q[k] + delta[k]).clamp(lo[k], hi[k]));
                let ev_trial = self.evaluate(base, &trial, q_full, &target, &anchor, true);
                if ev_trial.cost < ev.cost {
                    let step = (0..5).map(|k| (trial[k] - q[k]).abs()).fold(0.0, f64::max);
                    let decrease = ev.cost - ev_trial.cost;
                    q = trial;
                    ev = ev_trial;
                    lambda = (lambda / 4.0).max(1e-9);
                    if step < tol || decrease < 1e-13 {
                        converged = true;
                        break 'outer;
                    }
                    break;
                }
                lambda *= 8.0;
                if lambda > 1e12 {
                    // No descent left at any damping: a (bounded) stationary point.
                    converged = true;
                    break 'outer;
                }
                if iterations >= self.config.max_iterations {
                    break 'outer;
                }
            }
        }
        let mut joints = [0.0f32; 5];
        for k in 0..5 {
            joints[k] = (q[k] as f32).clamp(self.lower[k], self.upper[k]);
        }
        self.previous = Some(joints);
        Ok(IkSolution {
            joints,
            position_error: ev.position_error as f32,
            rotation_error: ev.rotation_error as f32,
            cost: ev.cost as f32,
            iterations,
            converged,
        })
    }
}

/// Solves `(H + λ·diag(H)) δ = −g` over the free joints (pinned joints get δ = 0) by Cholesky.
/// None when the damped matrix is not positive definite (the caller raises λ).
fn damped_step(
    hess: &[[f64; 5]; 5],
    grad: &[f64; 5],
    free: &[bool; 5],
    lambda: f64,
) -> Option<[f64; 5]> {
    let trace: f64 = (0..5).map(|k| hess[k][k]).sum();
    let floor = 1e-9 * trace.max(1e-9);
    let a = nalgebra::SMatrix::<f64, 5, 5>::from_fn(|i, j| {
        if !free[i] || !free[j] {
            if i == j {
                1.0
            } else {
                0.0
            }
        } else if i == j {
            hess[i][i] + lambda * hess[i][i].max(floor) + floor
        } else {
            hess[i][j]
        }
    });
    let b = nalgebra::SVector::<f64, 5>::from_fn(|i, _| if free[i] { -grad[i] } else { 0.0 });
    let x = a.cholesky()?.solve(&b);
    let out: [f64; 5] = std::array::from_fn(|k| x[k]);
    out.iter().all(|v| v.is_finite()).then_some(out)
}
