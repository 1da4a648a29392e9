//! The virtual human operator: who decides where to look, where the wrists go and when the hands
//! close. It plays the person in the Vision Pro of iDP3's data collection: wrists move along
//! minimum-jerk segments through the task's waypoints (approach, pre-grasp, grasp, lift, move,
//! release, retract), with physiological tremor and slow drift, aiming errors, and a perception
//! delay: it reacts to what it saw [`OperatorConfig::perception_delay`] seconds ago, so it settles
//! onto targets with overshoot and correction, and notices a missed grasp late and retries.
//!
//! The operator only produces a [`HumanPose`]; [`super::retarget::Retargeter`] turns it into
//! joint targets, exactly as it would a real Vision Pro stream.

use std::collections::VecDeque;

use rapier3d::math::{Pose, Rotation, Vector};
use serde::{Deserialize, Serialize};

use super::retarget::HumanPose;
use super::TeleopError;
use crate::robot::Side;
use crate::sim::task::{TaskKind, TaskScene};
use crate::util::rng::Rng;

/// How far below resting contact the operator aims the sponge while wiping (m): pressed onto the
/// table it stops there, turns flat against it and slides in the fingers (`sim::grasp`), as a
/// person presses a sponge down.
const WIPE_PRESS: f32 = 0.012;

/// How the simulated person behaves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorConfig {
    /// What the operator reacts to is this old (s). The paper's teleoperation lags about 0.5 s.
    pub perception_delay: f64,
    /// Peak physiological tremor of the wrist (m), at 8-12 Hz.
    pub tremor: f32,
    /// Standard deviation of the slow wrist drift (m), an Ornstein-Uhlenbeck process.
    pub drift: f32,
    /// Correlation time of the drift (s).
    pub drift_time: f32,
    /// Standard deviation of the aiming error per grasp (m, horizontal).
    pub aim_error: f32,
    /// Gain (1/s) of the delayed visual correction toward the grasp target.
    pub correction_gain: f32,
    /// Scales every segment duration (1 = the default pace, about 7 s per Pick&Place round).
    pub pace: f64,
    /// The hand that does the task.
    pub hand: Side,
    /// Give up a round's grasp after this many misses and let the task time out.
    pub max_retries: u32,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self {
            perception_delay: 0.5,
            tremor: 0.002,
            drift: 0.004,
            drift_time: 2.0,
            aim_error: 0.005,
            correction_gain: 1.2,
            pace: 1.0,
            hand: Side::Right,
            max_retries: 4,
        }
    }
}

impl OperatorConfig {
    pub fn validate(&self) -> Result<(), TeleopError> {
        let bad = |field: &str, message: String| {
            Err(TeleopError::Config {
                field: format!("operator.{field}"),
                message,
            })
        };
        for (f, v) in [
            ("perception_delay", self.perception_delay),
            ("pace", self.pace),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("must be a non-negative number, got {v}"));
            }
        }
        if !(self.pace > 0.0) {
            return bad("pace", "must be positive".into());
        }
        for (f, v) in [
            ("tremor", self.tremor),
            ("drift", self.drift),
            ("drift_time", self.drift_time),
            ("aim_error", self.aim_error),
            ("correction_gain", self.correction_gain),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("must be a non-negative number, got {v}"));
            }
        }
        Ok(())
    }
}

/// What the operator sees at one instant (it reads these with its delay).
#[derive(Clone, Debug)]
pub struct Perception {
    pub time: f64,
    /// World pose of the task object's base frame.
    pub object: Pose,
    /// Height of the task object (m).
    pub object_height: f32,
    /// World grasp points of the left and right hand.
    pub tool: [Vector; 2],
    /// Whether each hand holds the task object.
    pub holding: [bool; 2],
    pub scene: TaskScene,
    /// World position of the head camera (where the eyes are).
    pub eyes: Vector,
}

/// A minimum-jerk move between two poses.
#[derive(Clone, Copy, Debug)]
struct Segment {
    from: Pose,
    to: Pose,
    start: f64,
    duration: f64,
    closure: (f32, f32),
}

impl Segment {
    fn progress(&self, t: f64) -> f32 {
        let tau = if self.duration > 0.0 {
            ((t - self.start) / self.duration).clamp(0.0, 1.0)
        } else {
            1.0
        };
        (tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)) as f32
    }

    fn at(&self, t: f64) -> (Pose, f32) {
        let s = self.progress(t);
        let p = self.from.translation.lerp(self.to.translation, s);
        let r = self.from.rotation.slerp(self.to.rotation, s);
        let c = self.closure.0 + (self.closure.1 - self.closure.0) * s;
        (Pose::from_parts(p, r), c)
    }

    fn done(&self, t: f64) -> bool {
        t >= self.start + self.duration
    }
}

