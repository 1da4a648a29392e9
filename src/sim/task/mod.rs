//! Tasks and their privileged monitors: the rules that say what happened in a round, read from
//! the simulator's ground truth (never from the sensor), so demonstrations and evaluation count
//! the same way.
//!
//! - [`pick_place`]: grasp a light cup and move it aside (the paper's metric: successful grasps
//!   over grasp attempts).
//! - [`pour`]: pour particles from a held cup into a bowl (fraction in the bowl).
//! - [`wipe`]: wipe dirt marks off the table with a held sponge (fraction cleaned).
//!
//! A round ends when its outcome is known; the task then resets the scene for the next round
//! (respawning the object at a new sampled pose once the hands are clear of it).

pub mod pick_place;
pub mod pour;
pub mod wipe;

use rapier3d::math::Vector;
use serde::{Deserialize, Serialize};

use crate::robot::Side;
use crate::scene::{Object, Scene};
use crate::util::rng::Rng;

use super::Simulator;

/// The three tasks of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum TaskKind {
    PickPlace,
    Pour,
    Wipe,
}

impl TaskKind {
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::PickPlace => "pick_place",
            TaskKind::Pour => "pour",
            TaskKind::Wipe => "wipe",
        }
    }
}

/// How a round ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Pick&Place: the cup was lifted and set down upright, moved aside.
    Placed,
    /// The object was released in the air or slipped and fell before it was set down.
    Dropped,
    /// The object tipped over (more than 45 degrees from upright).
    KnockedOver,
    /// The object left the table.
    OffTable,
    /// Pour / Wipe: the round's work is done; `score` says how well.
    Completed,
    /// The round took longer than the task's time limit.
    Timeout,
}

/// Rounds by how they ended: where a controller fails (never grasps and times out, knocks the
/// object over, drops it), which a success rate alone does not say.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutcomeCounts {
    pub placed: u32,
    pub dropped: u32,
    pub knocked_over: u32,
    pub off_table: u32,
    pub completed: u32,
    pub timeout: u32,
}

impl OutcomeCounts {
    pub fn add(&mut self, outcome: Outcome) {
        *match outcome {
            Outcome::Placed => &mut self.placed,
            Outcome::Dropped => &mut self.dropped,
            Outcome::KnockedOver => &mut self.knocked_over,
            Outcome::OffTable => &mut self.off_table,
            Outcome::Completed => &mut self.completed,
            Outcome::Timeout => &mut self.timeout,
        } += 1;
    }

    /// Sums two tallies (episodes into a run).
    pub fn merge(&mut self, other: &OutcomeCounts) {
        self.placed += other.placed;
        self.dropped += other.dropped;
        self.knocked_over += other.knocked_over;
        self.off_table += other.off_table;
        self.completed += other.completed;
        self.timeout += other.timeout;
    }

    /// The outcomes that occurred, as ": 3 placed, 2 knocked over" (empty when none did).
    pub fn describe(&self) -> String {
        let parts: Vec<String> = [
            (self.placed, "placed"),
            (self.completed, "completed"),
            (self.dropped, "dropped"),
            (self.knocked_over, "knocked over"),
            (self.off_table, "off the table"),
            (self.timeout, "timed out"),
        ]
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
        if parts.is_empty() {
            String::new()
        } else {
            format!(": {}", parts.join(", "))
        }
    }

    /// Rounds counted.
    pub fn total(&self) -> u32 {
        self.placed
            + self.dropped
            + self.knocked_over
            + self.off_table
            + self.completed
            + self.timeout
    }
}

