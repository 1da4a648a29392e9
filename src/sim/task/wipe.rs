//! Wipe: wipe marked dirt off the table with a sponge held in the hand.
//!
//! Rules: each round lays a grid of [`MARKS_X`] x [`MARKS_Y`] dirt marks (thin brown patches the
//! sensor sees and nothing touches) on the table, centred [`DIRT_OFFSET`] from the sponge's spawn
//! centre. A mark is cleaned when a held sponge passes over it with its bottom face within
//! [`WIPE_HEIGHT`] of the table top (the mark's centre inside the sponge's footprint). The round
//! ends when the sponge, having been lifted, is let go and comes to rest (or after
//! [`ROUND_LIMIT`] seconds); its score is the fraction of marks cleaned, a success when at least
//! [`SUCCESS_FRACTION`]. The sponge then respawns and the dirt is laid again.

use rapier3d::math::{Pose, Vector};
use rapier3d::prelude::ColliderHandle;

use super::{
    find_object, holder, ClosureEdges, Outcome, Respawner, RestTimer, Task, TaskError, TaskEvent,
    TaskKind, TaskScene, TaskStats, ATTEMPT_RADIUS,
};
use crate::scene::{Scene, Shape};
use crate::sim::{Simulator, SurfaceMaterial};

pub const MARKS_X: usize = 3;
pub const MARKS_Y: usize = 4;
pub const MARK_SPACING: f32 = 0.04;
/// Where the dirt grid's centre lies from the sponge's spawn centre (m): beside the sponge on the
/// robot's side of it, where the right hand can press the sponge flat on every mark (at 0.18 m
/// to the left the far row is out of the arm's downward reach and the operator cleaned about
/// half the marks).
pub const DIRT_OFFSET: [f32; 2] = [-0.03, 0.13];
pub const WIPE_HEIGHT: f32 = 0.015;
pub const ROUND_LIMIT: f64 = 60.0;
pub const SUCCESS_FRACTION: f64 = 0.75;
const LIFT_HEIGHT: f32 = 0.02;
const SETTLE_TIME: f64 = 0.3;

pub struct Wipe {
    sponge: usize,
    half: Vector,
    table_top: f32,
    dirt_center: Vector,
    marks: Vec<(Vector, Option<ColliderHandle>)>,
    respawner: Respawner,
    edges: ClosureEdges,
    stats: TaskStats,
    round: u32,
    round_start: f64,
    rest_z: f32,
    lifted: bool,
    rest: RestTimer,
    needs_dirt: bool,
}

impl Wipe {
    pub fn new(scene: &Scene, seed: u64) -> Result<Self, TaskError> {
        let (sponge, spec) = find_object(scene, "wipe", &["sponge"])?;
        let half = match spec.shape {
            Shape::Box { size } => {
                Vector::new(size[0] as f32, size[1] as f32, size[2] as f32) * 0.5
            }
            ref s => Vector::new(
                s.footprint_radius() as f32,
                s.footprint_radius() as f32,
                s.height() as f32 / 2.0,
            ),
        };
        let table_top = scene.table_top() as f32;
        let c = spec.spawn.center;
        Ok(Self {
            sponge,
            half,
            table_top,
            dirt_center: Vector::new(
                c[0] as f32 + DIRT_OFFSET[0],
                c[1] as f32 + DIRT_OFFSET[1],
                table_top,
            ),
            marks: Vec::new(),
            respawner: Respawner::new(scene, sponge, spec, seed),
            edges: ClosureEdges::default(),
            stats: TaskStats::default(),
            round: 0,
            round_start: 0.0,
            rest_z: table_top,
            lifted: false,
            rest: RestTimer::default(),
            needs_dirt: true,
        })
    }