/// Steps of a round. Each owns one segment; some wait on what the operator perceives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// At home, waiting for the task object to be ready.
    Wait,
    PreGrasp,
    Approach,
    /// Holding still at the grasp pose, correcting toward it with the delayed view.
    Settle,
    Close,
    Lift,
    /// Pick&Place: over the aside position; Pour: over the bowl; Wipe: over the first mark.
    Carry,
    /// Pour: tipping the cup; Wipe: sweeping the marks.
    Work,
    /// Pour: back upright over the bowl.
    Untip,
    /// Pour: away from the bowl at carrying height, so the cup never sweeps through its rim.
    Aside,
    /// Back down to the table.
    Lower,
    Release,
    Retreat,
    Home,
}

/// The hand counts as arrived (as the operator sees it) this close to its target (m).
const ARRIVED: f32 = 0.012;
/// Longest wait (s) for the hand to arrive before going on anyway.
const SETTLE_PATIENCE: f64 = 3.0;
/// Pouring: the forearm roll (rad), the tipping segment (s, the last 40% of it held at full
/// roll) and the largest correction of the hand toward the bowl (m).
const MAX_TIP: f32 = 1.9;
const POUR_SECONDS: f64 = 4.5;
const MAX_POUR_OFFSET: f32 = 0.25;

/// The scripted person.
pub struct ScriptedOperator {
    config: OperatorConfig,
    task: TaskKind,
    rng: Rng,
    history: VecDeque<Perception>,
    home: [Pose; 2],
    head_home: Pose,
    phase: Phase,
    segment: Segment,
    retries: u32,
    correction: Vector,
    /// Pour: where the hand is moved (from what is seen, late) to keep the cup's mouth over the
    /// bowl while the forearm rolls, which swings the cup around the wrist.
    pour_offset: Vector,
    drift: [Vector; 2],
    tremor_phase: [[f32; 3]; 2],
    grasp_target: Vector,
    /// Grasp height above the object's base and the wipe sweep plan.
    grasp_height: f32,
    sweep: Vec<Vector>,
    /// Rotation of the wrist about the forearm added for pouring (rad).
    tip: f32,
    last_time: f64,
}

/// Tool-frame orientation of a side grasp: the hand's x axis (along an upright cup's axis, thumb
/// up) vertical, fingers forward (+x), the right palm facing left (+y), the left one right.
///
/// Both hands use the same rotation: the left hand's frame is the right one's mirror, so its palm
/// already faces the other way.
fn grasp_rotation() -> Rotation {
    Rotation::from_rotation_y(-std::f32::consts::FRAC_PI_2)
}

/// The direction the palm faces in a side grasp (world).
fn palm_normal(side: Side) -> Vector {
    match side {
        Side::Right => Vector::Y,
        Side::Left => -Vector::Y,
    }
}

impl ScriptedOperator {
    /// `home` are the tool poses at the robot's start pose; `head_home` the head pose (base
    /// frame) that gives zero waist and head commands besides the gaze.
    pub fn new(
        config: OperatorConfig,
        task: TaskKind,
        seed: u64,
        home: [Pose; 2],
        head_home: Pose,
    ) -> Result<Self, TeleopError> {
        config.validate()?;
        let mut rng = Rng::derive(seed, "operator");
        let mut tremor_phase = [[0.0f32; 3]; 2];
        for side in &mut tremor_phase {
            for p in side.iter_mut() {
                *p = rng.range(0.0, std::f64::consts::TAU) as f32;
            }
        }
        let k = config.hand.index();
        Ok(Self {
            task,
            rng,
            history: VecDeque::new(),
            home,
            head_home,
            phase: Phase::Wait,
            segment: Segment {
                from: home[k],
                to: home[k],
                start: 0.0,
                duration: 0.0,
                closure: (0.0, 0.0),
            },
            retries: 0,
            correction: Vector::ZERO,
            pour_offset: Vector::ZERO,
            drift: [Vector::ZERO; 2],
            tremor_phase,
            grasp_target: Vector::ZERO,
            grasp_height: 0.0,
            sweep: Vec::new(),
            tip: 0.0,
            last_time: 0.0,
            config,
        })
    }

    /// The newest perception at least `perception_delay` old (the oldest one early on).
    fn perceived(&self, t: f64) -> &Perception {
        let cutoff = t - self.config.perception_delay;
        self.history
            .iter()
            .rev()
            .find(|p| p.time <= cutoff + 1e-9)
            .unwrap_or_else(|| self.history.front().expect("act pushes before reading"))
    }