/// Something a monitor saw, recorded with the tick it happened in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TaskEvent {
    /// A hand closed near the task object.
    GraspAttempt { round: u32, hand: Side },
    /// The object left the table in a hand.
    Lifted { round: u32, hand: Side },
    /// A round ended. `success` is the paper's success (a successful grasp for Pick&Place);
    /// `score` in [0, 1] is the fraction achieved (1 or 0 for Pick&Place).
    RoundEnd {
        round: u32,
        outcome: Outcome,
        success: bool,
        score: f64,
    },
    /// The task object was put back at a new pose for the next round. `forced`: the hands had
    /// not cleared it within [`RESPAWN_TIMEOUT`], so it was taken from them.
    Respawn {
        round: u32,
        position: [f32; 3],
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        forced: bool,
    },
    /// Wipe: a dirt mark was wiped off.
    Cleaned { round: u32, mark: usize },
}

/// Counts over an episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskStats {
    /// Finished rounds.
    pub rounds: u32,
    /// Successful rounds (for Pick&Place: successful grasps).
    pub successes: u32,
    /// Grasp attempts (the hand closed near the object).
    pub attempts: u32,
    /// Sum of the rounds' scores (fractions for Pour and Wipe).
    pub score_sum: f64,
    /// Sum of their squares (the spread behind a mean score's interval).
    #[serde(default)]
    pub score_sq_sum: f64,
    /// Attempts made in the round still in progress (reset when a round closes).
    #[serde(default)]
    pub open_attempts: u32,
    /// Rounds in which the object was lifted off the table in a hand, the round still under way
    /// included (so it can exceed the finished `rounds` by one).
    #[serde(default)]
    pub lifts: u32,
    /// Finished rounds by outcome.
    #[serde(default)]
    pub outcomes: OutcomeCounts,
}

impl TaskStats {
    /// Counts a grasp attempt in the current round.
    pub(crate) fn record_attempt(&mut self) {
        self.attempts += 1;
        self.open_attempts += 1;
    }

    /// Attempts whose outcome an episode's end leaves unknown: the last attempt of a round still
    /// in progress (its cup may be on its way to the goal). Its earlier attempts are failures
    /// (the hand let go and tried again), so at most one per episode is unresolved. Evaluation
    /// leaves it out of the success rate rather than counting an interrupted grasp as a failure;
    /// a round that never ends still fails at its time limit.
    pub fn unresolved_attempts(&self) -> u32 {
        (self.open_attempts > 0) as u32
    }

    /// Attempts whose outcome is known (see [`TaskStats::unresolved_attempts`]).
    pub fn resolved_attempts(&self) -> u32 {
        self.attempts - self.unresolved_attempts()
    }

    /// Mean score over finished rounds (0 when none).
    pub fn mean_score(&self) -> f64 {
        if self.rounds == 0 {
            0.0
        } else {
            self.score_sum / self.rounds as f64
        }
    }

    /// Closes round `*round`: counts it, reports it, moves on to the next round and asks for
    /// the object to be respawned for it. The one way every task ends a round.
    fn close_round(
        &mut self,
        round: &mut u32,
        respawner: &mut Respawner,
        outcome: Outcome,
        success: bool,
        score: f64,
        events: &mut Vec<TaskEvent>,
    ) {
        self.rounds += 1;
        self.outcomes.add(outcome);
        self.open_attempts = 0;
        self.successes += success as u32;
        self.score_sum += score;
        self.score_sq_sum += score * score;
        events.push(TaskEvent::RoundEnd {
            round: *round,
            outcome,
            success,
            score,
        });
        *round += 1;
        respawner.request(*round);
    }
}

/// What the scripted operator may know of a task: where its things are now. (The operator reads
/// these with its perception delay; monitors read them instantly.)
#[derive(Clone, Debug, PartialEq)]
pub struct TaskScene {
    /// Index of the object to grasp (cup or sponge).
    pub object: usize,
    /// Where the object should go (Pick&Place: the aside position; Pour: above the bowl; Wipe:
    /// the centre of the dirt region), on the table plane.
    pub goal: Vector,
    /// Remaining work points (Wipe: the dirt marks left), on the table plane.
    pub marks: Vec<Vector>,
    /// Whether the task waits for the hands to clear the object before the next round.
    pub resetting: bool,
    /// Rounds finished so far.
    pub round: u32,
}

