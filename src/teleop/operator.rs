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

/// Which person the operator plays. The fields of [`OperatorConfig`] a file leaves out come from
/// this preset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorPreset {
    /// A person in a Vision Pro: varied pace and approach, aim errors of centimetres along the
    /// line of sight corrected from delayed vision, hesitations, hand-tracking noise. The default
    /// for demonstrations and for the operator control.
    #[default]
    Human,
    /// One fixed script with millimetre aim and no pace, approach or hesitation variation: for
    /// debugging a task or the grasp model.
    Clean,
}

/// How the simulated person behaves.
///
/// The human figures and where they come from:
/// * `perception_delay` 0.5 s: the lag of iDP3's teleoperation (robot vision streamed back to the
///   headset, hand tracking, retargeting).
/// * `tracking_noise` 4 mm per sample: markerless headset hand tracking errs by about 1.1 cm at
///   the fingertips with a 45 ms delay (Abdlkarim et al. 2023, "A methodological framework to
///   assess the accuracy of virtual reality hand-tracking systems: a case study with the Meta
///   Quest 2", Behav. Res. Methods 56:1052-1063); the wrist pose is fitted from the whole hand,
///   so we take about a third of the fingertip figure (our assumption, not a measurement).
/// * `depth_error` 2 cm (1 s.d.) along the line of sight: people misjudge egocentric distance in
///   head-mounted displays (underestimates averaging about 74 % of the true distance across
///   studies, mostly beyond reach: Renner, Velichkovsky and Helmert 2013, "The perception of
///   egocentric distances in virtual environments - a review", ACM Comput. Surv. 46(2):23); at
///   the arm's length of a table top in stereo video we take 4 % of 0.5 m. The person corrects
///   it as the hand comes into view beside the object, at `correction_gain` on the delayed view.
/// * `tremor` 2 mm at 8-12 Hz: physiological tremor of the outstretched hand; `drift` 4 mm over
///   2 s: slow postural sway of an unsupported arm.
/// * `pace_spread` 0.3: each round's movements are this much faster or slower (uniform), the
///   spread the task asks of human demonstrations.
/// * `hesitation` 0.25 and `hesitation_seconds` [0.3, 1.2]: a pause before closing the hand or
///   setting an object down, about once in four rounds, longer than a simple visual reaction
///   time (about 0.2-0.25 s) because it is a decision, not a reflex.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OperatorConfig {
    /// The preset the other fields started from.
    pub preset: OperatorPreset,
    /// What the operator reacts to is this old (s). The paper's teleoperation lags about 0.5 s.
    pub perception_delay: f64,
    /// Peak physiological tremor of the wrist (m), at 8-12 Hz.
    pub tremor: f32,
    /// Standard deviation of the slow wrist drift (m), an Ornstein-Uhlenbeck process.
    pub drift: f32,
    /// Correlation time of the drift (s).
    pub drift_time: f32,
    /// Standard deviation of the aiming error per grasp that the person never notices (m,
    /// horizontal).
    pub aim_error: f32,
    /// Standard deviation of the misjudged depth of the object per grasp (m, along the line of
    /// sight from the eyes); corrected from the delayed view as the hand approaches.
    pub depth_error: f32,
    /// Gain (1/s) of the delayed visual correction toward the grasp target (and of the wrist
    /// turn that keeps a carried object upright).
    pub correction_gain: f32,
    /// Scales every segment duration (1 = the default pace, about 7 s per Pick&Place round).
    pub pace: f64,
    /// Each round's pace is `pace` times a factor drawn uniformly from `1 ± pace_spread`.
    pub pace_spread: f64,
    /// The approach comes from the palm side, turned about the vertical by up to this angle
    /// (rad, uniform) toward the front or the back of the object.
    pub approach_spread: f32,
    /// Height range of the pre-grasp pose above the grasp point (m, uniform per round).
    pub approach_height: [f32; 2],
    /// Range of the pre-grasp pose's horizontal distance from the grasp point (m, uniform).
    pub approach_distance: [f32; 2],
    /// Probability per round of hesitating before closing the hand, and again before setting the
    /// object down.
    pub hesitation: f64,
    /// Duration range of a hesitation (s, uniform).
    pub hesitation_seconds: [f64; 2],
    /// Standard deviation of the hand-tracking noise on each wrist sample (m, white).
    pub tracking_noise: f32,
    /// The hand that does the task.
    pub hand: Side,
    /// Give up a round's grasp after this many misses and let the task time out.
    pub max_retries: u32,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self::preset(OperatorPreset::Human)
    }
}