    fn duration(&self, seconds: f64) -> f64 {
        seconds * self.config.pace
    }

    fn go(&mut self, phase: Phase, t: f64, to: Pose, seconds: f64, closure: (f32, f32)) {
        let k = self.config.hand.index();
        let (from, _) = self.segment.at(t);
        let from = if self.phase == Phase::Wait && phase == Phase::PreGrasp {
            self.home[k]
        } else {
            from
        };
        tracing::debug!(time = t, from = ?self.phase, to = ?phase, "operator");
        self.phase = phase;
        self.segment = Segment {
            from,
            to,
            start: t,
            duration: self.duration(seconds),
            closure,
        };
    }

    fn pose(&self, p: Vector) -> Pose {
        Pose::from_parts(p, grasp_rotation())
    }

    /// Decides the next phase from what it perceives.
    fn plan(&mut self, t: f64) {
        let side = self.config.hand;
        let k = side.index();
        let seen = self.perceived(t).clone();
        let normal = palm_normal(side);
        let up = Vector::Z;
        let seg_done = self.segment.done(t);
        match self.phase {
            Phase::Wait if !seen.scene.resetting && seen.time > 0.0 => {
                {
                    let o = seen.object.translation;
                    let aim = Vector::new(
                        self.rng.normal() as f32 * self.config.aim_error,
                        self.rng.normal() as f32 * self.config.aim_error,
                        0.0,
                    );
                    // Cups at mid-height; the sponge near its top, so the hand stays clear
                    // of the table while the sponge wipes it.
                    self.grasp_height = match self.task {
                        TaskKind::Wipe => (seen.object_height - 0.02).max(0.0),
                        _ => (seen.object_height * 0.5).min(0.06),
                    };
                    self.grasp_target = o + up * self.grasp_height + aim;
                    self.correction = Vector::ZERO;
                    // Above and a little outside the grasp pose, then straight down and in.
                    let pre = self.grasp_target - normal * 0.025 + up * 0.12;
                    self.go(Phase::PreGrasp, t, self.pose(pre), 1.4, (0.0, 0.0));
                }
            }
            Phase::PreGrasp
                if seg_done
                    && ((seen.tool[k] - self.segment.to.translation).length() < 2.0 * ARRIVED
                        || t - self.segment.start > SETTLE_PATIENCE) =>
            {
                let target = self.pose(self.grasp_target - normal * 0.025);
                self.go(Phase::Approach, t, target, 0.9, (0.0, 0.0));
            }
            Phase::Approach if seg_done => {
                let target = self.pose(self.grasp_target);
                self.go(Phase::Settle, t, target, 0.6, (0.0, 0.0));
            }
            Phase::Settle if seg_done => {
                // Close once the hand is seen at the grasp pose (or after a while regardless).
                let err = (seen.tool[k] - self.grasp_target).length();
                if err < ARRIVED || t - self.segment.start > SETTLE_PATIENCE {
                    let target = self.pose(self.grasp_target + self.correction);
                    self.go(Phase::Close, t, target, 0.5, (0.0, 1.0));
                }
            }
            Phase::Close if seg_done => {
                let to = self.pose(self.segment.to.translation + up * 0.10);
                self.go(Phase::Lift, t, to, 0.8, (1.0, 1.0));
            }
            Phase::Lift if seg_done => {
                // The operator sees (late) whether the object came along.
                if !seen.holding[k] && seen.time >= self.segment.start {
                    self.retries += 1;
                    self.phase = Phase::Wait;
                    let back = self.pose(self.segment.to.translation - normal * 0.06);
                    self.go(Phase::Retreat, t, back, 0.6, (0.0, 0.0));
                    return;
                }
                let goal = seen.scene.goal;
                let over = match self.task {
                    TaskKind::PickPlace => goal + up * (self.grasp_height + 0.10),
                    TaskKind::Pour => goal - normal * 0.09 + up * 0.20,
                    TaskKind::Wipe => {
                        self.sweep = sweep_path(&seen.scene.marks, goal);
                        self.sweep.first().copied().unwrap_or(goal)
                            + up * (self.grasp_height + 0.06)
                    }
                };
                self.go(Phase::Carry, t, self.pose(over), 1.1, (1.0, 1.0));
            }
            Phase::Carry if seg_done => match self.task {
                TaskKind::PickPlace => {
                    let down = seen.scene.goal + up * (self.grasp_height + 0.005);
                    self.go(Phase::Lower, t, self.pose(down), 0.8, (1.0, 1.0));
                }
                TaskKind::Pour => {
                    self.tip = 0.0;
                    self.pour_offset = Vector::ZERO;
                    let hold = self.segment.to;
                    self.go(Phase::Work, t, hold, POUR_SECONDS, (1.0, 1.0));
                }
                TaskKind::Wipe => {
                    let first = self.sweep.first().copied().unwrap_or(seen.scene.goal);
                    let down = first + up * (self.grasp_height - WIPE_PRESS);
                    self.go(Phase::Work, t, self.pose(down), 0.7, (1.0, 1.0));
                }
            },
            Phase::Work if seg_done => match self.task {
                TaskKind::Wipe if !self.sweep.is_empty() => {
                    self.sweep.remove(0);
                    if let Some(&next) = self.sweep.first() {
                        let p = self.pose(next + up * (self.grasp_height - WIPE_PRESS));
                        self.go(Phase::Work, t, p, 1.0, (1.0, 1.0));
                    } else {
                        let p = self.segment.to;
                        self.go(Phase::Lower, t, p, 0.2, (1.0, 1.0));
                    }
                }
                TaskKind::Pour => {
                    let hold = self.segment.to;
                    self.go(Phase::Untip, t, hold, 2.5, (1.0, 1.0));
                }
                _ => {
                    let p = self.segment.to;
                    self.go(Phase::Lower, t, p, 0.2, (1.0, 1.0));
                }
            },
            Phase::Untip if seg_done => {
                // The hand is where the pouring left it: continue from there.
                self.segment.to.translation += self.pour_offset;
                self.pour_offset = Vector::ZERO;
                // Away from the bowl first, then down beside it.
                let mut over = seen.scene.goal - normal * 0.20;
                over.z = self.segment.to.translation.z;
                self.go(Phase::Aside, t, self.pose(over), 1.0, (1.0, 1.0));
            }
            Phase::Aside if seg_done => {
                let beside = seen.scene.goal - normal * 0.20 + up * (self.grasp_height + 0.005);
                self.go(Phase::Lower, t, self.pose(beside), 1.0, (1.0, 1.0));
            }
            Phase::Lower if seg_done => {
                let err = (seen.tool[k] - self.segment.to.translation).length();
                if err < ARRIVED || t - self.segment.start > SETTLE_PATIENCE {
                    let p = self.segment.to;
                    self.go(Phase::Release, t, p, 0.5, (1.0, 0.0));
                }
            }
            Phase::Release if seg_done => {
                let back = self.segment.to.translation - normal * 0.10 + up * 0.05;
                self.go(Phase::Retreat, t, self.pose(back), 0.7, (0.0, 0.0));
            }
            Phase::Retreat if seg_done => {
                let home = self.home[k];
                self.go(Phase::Home, t, home, 1.0, (0.0, 0.0));
            }
            Phase::Home if seg_done => {
                if self.retries > self.config.max_retries {
                    // Give up on this object; wait for the task to reset it.
                    if seen.scene.resetting {
                        self.retries = 0;
                    }
                    return;
                }
                self.phase = Phase::Wait;
            }
            _ => {}
        }
    }