/// A task: its monitor and its between-round resets.
pub trait Task: Send {
    fn kind(&self) -> TaskKind;
    /// Called once per control tick after the physics advanced; may reset the scene between
    /// rounds. Returns what happened during the tick.
    fn update(&mut self, sim: &mut Simulator) -> Vec<TaskEvent>;
    fn stats(&self) -> &TaskStats;
    /// The task's things as the operator would see them now.
    fn scene(&self, sim: &Simulator) -> TaskScene;
}

/// Errors that make a scene unusable for a task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("scene '{scene}' has no object of kind {wanted} needed by the {task} task")]
    MissingObject {
        scene: String,
        task: &'static str,
        wanted: String,
    },
}

/// The simulator configuration a task runs under, the one place demonstrations and evaluation
/// take it from. Every task now shares one grasp model (`sim::grasp`); the hook stays so that a
/// task-specific physics setting has one home.
pub fn sim_config_for(_kind: TaskKind, base: &crate::sim::SimConfig) -> crate::sim::SimConfig {
    base.clone()
}

/// Builds a task on a scene. `seed` drives respawn poses (derived per round).
pub fn build(kind: TaskKind, scene: &Scene, seed: u64) -> Result<Box<dyn Task>, TaskError> {
    Ok(match kind {
        TaskKind::PickPlace => Box::new(pick_place::PickPlace::new(scene, seed)?),
        TaskKind::Pour => Box::new(pour::Pour::new(scene, seed)?),
        TaskKind::Wipe => Box::new(wipe::Wipe::new(scene, seed)?),
    })
}

/// The first scene object of one of `kinds`.
fn find_object(
    scene: &Scene,
    task: &'static str,
    kinds: &[&str],
) -> Result<(usize, Object), TaskError> {
    scene
        .objects
        .iter()
        .enumerate()
        .find(|(_, o)| kinds.contains(&o.kind.as_str()))
        .map(|(i, o)| (i, o.clone()))
        .ok_or_else(|| TaskError::MissingObject {
            scene: scene.name.clone(),
            task,
            wanted: kinds.join(" or "),
        })
}

/// Tilt of an object from upright (rad).
pub fn tilt(sim: &Simulator, object: usize) -> f32 {
    let up = sim.object_pose(object).rotation * Vector::Z;
    up.z.clamp(-1.0, 1.0).acos()
}

/// Which hand holds `object`, if one does.
pub fn holder(sim: &Simulator, object: usize) -> Option<Side> {
    Side::BOTH
        .into_iter()
        .find(|&s| sim.held(s).map(|h| h.object) == Some(object))
}

/// Rising edges of each hand's commanded closure through the grasp threshold, and the grasp
/// attempts they make.
#[derive(Clone, Debug, Default)]
pub struct ClosureEdges {
    closed: [bool; 2],
    /// The hands whose closure rose through the threshold at the last [`Self::update`].
    rose: Vec<Side>,
    /// A closing edge near the object was counted and no capture has claimed it yet.
    edge_counted: [bool; 2],
    /// The last capture (the hand's capture number) seen holding the object.
    seen_capture: [u32; 2],
}

impl ClosureEdges {
    /// Notes the hands that closed during this tick (read by [`Self::count_attempts`]).
    pub fn update(&mut self, sim: &Simulator) {
        let at = sim.config().grasp.close_at;
        let release = sim.config().grasp.release_at;
        self.rose.clear();
        for s in Side::BOTH {
            let c = sim.hand_closure(s);
            let k = s.index();
            if !self.closed[k] && c >= at {
                self.closed[k] = true;
                self.edge_counted[k] = false;
                self.rose.push(s);
            } else if self.closed[k] && c < release {
                self.closed[k] = false;
            }
        }
    }

