//! Pick&Place: grasp a light cup and move it aside.
//!
//! Rules (all from ground truth, checked once per control tick):
//! - **Grasp attempt**: a hand's commanded closure rises through the grasp threshold while its
//!   grasp point is within [`ATTEMPT_RADIUS`] of the cup's surface.
//! - **Lifted**: a hand holds the cup and its base is [`LIFT_HEIGHT`] above where it rested.
//! - **Success** (the paper's successful grasp): after being lifted, the cup is let go and comes to
//!   rest upright on the table at least [`ASIDE_DISTANCE`] from where it spawned.
//! - **Dropped**: the cup was let go more than [`DROP_HEIGHT`] above the table, or it came to rest
//!   away from the table top.
//! - **Knocked over**: the cup, not in a hand, tilts more than 45 degrees; **off table**: it falls
//!   below the table top.
//! - A lifted cup set back down near its spawn pose is neither: the round goes on.
//! - **Timeout**: no outcome within [`ROUND_LIMIT`] seconds.
//!
//! After each round the cup respawns at a new pose sampled from its spawn region (seeded by the
//! episode seed and the round number) once both hands are clear.

use rapier3d::math::Vector;

use super::{
    find_object, holder, tilt, ClosureEdges, Outcome, Respawner, RestTimer, Task, TaskError,
    TaskEvent, TaskKind, TaskScene, TaskStats,
};
pub use super::{ATTEMPT_RADIUS, REST_SPEED};
use crate::robot::Side;
use crate::scene::Scene;
use crate::sim::Simulator;

pub const LIFT_HEIGHT: f32 = 0.02;
pub const ASIDE_DISTANCE: f32 = 0.10;
pub const DROP_HEIGHT: f32 = 0.04;
pub const ROUND_LIMIT: f64 = 40.0;
/// The cup must rest (below [`REST_SPEED`]) this long before a release is judged (s).
pub const SETTLE_TIME: f64 = 0.3;
/// Where "aside" is: this far along -y (outward, on the right hand's side) from the spawn pose.
pub const ASIDE_OFFSET: [f32; 2] = [0.0, -0.14];

pub struct PickPlace {
    object: usize,
    table_top: f32,
    spawn_center: Vector,
    respawner: Respawner,
    edges: ClosureEdges,
    stats: TaskStats,
    round: u32,
    round_start: f64,
    spawn: Vector,
    lifted: Option<Side>,
    released: Option<Released>,
}

#[derive(Clone, Copy, Debug)]
struct Released {
    height: f32,
    rest: RestTimer,
}

impl PickPlace {
    pub fn new(scene: &Scene, seed: u64) -> Result<Self, TaskError> {
        let (object, spec) = find_object(scene, "pick_place", &["cup", "mug", "bottle"])?;
        let c = spec.spawn.center;
        let table_top = scene.table_top() as f32;
        Ok(Self {
            object,
            table_top,
            spawn_center: Vector::new(c[0] as f32, c[1] as f32, table_top),
            respawner: Respawner::new(scene, object, spec, seed),
            edges: ClosureEdges::default(),
            stats: TaskStats::default(),
            round: 0,
            round_start: 0.0,
            spawn: Vector::new(f32::NAN, 0.0, 0.0),
            lifted: None,
            released: None,
        })
    }

    fn end(&mut self, sim: &Simulator, outcome: Outcome, events: &mut Vec<TaskEvent>) {
        let success = outcome == Outcome::Placed;
        let score = if success { 1.0 } else { 0.0 };
        self.stats.close_round(
            &mut self.round,
            &mut self.respawner,
            outcome,
            success,
            score,
            events,
        );
        self.lifted = None;
        self.released = None;
        self.round_start = sim.time();
    }
}

impl Task for PickPlace {
    fn kind(&self) -> TaskKind {
        TaskKind::PickPlace
    }

    fn update(&mut self, sim: &mut Simulator) -> Vec<TaskEvent> {
        let mut events = Vec::new();
        let now = sim.time();
        if self.spawn.x.is_nan() {
            self.spawn = sim.object_pose(self.object).translation;
            self.round_start = now;
        }
        self.edges.update(sim);
        if self.respawner.is_pending() {
            if let Some((p, forced)) = self.respawner.try_place(sim) {
                self.spawn = Vector::new(p[0], p[1], p[2]);
                self.round_start = now;
                events.push(TaskEvent::Respawn {
                    round: self.round,
                    position: p,
                    forced,
                });
            }
            return events;
        }
        self.edges.count_attempts(
            sim,
            self.object,
            ATTEMPT_RADIUS,
            self.round,
            &mut self.stats,
            &mut events,
        );
        let p = sim.object_pose(self.object).translation;
        let held = holder(sim, self.object);
        if let (Some(h), None) = (held, self.lifted) {
            if p.z > self.spawn.z + LIFT_HEIGHT {
                self.lifted = Some(h);
                self.stats.lifts += 1;
                events.push(TaskEvent::Lifted {
                    round: self.round,
                    hand: h,
                });
            }
        }
        if held.is_none() && tilt(sim, self.object) > std::f32::consts::FRAC_PI_4 {
            self.end(sim, Outcome::KnockedOver, &mut events);
            return events;
        }
        if p.z < self.table_top - 0.05 {
            self.end(sim, Outcome::OffTable, &mut events);
            return events;
        }
        if self.lifted.is_some() {
            if held.is_some() {
                self.released = None;
            } else {
                let r = self.released.get_or_insert(Released {
                    height: p.z - self.table_top,
                    rest: RestTimer::default(),
                });
                if r.rest.settled(sim, self.object, SETTLE_TIME) {
                    let height = r.height;
                    let on_table = (p.z - self.table_top).abs() < 0.01;
                    let aside = ((p.x - self.spawn.x).powi(2) + (p.y - self.spawn.y).powi(2))
                        .sqrt()
                        >= ASIDE_DISTANCE;
                    if height > DROP_HEIGHT || !on_table {
                        self.end(sim, Outcome::Dropped, &mut events);
                    } else if aside {
                        self.end(sim, Outcome::Placed, &mut events);
                    } else {
                        // Set back down in place: the round goes on.
                        self.lifted = None;
                        self.released = None;
                    }
                    return events;
                }
            }
        }
        if now - self.round_start > ROUND_LIMIT {
            self.end(sim, Outcome::Timeout, &mut events);
        }
        events
    }

    fn stats(&self) -> &TaskStats {
        &self.stats
    }

    fn scene(&self, _sim: &Simulator) -> TaskScene {
        let base = if self.spawn.x.is_nan() {
            self.spawn_center
        } else {
            self.spawn
        };
        TaskScene {
            object: self.object,
            goal: Vector::new(
                base.x + ASIDE_OFFSET[0],
                base.y + ASIDE_OFFSET[1],
                self.table_top,
            ),
            marks: Vec::new(),
            resetting: self.respawner.is_pending(),
            round: self.round,
        }
    }
}