    /// One tick: record what is seen now, decide, and return the human pose.
    pub fn act(&mut self, now: Perception) -> HumanPose {
        let t = now.time;
        let dt = (t - self.last_time).max(0.0) as f32;
        self.last_time = t;
        self.history.push_back(now);
        while self.history.len() > 2
            && self.history[1].time <= t - self.config.perception_delay - 1e-9
        {
            self.history.pop_front();
        }
        self.plan(t);
        let k = self.config.hand.index();
        // Delayed visual correction toward the grasp target while settling.
        if self.phase == Phase::Settle {
            let seen_tool = self.perceived(t).tool[k];
            let err = self.grasp_target - seen_tool;
            self.correction += err * (self.config.correction_gain * dt);
            let n = self.correction.length();
            if n > 0.03 {
                self.correction *= 0.03 / n;
            }
        }
        // Pouring: the seen mouth of the cup (the centre of its rim) steered over the bowl.
        if self.task == TaskKind::Pour && matches!(self.phase, Phase::Work | Phase::Untip) {
            let seen = self.perceived(t);
            let mouth = seen.object.translation
                + seen.object.rotation * Vector::new(0.0, 0.0, seen.object_height);
            let mut err = seen.scene.goal - mouth;
            err.z = 0.0;
            self.pour_offset += err * (self.config.correction_gain * dt);
            let n = self.pour_offset.length();
            if n > MAX_POUR_OFFSET {
                self.pour_offset *= MAX_POUR_OFFSET / n;
            }
        }
        let (mut active, mut closure) = self.segment.at(t);
        if matches!(self.phase, Phase::Settle | Phase::Close) {
            active.translation += self.correction;
        }
        if matches!(self.phase, Phase::Work | Phase::Untip) {
            active.translation += self.pour_offset;
        }
        if self.task == TaskKind::Pour {
            let s = self.segment.progress(t);
            self.tip = match self.phase {
                // Roll in over the first 60% of the segment, then hold while it pours.
                Phase::Work => MAX_TIP * (s / 0.6).min(1.0),
                Phase::Untip => MAX_TIP * (1.0 - s),
                _ => 0.0,
            };
        }
        if matches!(self.phase, Phase::Wait) {
            closure = 0.0;
        }
        // Tremor and drift on both wrists.
        let mut wrists = self.home;
        wrists[k] = active;
        for (s, w) in wrists.iter_mut().enumerate() {
            let a = (dt / self.config.drift_time.max(1e-3)).min(1.0);
            let kick = (2.0 * a).sqrt() * self.config.drift;
            let noise = Vector::new(
                self.rng.normal() as f32,
                self.rng.normal() as f32,
                self.rng.normal() as f32,
            );
            self.drift[s] = self.drift[s] * (1.0 - a) + noise * kick;
            let ph = self.tremor_phase[s];
            let tt = t as f32 * std::f32::consts::TAU;
            let tremor = Vector::new(
                (tt * 8.7 + ph[0]).sin(),
                (tt * 10.3 + ph[1]).sin(),
                (tt * 11.9 + ph[2]).sin(),
            ) * (self.config.tremor / 3f32.sqrt());
            w.translation += self.drift[s] + tremor;
        }
        let head = self.gaze(t, &active);
        let mut closures = [0.0f32; 2];
        closures[k] = closure;
        HumanPose {
            head,
            left_wrist: wrists[0],
            right_wrist: wrists[1],
            left_closure: closures[0],
            right_closure: closures[1],
            left_pinch: false,
            right_pinch: false,
        }
    }

