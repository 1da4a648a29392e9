//! Pour: pour small particles from a held cup into a bowl.
//!
//! Rules: at the start of every round [`PARTICLES`] balls are stacked inside the cup. A grasp
//! attempt is counted as in Pick&Place. The round ends once the cup has been lifted and then let
//! go and has come to rest (or it tips over on the table, or after [`ROUND_LIMIT`] seconds). Its
//! score is the fraction of particles that then lie inside the bowl (within its rim radius and
//! below its rim height); the round is a success when the score is at least
//! [`SUCCESS_FRACTION`]. The cup then respawns and is refilled; the bowl stays.

use rapier3d::math::Vector;

use super::{
    find_object, holder, tilt, ClosureEdges, Outcome, Respawner, RestTimer, Task, TaskError,
    TaskEvent, TaskKind, TaskScene, TaskStats, ATTEMPT_RADIUS,
};
use crate::scene::{Object, Scene, Shape, Spawn};
use crate::sim::Simulator;

pub const PARTICLES: usize = 12;
pub const PARTICLE_RADIUS: f64 = 0.008;
pub const PARTICLE_MASS: f64 = 0.002;
pub const ROUND_LIMIT: f64 = 45.0;
pub const SUCCESS_FRACTION: f64 = 0.5;
const LIFT_HEIGHT: f32 = 0.02;
/// Thickness of the cup floor the particles stand on (the scene format's default wall).
const CUP_FLOOR: f32 = 0.004;
const SETTLE_TIME: f64 = 0.5;

pub struct Pour {
    cup: usize,
    cup_inner_radius: f32,
    bowl: usize,
    bowl_radius: f32,
    bowl_height: f32,
    particle: Object,
    particles: Vec<usize>,
    respawner: Respawner,
    edges: ClosureEdges,
    stats: TaskStats,
    round: u32,
    round_start: f64,
    rest_z: f32,
    lifted: bool,
    rest: RestTimer,
    needs_fill: bool,
}

impl Pour {
    pub fn new(scene: &Scene, seed: u64) -> Result<Self, TaskError> {
        let (cup, spec) = find_object(scene, "pour", &["cup", "mug"])?;
        let (bowl, bowl_spec) = find_object(scene, "pour", &["bowl"])?;
        let cup_inner_radius = match spec.shape {
            Shape::Cup { radius, wall, .. } | Shape::Mug { radius, wall, .. } => {
                (radius - wall) as f32
            }
            _ => 0.03,
        };
        let (bowl_radius, bowl_height) = match bowl_spec.shape {
            Shape::Bowl { radius, height, .. } => (radius as f32, height as f32),
            ref s => (s.footprint_radius() as f32, s.height() as f32),
        };
        let particle = Object {
            name: "particle".into(),
            kind: "particle".into(),
            shape: Shape::Ball {
                radius: PARTICLE_RADIUS,
            },
            mass: PARTICLE_MASS,
            friction: 0.4,
            color: [0.95, 0.80, 0.20],
            reflectivity: 0.6,
            spawn: Spawn {
                center: [0.0, 0.0],
                size: [0.0, 0.0],
                yaw: [0.0, 0.0],
                z: None,
            },
        };
        Ok(Self {
            cup,
            cup_inner_radius,
            bowl,
            bowl_radius,
            bowl_height,
            particle,
            particles: Vec::new(),
            respawner: Respawner::new(scene, cup, spec, seed),
            edges: ClosureEdges::default(),
            stats: TaskStats::default(),
            round: 0,
            round_start: 0.0,
            rest_z: 0.0,
            lifted: false,
            rest: RestTimer::default(),
            needs_fill: true,
        })
    }

    /// Stacks the particles inside the cup: rings of three per layer.
    fn fill(&mut self, sim: &mut Simulator) {
        let c = sim.object_pose(self.cup).translation;
        let r = (self.cup_inner_radius - PARTICLE_RADIUS as f32 - 0.002).max(0.0);
        let d = 2.0 * PARTICLE_RADIUS as f32 + 0.002;
        for k in 0..PARTICLES {
            let layer = (k / 3) as f32;
            let third = std::f32::consts::FRAC_PI_3;
            let a = (k % 3) as f32 * 2.0 * third + layer * third;
            let p = [
                c.x + r * 0.6 * a.cos(),
                c.y + r * 0.6 * a.sin(),
                c.z + CUP_FLOOR + PARTICLE_RADIUS as f32 + 0.002 + layer * d,
            ];
            if k < self.particles.len() {
                sim.place_object(
                    self.particles[k],
                    [p[0] as f64, p[1] as f64, p[2] as f64],
                    0.0,
                );
            } else {
                let i = sim.add_object(&self.particle, p);
                self.particles.push(i);
            }
        }
        self.rest_z = c.z;
        self.needs_fill = false;
    }