    fn lay_dirt(&mut self, sim: &mut Simulator) {
        for (_, m) in self.marks.drain(..) {
            if let Some(h) = m {
                sim.remove_marker(h);
            }
        }
        for i in 0..MARKS_X {
            for j in 0..MARKS_Y {
                let p = self.dirt_center
                    + Vector::new(
                        (i as f32 - (MARKS_X as f32 - 1.0) / 2.0) * MARK_SPACING,
                        (j as f32 - (MARKS_Y as f32 - 1.0) / 2.0) * MARK_SPACING,
                        0.001,
                    );
                let h = sim.add_marker(
                    SurfaceMaterial {
                        label: "dirt".into(),
                        color: [0.35, 0.22, 0.10],
                        reflectivity: 0.3,
                    },
                    Pose::from_translation(p),
                    Vector::new(0.014, 0.014, 0.001),
                );
                self.marks.push((p, Some(h)));
            }
        }
        self.rest_z = sim.object_pose(self.sponge).translation.z;
        self.needs_dirt = false;
    }

    fn cleaned(&self) -> usize {
        self.marks.iter().filter(|(_, m)| m.is_none()).count()
    }

    fn end(&mut self, outcome: Outcome, events: &mut Vec<TaskEvent>) {
        let score = self.cleaned() as f64 / self.marks.len().max(1) as f64;
        let success = outcome == Outcome::Completed && score >= SUCCESS_FRACTION;
        self.stats.close_round(
            &mut self.round,
            &mut self.respawner,
            outcome,
            success,
            score,
            events,
        );
        self.lifted = false;
        self.rest.reset();
        self.needs_dirt = true;
    }
}

impl Task for Wipe {
    fn kind(&self) -> TaskKind {
        TaskKind::Wipe
    }

    fn update(&mut self, sim: &mut Simulator) -> Vec<TaskEvent> {
        let mut events = Vec::new();
        let now = sim.time();
        self.edges.update(sim);
        if self.respawner.is_pending() {
            match self.respawner.try_place(sim) {
                Some((p, forced)) => events.push(TaskEvent::Respawn {
                    round: self.round,
                    position: p,
                    forced,
                }),
                None => return events,
            }
        }
        if self.needs_dirt {
            self.lay_dirt(sim);
            self.round_start = now;
            return events;
        }
        self.edges.count_attempts(
            sim,
            self.sponge,
            ATTEMPT_RADIUS,
            self.round,
            &mut self.stats,
            &mut events,
        );
        let pose = sim.object_pose(self.sponge);
        let held = holder(sim, self.sponge);
        if let (Some(h), false) = (held, self.lifted) {
            if pose.translation.z > self.rest_z + LIFT_HEIGHT {
                self.lifted = true;
                self.stats.lifts += 1;
                events.push(TaskEvent::Lifted {
                    round: self.round,
                    hand: h,
                });
            }
        }
        if held.is_some() {
            // The sponge's base frame is its bottom face centre.
            let bottom = pose.translation.z - self.table_top;
            if bottom < WIPE_HEIGHT {
                let inv = pose.inverse();
                for k in 0..self.marks.len() {
                    let (p, m) = self.marks[k];
                    if let Some(h) = m {
                        let local = inv.transform_point(p);
                        if local.x.abs() < self.half.x && local.y.abs() < self.half.y {
                            sim.remove_marker(h);
                            self.marks[k].1 = None;
                            events.push(TaskEvent::Cleaned {
                                round: self.round,
                                mark: k,
                            });
                        }
                    }
                }
            }
        }
        if self.lifted && held.is_none() {
            if self.rest.settled(sim, self.sponge, SETTLE_TIME) {
                self.end(Outcome::Completed, &mut events);
            }
        } else if now - self.round_start > ROUND_LIMIT {
            self.end(Outcome::Timeout, &mut events);
        }
        events
    }

    fn stats(&self) -> &TaskStats {
        &self.stats
    }

    fn scene(&self, _sim: &Simulator) -> TaskScene {
        TaskScene {
            object: self.sponge,
            goal: self.dirt_center,
            marks: self
                .marks
                .iter()
                .filter(|(_, m)| m.is_some())
                .map(|(p, _)| *p)
                .collect(),
            resetting: self.respawner.is_pending() || self.needs_dirt,
            round: self.round,
        }
    }
}