    /// The head: turned toward what the operator attends to (the object before the grasp, the
    /// hand after), from its home position (base frame; yaw and pitch only, as iDP3 retargets).
    fn gaze(&self, t: f64, hand: &Pose) -> Pose {
        let seen = self.perceived(t);
        let focus = match self.phase {
            Phase::Wait | Phase::PreGrasp | Phase::Approach | Phase::Settle => {
                seen.object.translation
            }
            _ => hand.translation,
        };
        let d = focus - seen.eyes;
        let horizontal = (d.x * d.x + d.y * d.y).sqrt().max(1e-3);
        let yaw = d.y.atan2(d.x);
        // The L515 is mounted pitched 0.55 rad down on the face: look that much less.
        let pitch = (-d.z).atan2(horizontal) - 0.55;
        Pose::from_parts(
            self.head_home.translation,
            Rotation::from_rotation_z(yaw) * Rotation::from_rotation_y(pitch),
        )
    }

    /// The pouring twist (rad) of the working hand's forearm now: a person pours by rolling the
    /// forearm, which on the GR1 is the wrist-yaw joint, so the caller adds it to that joint's
    /// command rather than asking the 5-DoF IK for an orientation it meets only loosely.
    pub fn twist(&self) -> (Side, f32) {
        (self.config.hand, self.tip)
    }

    /// Whether the operator is idle at home waiting for the task.
    pub fn waiting(&self) -> bool {
        self.phase == Phase::Wait
    }
}

/// A back-and-forth path over the remaining marks (rows along x, alternating in y), ending where
/// it started when no marks are left.
fn sweep_path(marks: &[Vector], center: Vector) -> Vec<Vector> {
    if marks.is_empty() {
        return vec![center];
    }
    let mut rows: Vec<f32> = marks.iter().map(|m| m.x).collect();
    rows.sort_by(|a, b| a.total_cmp(b));
    rows.dedup_by(|a, b| (*a - *b).abs() < 0.01);
    let (ymin, ymax) = marks.iter().fold((f32::MAX, f32::MIN), |(lo, hi), m| {
        (lo.min(m.y), hi.max(m.y))
    });
    let mut path = Vec::new();
    for (i, x) in rows.iter().enumerate() {
        let (a, b) = if i % 2 == 0 {
            (ymin, ymax)
        } else {
            (ymax, ymin)
        };
        path.push(Vector::new(*x, a, center.z));
        path.push(Vector::new(*x, b, center.z));
    }
    path
}