    /// Fraction of particles inside the bowl now.
    pub fn fraction_in_bowl(&self, sim: &Simulator) -> f64 {
        let b = sim.object_pose(self.bowl).translation;
        let inside = self
            .particles
            .iter()
            .filter(|&&i| {
                let p = sim.object_pose(i).translation;
                let horizontal = ((p.x - b.x).powi(2) + (p.y - b.y).powi(2)).sqrt();
                horizontal < self.bowl_radius && p.z > b.z - 0.01 && p.z < b.z + self.bowl_height
            })
            .count();
        inside as f64 / self.particles.len().max(1) as f64
    }

    fn end(&mut self, sim: &Simulator, outcome: Outcome, events: &mut Vec<TaskEvent>) {
        let score = self.fraction_in_bowl(sim);
        if tracing::enabled!(tracing::Level::TRACE) {
            let b = sim.object_pose(self.bowl).translation;
            for &i in &self.particles {
                tracing::trace!(particle = ?(sim.object_pose(i).translation - b), "relative to the bowl");
            }
        }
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
        self.needs_fill = true;
    }
}

impl Task for Pour {
    fn kind(&self) -> TaskKind {
        TaskKind::Pour
    }

    fn update(&mut self, sim: &mut Simulator) -> Vec<TaskEvent> {
        let mut events = Vec::new();
        let now = sim.time();
        self.edges.update(sim);
        if self.respawner.is_pending() {
            if let Some((p, forced)) = self.respawner.try_place(sim) {
                events.push(TaskEvent::Respawn {
                    round: self.round,
                    position: p,
                    forced,
                });
            } else {
                return events;
            }
        }
        if self.needs_fill {
            self.fill(sim);
            self.round_start = now;
            return events;
        }
        self.edges.count_attempts(
            sim,
            self.cup,
            ATTEMPT_RADIUS,
            self.round,
            &mut self.stats,
            &mut events,
        );
        let p = sim.object_pose(self.cup).translation;
        let held = holder(sim, self.cup);
        if tracing::enabled!(tracing::Level::TRACE) {
            let vmax = self
                .particles
                .iter()
                .map(|&i| sim.object_speed(i))
                .fold(0.0f32, f32::max);
            let b = sim.object_pose(self.bowl).translation;
            let lowest = self
                .particles
                .iter()
                .map(|&i| sim.object_pose(i).translation.z - b.z)
                .fold(f32::MAX, f32::min);
            tracing::trace!(time = now, vmax, held = ?held, cup_tilt = tilt(sim, self.cup), cup_from_bowl = ?(p - b), lowest, "particles");
        }
        if let (Some(h), false) = (held, self.lifted) {
            if p.z > self.rest_z + LIFT_HEIGHT {
                self.lifted = true;
                self.stats.lifts += 1;
                events.push(TaskEvent::Lifted {
                    round: self.round,
                    hand: h,
                });
            }
        }
        if held.is_none() && tilt(sim, self.cup) > std::f32::consts::FRAC_PI_4 {
            self.end(sim, Outcome::KnockedOver, &mut events);
        } else if self.lifted && held.is_none() {
            if self.rest.settled(sim, self.cup, SETTLE_TIME) {
                self.end(sim, Outcome::Completed, &mut events);
            }
        } else if now - self.round_start > ROUND_LIMIT {
            self.end(sim, Outcome::Timeout, &mut events);
        }
        events
    }

    fn stats(&self) -> &TaskStats {
        &self.stats
    }

    fn scene(&self, sim: &Simulator) -> TaskScene {
        let b = sim.object_pose(self.bowl).translation;
        TaskScene {
            object: self.cup,
            goal: Vector::new(b.x, b.y, b.z),
            marks: Vec::new(),
            resetting: self.respawner.is_pending() || self.needs_fill,
            round: self.round,
        }
    }
}