/// An operator configuration as a file writes it: a preset and any fields that differ from it.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OperatorConfigFile {
    #[serde(default)]
    preset: OperatorPreset,
    perception_delay: Option<f64>,
    tremor: Option<f32>,
    drift: Option<f32>,
    drift_time: Option<f32>,
    aim_error: Option<f32>,
    depth_error: Option<f32>,
    correction_gain: Option<f32>,
    pace: Option<f64>,
    pace_spread: Option<f64>,
    approach_spread: Option<f32>,
    approach_height: Option<[f32; 2]>,
    approach_distance: Option<[f32; 2]>,
    hesitation: Option<f64>,
    hesitation_seconds: Option<[f64; 2]>,
    tracking_noise: Option<f32>,
    hand: Option<Side>,
    max_retries: Option<u32>,
}

impl<'de> Deserialize<'de> for OperatorConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let f = OperatorConfigFile::deserialize(d)?;
        let base = Self::preset(f.preset);
        Ok(Self {
            preset: f.preset,
            perception_delay: f.perception_delay.unwrap_or(base.perception_delay),
            tremor: f.tremor.unwrap_or(base.tremor),
            drift: f.drift.unwrap_or(base.drift),
            drift_time: f.drift_time.unwrap_or(base.drift_time),
            aim_error: f.aim_error.unwrap_or(base.aim_error),
            depth_error: f.depth_error.unwrap_or(base.depth_error),
            correction_gain: f.correction_gain.unwrap_or(base.correction_gain),
            pace: f.pace.unwrap_or(base.pace),
            pace_spread: f.pace_spread.unwrap_or(base.pace_spread),
            approach_spread: f.approach_spread.unwrap_or(base.approach_spread),
            approach_height: f.approach_height.unwrap_or(base.approach_height),
            approach_distance: f.approach_distance.unwrap_or(base.approach_distance),
            hesitation: f.hesitation.unwrap_or(base.hesitation),
            hesitation_seconds: f.hesitation_seconds.unwrap_or(base.hesitation_seconds),
            tracking_noise: f.tracking_noise.unwrap_or(base.tracking_noise),
            hand: f.hand.unwrap_or(base.hand),
            max_retries: f.max_retries.unwrap_or(base.max_retries),
        })
    }
}