    /// Counts the grasp attempts of this tick: every hand whose closure rose at this tick's
    /// [`Self::update`] within `radius` of `object`, and every capture of `object` that no such edge accounts for
    /// (a second grasp within one closure, or a grasp of a hand that closed farther away), so
    /// each grasp is an attempt and successes never exceed attempts.
    pub(crate) fn count_attempts(
        &mut self,
        sim: &Simulator,
        object: usize,
        radius: f32,
        round: u32,
        stats: &mut TaskStats,
        events: &mut Vec<TaskEvent>,
    ) {
        for hand in Side::BOTH {
            let k = hand.index();
            let mut attempt = false;
            if self.rose.contains(&hand)
                && sim.distance_to_object(object, sim.grasp_point(hand)) <= radius
            {
                attempt = true;
                self.edge_counted[k] = true;
            }
            if let Some(h) = sim.held(hand).filter(|h| h.object == object) {
                if h.capture != self.seen_capture[k] {
                    self.seen_capture[k] = h.capture;
                    if self.edge_counted[k] {
                        // The grasp the counted closing edge attempted.
                        self.edge_counted[k] = false;
                    } else {
                        attempt = true;
                    }
                }
            }
            if attempt {
                stats.record_attempt();
                events.push(TaskEvent::GraspAttempt { round, hand });
            }
        }
    }
}

/// Attempts count within this distance (m) of the task object's surface.
pub const ATTEMPT_RADIUS: f32 = 0.05;
/// An object counts as at rest below this speed (m/s).
pub const REST_SPEED: f32 = 0.05;

/// Tracks how long an object has been at rest: `settled` is true once it has stayed below
/// [`REST_SPEED`] for `hold` seconds.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct RestTimer {
    since: Option<f64>,
}

impl RestTimer {
    pub fn settled(&mut self, sim: &Simulator, object: usize, hold: f64) -> bool {
        let now = sim.time();
        if sim.object_speed(object) < REST_SPEED {
            now - *self.since.get_or_insert(now) >= hold
        } else {
            self.since = None;
            false
        }
    }

    pub fn reset(&mut self) {
        self.since = None;
    }
}

/// Between rounds: the object waits to be respawned at `pose` until both hands are clear of it.
#[derive(Clone, Debug)]
pub struct Respawner {
    object: usize,
    spec: Object,
    scene: Scene,
    seed: u64,
    pending: Option<([f64; 3], f64)>,
    /// When the hands were first asked to clear (simulated s).
    waiting_since: Option<f64>,
}

/// Hands must be this far (m) from the new pose before the object reappears there.
const RESPAWN_CLEARANCE: f32 = 0.15;
/// A respawn waits at most this long (s) for the hands: a controller parked at the cup, or one
/// that never opens its hand, cannot freeze an episode. Then the object is taken from the hand
/// and placed at the first of a few fresh draws away from both hands (the planned pose if none is).
pub const RESPAWN_TIMEOUT: f64 = 5.0;
/// Fresh poses tried after a timeout.
const RESPAWN_REDRAWS: u32 = 8;

impl Respawner {
    fn new(scene: &Scene, object: usize, spec: Object, seed: u64) -> Self {
        Self {
            object,
            spec,
            scene: scene.clone(),
            seed,
            pending: None,
            waiting_since: None,
        }
    }

    /// Draws the pose for round `round` (seeded by the episode seed and the round number).
    fn request(&mut self, round: u32) {
        let mut rng = Rng::derive(self.seed, &format!("respawn-{}-{round}", self.spec.name));
        self.pending = Some(self.scene.sample_object_pose(&self.spec, &mut rng));
    }

    fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Places the object when the hands are clear, or by force after [`RESPAWN_TIMEOUT`]; returns
    /// its new position and whether it was forced.
    fn try_place(&mut self, sim: &mut Simulator) -> Option<([f32; 3], bool)> {
        let (p, yaw) = self.pending?;
        let now = sim.time();
        let since = *self.waiting_since.get_or_insert(now);
        let at = |p: [f64; 3]| Vector::new(p[0] as f32, p[1] as f32, p[2] as f32);
        let away = |sim: &Simulator, p: [f64; 3]| {
            Side::BOTH
                .into_iter()
                .all(|s| (sim.grasp_point(s) - at(p)).length() > RESPAWN_CLEARANCE)
        };
        let clear = away(sim, p)
            && Side::BOTH.into_iter().all(|s| {
                sim.held(s).is_none() && sim.hand_closure(s) < sim.config().grasp.release_at
            });
        let forced = !clear;
        let (p, yaw) = if clear {
            (p, yaw)
        } else if now - since >= RESPAWN_TIMEOUT {
            (1..=RESPAWN_REDRAWS)
                .map(|k| {
                    let mut rng = Rng::derive(
                        self.seed,
                        &format!("respawn-{}-redraw-{k}-{now:.3}", self.spec.name),
                    );
                    self.scene.sample_object_pose(&self.spec, &mut rng)
                })
                .find(|&(q, _)| away(sim, q))
                .unwrap_or((p, yaw))
        } else {
            return None;
        };
        sim.place_object(self.object, p, yaw);
        self.pending = None;
        self.waiting_since = None;
        let a = at(p);
        Some(([a.x, a.y, a.z], forced))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An episode that ends during a round leaves that round's last attempt unresolved, and only
    /// that one: its earlier misses are failures, and a closed round leaves nothing open.
    #[test]
    fn only_the_interrupted_rounds_last_attempt_is_unresolved() {
        let mut stats = TaskStats::default();
        let scene = Scene::lab();
        let mut respawner = Respawner::new(&scene, 0, scene.objects[0].clone(), 0);
        let (mut round, mut events) = (0, Vec::new());
        stats.record_attempt();
        stats.close_round(
            &mut round,
            &mut respawner,
            Outcome::Placed,
            true,
            1.0,
            &mut events,
        );
        assert_eq!(
            (stats.unresolved_attempts(), stats.resolved_attempts()),
            (0, 1)
        );
        // A miss, then a grasp the episode's end interrupts.
        stats.record_attempt();
        stats.record_attempt();
        assert_eq!(
            (stats.unresolved_attempts(), stats.resolved_attempts()),
            (1, 2)
        );
        assert!(stats.successes <= stats.resolved_attempts());
        stats.close_round(
            &mut round,
            &mut respawner,
            Outcome::Timeout,
            false,
            0.0,
            &mut events,
        );
        assert_eq!(
            (stats.unresolved_attempts(), stats.resolved_attempts()),
            (0, 3)
        );
        // Each closed round is counted under its outcome.
        assert_eq!(
            (
                stats.outcomes.placed,
                stats.outcomes.timeout,
                stats.outcomes.total()
            ),
            (1, 1, 2)
        );
    }

    #[test]
    fn outcome_tallies_add_and_merge() {
        let mut a = OutcomeCounts::default();
        for o in [
            Outcome::Placed,
            Outcome::Dropped,
            Outcome::KnockedOver,
            Outcome::OffTable,
        ] {
            a.add(o);
        }
        let mut b = OutcomeCounts::default();
        b.add(Outcome::Timeout);
        b.add(Outcome::Timeout);
        b.add(Outcome::Completed);
        a.merge(&b);
        assert_eq!(
            a,
            OutcomeCounts {
                placed: 1,
                dropped: 1,
                knocked_over: 1,
                off_table: 1,
                completed: 1,
                timeout: 2
            }
        );
        assert_eq!(a.total(), 7);
        assert_eq!(OutcomeCounts::default().total(), 0);
        assert_eq!(
            a.describe(),
            ": 1 placed, 1 completed, 1 dropped, 1 knocked over, 1 off the table, 2 timed out"
        );
        assert_eq!(OutcomeCounts::default().describe(), "");
    }
}