impl OperatorConfig {
    /// The preset's settings (see the type's documentation for the human figures).
    pub fn preset(preset: OperatorPreset) -> Self {
        let clean = Self {
            preset,
            perception_delay: 0.5,
            tremor: 0.002,
            drift: 0.004,
            drift_time: 2.0,
            aim_error: 0.005,
            depth_error: 0.0,
            correction_gain: 1.2,
            pace: 1.0,
            pace_spread: 0.0,
            approach_spread: 0.0,
            approach_height: [0.12, 0.12],
            approach_distance: [0.025, 0.025],
            hesitation: 0.0,
            hesitation_seconds: [0.3, 1.2],
            tracking_noise: 0.0,
            hand: Side::Right,
            max_retries: 4,
        };
        match preset {
            OperatorPreset::Clean => clean,
            OperatorPreset::Human => Self {
                depth_error: 0.02,
                pace_spread: 0.3,
                approach_spread: 0.35,
                approach_height: [0.08, 0.16],
                approach_distance: [0.025, 0.06],
                hesitation: 0.25,
                tracking_noise: 0.004,
                ..clean
            },
        }
    }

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
            ("hesitation_seconds[0]", self.hesitation_seconds[0]),
            ("hesitation_seconds[1]", self.hesitation_seconds[1]),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("must be a non-negative number, got {v}"));
            }
        }
        if !(self.pace > 0.0) {
            return bad("pace", "must be positive".into());
        }
        if !(self.pace_spread.is_finite() && (0.0..0.9).contains(&self.pace_spread)) {
            return bad(
                "pace_spread",
                format!("must be in [0, 0.9), got {}", self.pace_spread),
            );
        }
        if !(self.hesitation.is_finite() && (0.0..=1.0).contains(&self.hesitation)) {
            return bad(
                "hesitation",
                format!("must be a probability in [0, 1], got {}", self.hesitation),
            );
        }
        if self.hesitation_seconds[0] > self.hesitation_seconds[1] {
            return bad(
                "hesitation_seconds",
                format!("must be [low, high], got {:?}", self.hesitation_seconds),
            );
        }
        for (f, v) in [
            ("tremor", self.tremor),
            ("drift", self.drift),
            ("drift_time", self.drift_time),
            ("aim_error", self.aim_error),
            ("depth_error", self.depth_error),
            ("correction_gain", self.correction_gain),
            ("approach_spread", self.approach_spread),
            ("tracking_noise", self.tracking_noise),
            ("approach_height[0]", self.approach_height[0]),
            ("approach_height[1]", self.approach_height[1]),
            ("approach_distance[0]", self.approach_distance[0]),
            ("approach_distance[1]", self.approach_distance[1]),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("must be a non-negative number, got {v}"));
            }
        }
        if self.approach_height[0] > self.approach_height[1] {
            return bad(
                "approach_height",
                format!("must be [low, high], got {:?}", self.approach_height),
            );
        }
        if self.approach_distance[0] > self.approach_distance[1] {
            return bad(
                "approach_distance",
                format!("must be [low, high], got {:?}", self.approach_distance),
            );
        }
        if self.approach_spread > 1.2 {
            return bad(
                "approach_spread",
                format!(
                    "at most 1.2 rad (beyond it the hand comes in past the object's front or back), got {}",
                    self.approach_spread
                ),
            );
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
/// Pouring: the person rolls the forearm at [`TIP_RATE`] (rad/s) until they see the cup's axis
/// [`POURING_TILT`] (rad) from upright, past horizontal so the contents run out, and holds the roll
/// there; never more than [`MAX_TIP`] (rad). How far the roll must go depends on the arm's pose
/// (the forearm is not horizontal, so a roll tilts the cup by less than its angle), which is why
/// it is steered by sight and not fixed. Then the tipping segment's length (s) and the largest
/// correction of the hand toward the bowl (m).
const TIP_RATE: f32 = 0.7;
const POURING_TILT: f32 = 1.75;
const MAX_TIP: f32 = 2.6;
const POUR_SECONDS: f64 = 4.5;
const MAX_POUR_OFFSET: f32 = 0.25;
/// A carried object counts as set down (as the operator sees it) when its base is this close to
/// the table top (m); a hand that arrived with the object short of it lowers by 1.5 cm more, at
/// most [`MAX_LOWERINGS`] times.
const ON_TABLE: f32 = 0.008;
const MAX_LOWERINGS: u32 = 3;
/// A carried object counts as upright (as the operator sees it) within this tilt (rad); it is set
/// down only then (or after [`SETTLE_PATIENCE`]).
const UPRIGHT: f32 = 0.1;
/// The largest wrist rotation (rad) the operator adds to keep a carried object upright.
const MAX_UPRIGHT_CORRECTION: f32 = 0.8;

/// The scripted person.
pub struct ScriptedOperator {
    config: OperatorConfig,
    task: TaskKind,
    rng: Rng,
    /// Draws for the human variations (pace, approach, depth error, hesitation, tracking noise),
    /// a stream of their own so that the presets share the tremor, drift and aim draws.
    human: Rng,
    /// This round's pace factor (scales every segment duration).
    round_pace: f64,
    /// The misjudged part of the grasp target (m), shrinking as the person sees hand and object
    /// together.
    aim_bias: Vector,
    /// This round's pre-grasp pose relative to the grasp point.
    pre_offset: Vector,
    /// This round's hesitations (s) before closing and before setting down.
    hesitate: [f64; 2],
    /// How often this round's set-down went lower than planned.
    lowerings: u32,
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
    /// Rotation of the wrist about the forearm added for pouring (rad), and where it stood when
    /// the cup was turned back.
    tip: f32,
    tip_peak: f32,
    /// World rotation added to the commanded wrist to keep a carried object upright: the person
    /// sees (late) that the cup leans in the hand and turns the wrist against it, because the
    /// arm's five joints meet the wrist orientation only loosely and the lean changes with the
    /// arm's pose along the way.
    upright: Rotation,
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
            human: Rng::derive(seed, "operator-human"),
            round_pace: config.pace,
            aim_bias: Vector::ZERO,
            pre_offset: Vector::ZERO,
            hesitate: [0.0; 2],
            lowerings: 0,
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
            tip_peak: 0.0,
            upright: Rotation::IDENTITY,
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
        seconds * self.round_pace
    }

    /// Draws this round's human variations.
    fn new_round(&mut self, seen: &Perception) {
        let c = &self.config;
        let h = &mut self.human;
        self.round_pace = c.pace * (1.0 + c.pace_spread * h.range(-1.0, 1.0));
        let sight = (self.grasp_target - seen.eyes).normalize_or_zero();
        self.aim_bias = sight * (h.normal() as f32 * c.depth_error);
        let turn = h.range(-1.0, 1.0) as f32 * c.approach_spread;
        let height = c.approach_height[0]
            + (c.approach_height[1] - c.approach_height[0]) * h.range(0.0, 1.0) as f32;
        let distance = c.approach_distance[0]
            + (c.approach_distance[1] - c.approach_distance[0]) * h.range(0.0, 1.0) as f32;
        let out = Rotation::from_rotation_z(turn) * -palm_normal(c.hand);
        self.pre_offset = out * distance + Vector::Z * height;
        self.lowerings = 0;
        let [lo, hi] = c.hesitation_seconds;
        for pause in &mut self.hesitate {
            let hesitates = h.range(0.0, 1.0) < c.hesitation;
            let length = h.range(lo, hi);
            *pause = if hesitates { length } else { 0.0 };
        }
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
                    self.upright = Rotation::IDENTITY;
                    self.new_round(&seen);
                    // Above and outside the grasp pose, then down and in from the palm side.
                    let pre = self.grasp_target + self.pre_offset;
                    self.go(Phase::PreGrasp, t, self.pose(pre), 1.4, (0.0, 0.0));
                }
            }
            Phase::PreGrasp
                if seg_done
                    && ((seen.tool[k] - self.segment.to.translation - self.aim_bias).length()
                        < 2.0 * ARRIVED
                        || t - self.segment.start > SETTLE_PATIENCE) =>
            {
                let target = self.pose(self.grasp_target - normal * 0.025);
                self.go(Phase::Approach, t, target, 0.9, (0.0, 0.0));
            }
            // In beside the object only once hand and object look lined up (a person closes in
            // on what they see, not on their first guess).
            Phase::Approach
                if seg_done
                    && (self.aim_bias.length() < 0.5 * ARRIVED
                        || t - self.segment.start > SETTLE_PATIENCE) =>
            {
                let target = self.pose(self.grasp_target);
                self.go(Phase::Settle, t, target, 0.6, (0.0, 0.0));
            }
            Phase::Settle if seg_done => {
                // Close once the hand is seen at the grasp pose and hand and object look aligned,
                // after any hesitation (or after a while regardless).
                let err = (seen.tool[k] - self.grasp_target - self.aim_bias).length();
                let waited = t - self.segment.start;
                let aligned = self.aim_bias.length() < 0.5 * ARRIVED;
                if (err < ARRIVED && aligned && waited >= self.hesitate[0])
                    || waited > SETTLE_PATIENCE
                {
                    let target = self.pose(self.grasp_target + self.correction);
                    self.go(Phase::Close, t, target, 0.5, (0.0, 1.0));
                }
            }
            Phase::Close if seg_done => {
                // What is left of the misjudgement goes with the hand from here on.
                let at = self.segment.to.translation + self.aim_bias;
                self.aim_bias = Vector::ZERO;
                self.segment.to.translation = at;
                let to = self.pose(at + up * 0.10);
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
                    self.tip_peak = self.tip;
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
                let upright = self.task == TaskKind::Wipe || lean(&seen.object).length() < UPRIGHT;
                // Let go only of what is seen standing on the table: where the arm falls short
                // of the target, the person lowers further rather than drop the object.
                let resting = self.task == TaskKind::Wipe
                    || seen.object.translation.z - seen.scene.goal.z < ON_TABLE;
                let waited = t - self.segment.start;
                let arrived = err < ARRIVED || waited > SETTLE_PATIENCE;
                if arrived && !resting && self.lowerings < MAX_LOWERINGS {
                    self.lowerings += 1;
                    let to = self.pose(self.segment.to.translation - up * 0.015);
                    self.go(Phase::Lower, t, to, 0.5, (1.0, 1.0));
                } else if (err < ARRIVED && upright && resting && waited >= self.hesitate[1])
                    || waited > SETTLE_PATIENCE
                {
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
        // The misjudged depth shrinks once hand and object are seen together.
        if matches!(self.phase, Phase::Approach | Phase::Settle | Phase::Close) {
            self.aim_bias *= (-self.config.correction_gain * dt).exp();
        }
        // Delayed visual correction toward the grasp target while settling.
        if self.phase == Phase::Settle {
            let seen_tool = self.perceived(t).tool[k];
            let err = self.grasp_target + self.aim_bias - seen_tool;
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
        self.keep_upright(t, dt);
        let (mut active, mut closure) = self.segment.at(t);
        active.rotation = self.upright * active.rotation;
        if matches!(self.phase, Phase::Settle | Phase::Close) {
            active.translation += self.correction;
        }
        if matches!(
            self.phase,
            Phase::PreGrasp | Phase::Approach | Phase::Settle | Phase::Close
        ) {
            active.translation += self.aim_bias;
        }
        if matches!(self.phase, Phase::Work | Phase::Untip) {
            active.translation += self.pour_offset;
        }
        if self.task == TaskKind::Pour {
            let s = self.segment.progress(t);
            self.tip = match self.phase {
                // Roll in until the cup is seen pouring, then hold while it pours.
                Phase::Work => {
                    let pouring = lean(&self.perceived(t).object).length() >= POURING_TILT;
                    let limit = if pouring { self.tip } else { MAX_TIP };
                    (self.tip + TIP_RATE * dt).min(limit)
                }
                Phase::Untip => self.tip_peak * (1.0 - s),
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
            let sigma = self.config.tracking_noise;
            let tracking = if sigma > 0.0 {
                Vector::new(
                    self.human.normal() as f32,
                    self.human.normal() as f32,
                    self.human.normal() as f32,
                ) * sigma
            } else {
                Vector::ZERO
            };
            w.translation += self.drift[s] + tremor + tracking;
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

    /// Turns the wrist against the lean of the carried object as seen (late): integrated while
    /// carrying and lowering, held while pouring and releasing, let go of on the way home.
    fn keep_upright(&mut self, t: f64, dt: f32) {
        let k = self.config.hand.index();
        let seen = self.perceived(t);
        let integrate = match self.phase {
            Phase::Lift | Phase::Carry | Phase::Lower => true,
            Phase::Aside => self.task == TaskKind::Pour,
            _ => false,
        };
        if integrate && seen.holding[k] {
            let step =
                Rotation::from_scaled_axis(lean(&seen.object) * (self.config.correction_gain * dt));
            let total = (step * self.upright).to_scaled_axis();
            self.upright =
                Rotation::from_scaled_axis(total.clamp_length_max(MAX_UPRIGHT_CORRECTION));
        } else if matches!(self.phase, Phase::Retreat | Phase::Home | Phase::Wait) {
            let keep = (-dt / 0.3).exp();
            self.upright = Rotation::from_scaled_axis(self.upright.to_scaled_axis() * keep);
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

/// The rotation (world scaled axis, its length the tilt angle) that would stand an object whose
/// base frame is `pose` upright.
fn lean(pose: &Pose) -> Vector {
    let axis = pose.rotation * Vector::Z;
    let sin = axis.cross(Vector::Z);
    let angle = axis.dot(Vector::Z).clamp(-1.0, 1.0).acos();
    if sin.length() < 1e-6 {
        return Vector::ZERO;
    }
    sin.normalize() * angle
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_names_a_preset_and_overrides_single_fields() {
        let c: OperatorConfig = toml::from_str("preset = \"clean\"\npace = 1.5\n").unwrap();
        assert_eq!(c.preset, OperatorPreset::Clean);
        assert_eq!(c.pace, 1.5);
        assert_eq!(c.depth_error, 0.0);
        assert_eq!(c.pace_spread, 0.0);
        // No preset: the human one, the demonstrations' default.
        let h: OperatorConfig = toml::from_str("tremor = 0.001\n").unwrap();
        assert_eq!(h.preset, OperatorPreset::Human);
        assert_eq!(h.tremor, 0.001);
        assert_eq!(h.depth_error, OperatorConfig::default().depth_error);
        assert!(h.depth_error > 0.0 && h.pace_spread > 0.0 && h.hesitation > 0.0);
        // What a config writes reads back the same.
        let text = toml::to_string(&h).unwrap();
        assert_eq!(toml::from_str::<OperatorConfig>(&text).unwrap(), h);
    }

    #[test]
    fn bad_operator_settings_name_their_field() {
        let err = toml::from_str::<OperatorConfig>("pace_sprad = 0.2\n").unwrap_err();
        assert!(err.to_string().contains("pace_sprad"), "{err}");
        let err = toml::from_str::<OperatorConfig>("preset = \"robot\"\n").unwrap_err();
        assert!(err.to_string().contains("robot"), "{err}");
        for (text, field) in [
            ("hesitation = 1.5", "operator.hesitation"),
            ("pace_spread = 0.95", "operator.pace_spread"),
            ("approach_height = [0.2, 0.1]", "operator.approach_height"),
            ("depth_error = -0.01", "operator.depth_error"),
        ] {
            let c: OperatorConfig = toml::from_str(text).unwrap();
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{text}: {err}");
        }
        OperatorConfig::preset(OperatorPreset::Human)
            .validate()
            .unwrap();
        OperatorConfig::preset(OperatorPreset::Clean)
            .validate()
            .unwrap();
    }

    fn perception(time: f64) -> Perception {
        Perception {
            time,
            object: Pose::from_translation(Vector::new(0.42, -0.14, 0.72)),
            object_height: 0.1,
            tool: [Vector::new(0.2, 0.2, 0.9), Vector::new(0.2, -0.2, 0.9)],
            holding: [false; 2],
            scene: TaskScene {
                object: 0,
                goal: Vector::new(0.42, 0.1, 0.72),
                marks: Vec::new(),
                resetting: false,
                round: 0,
            },
            eyes: Vector::new(0.05, 0.0, 1.5),
        }
    }

    /// The round variations each operator draws over `rounds` rounds: pace, pre-grasp offset and
    /// depth bias.
    fn round_draws(preset: OperatorPreset, seed: u64, rounds: usize) -> Vec<(f64, Vector, Vector)> {
        let home = [Pose::IDENTITY; 2];
        let mut op = ScriptedOperator::new(
            OperatorConfig::preset(preset),
            TaskKind::PickPlace,
            seed,
            home,
            Pose::IDENTITY,
        )
        .unwrap();
        (0..rounds)
            .map(|_| {
                let seen = perception(1.0);
                op.grasp_target = seen.object.translation;
                op.new_round(&seen);
                (op.round_pace, op.pre_offset, op.aim_bias)
            })
            .collect()
    }

    #[test]
    fn the_human_operator_varies_pace_approach_and_depth_per_round_and_the_clean_one_does_not() {
        let human = round_draws(OperatorPreset::Human, 7, 40);
        let paces: Vec<f64> = human.iter().map(|d| d.0).collect();
        let (lo, hi) = paces
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &p| (l.min(p), h.max(p)));
        assert!(lo >= 0.7 - 1e-9 && hi <= 1.3 + 1e-9, "{lo} {hi}");
        assert!(hi - lo > 0.3, "pace spread only {lo}..{hi}");
        let heights: Vec<f32> = human.iter().map(|d| d.1.z).collect();
        assert!(heights.iter().any(|&h| h < 0.10) && heights.iter().any(|&h| h > 0.14));
        // The depth error lies along the line of sight and is centimetres, not millimetres.
        let rms = (human.iter().map(|d| d.2.length_squared()).sum::<f32>() / 40.0).sqrt();
        assert!((0.01..0.04).contains(&rms), "depth error rms {rms}");
        // Same seed, same person.
        assert_eq!(human, round_draws(OperatorPreset::Human, 7, 40));
        let clean = round_draws(OperatorPreset::Clean, 7, 10);
        assert!(clean
            .iter()
            .all(|d| d.0 == 1.0 && d.2 == Vector::ZERO && d == &clean[0]));
    }
}
