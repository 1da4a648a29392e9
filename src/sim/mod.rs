//! The Rapier simulator of the GR1 on its cart in a scene.
//!
//! [`Simulator`] owns the physics world, the robot ([`robot`]) and the environment ([`world`]). It
//! advances in fixed physics steps; joint targets arrive once per control period and are followed
//! by a first-order hold. Given the same scene instance, configuration and command sequence, the
//! state is bit-identical run to run (single-threaded Rapier is deterministic).

pub mod grasp;
pub mod robot;
pub mod task;
pub mod world;

use std::collections::HashMap;

use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::robot::{JointLayout, LinkId, RobotError, RobotModel, Side};
use crate::scene::{Scene, SceneInstance};

pub use grasp::{GraspConfig, Held};
pub use world::{EnvObject, SurfaceMaterial};

/// Collision groups: robot links touch the environment only; the cart touches loose objects only.
pub const GROUP_ROBOT: Group = Group::GROUP_1;
pub const GROUP_ENV: Group = Group::GROUP_2;
pub const GROUP_CART: Group = Group::GROUP_3;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("robot model unsuitable for the simulator: {0}")]
    Model(String),
    #[error("invalid simulator configuration: field `{field}` = {value}: {reason}")]
    Config {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error("invalid simulator configuration: {0}")]
    Invalid(#[from] crate::util::InvalidConfig),
    #[error("command has {got} values, the layout has {expected}")]
    CommandWidth { expected: usize, got: usize },
    #[error("command channel '{channel}' is {value}: not a finite number")]
    NonFinite { channel: String, value: f32 },
    #[error("the simulation diverged at t = {time:.3} s (joint '{joint}' is {value})")]
    Diverged {
        time: f64,
        joint: String,
        value: f32,
    },
}

/// Physics settings. Defaults are the measured fast-and-faithful set-up (see `robot`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Control period the physics step divides evenly (s); 1/15 s as in the paper.
    pub control_period: f64,
    /// Physics steps per control period: 16 gives a 4.17 ms step (see ARCHITECTURE.md for the
    /// measured choice; 24 gives 2.78 ms, 32 gives 2.08 ms).
    pub substeps: u32,
    /// Rapier solver iterations; 1 suffices because the servos are implicit springs.
    pub solver_iterations: usize,
    /// Reassemble and refactorise the arms' joint-space mass matrices every this many physics
    /// steps, reusing them in between (1: every step, exact). An approximation measured for
    /// issue 16 (`idp3 bench sim --mass-matrix-period N`); see ARCHITECTURE.md for what it gave.
    /// Left out of the serialised config at 1, so configs (and the run caches keyed by them)
    /// read as they did before the option existed.
    #[serde(skip_serializing_if = "is_every_step")]
    pub mass_matrix_period: u32,
    /// Servo bandwidth (rad/s) of the arm joints: kp = I w^2, kd = 2 I w for the load inertia I.
    pub arm_omega: f32,
    /// Servo bandwidth (rad/s) of the waist and head joints.
    pub trunk_omega: f32,
    /// Finger joints reach their effort limit at this position error (rad): kp = effort / error.
    pub hand_saturation_error: f32,
    /// Gravity feed-forward in the arm servos (as the real robot's servo controller does).
    pub gravity_compensation: bool,
    /// How closed hands hold objects (see [`grasp`]).
    pub grasp: GraspConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            control_period: 1.0 / 15.0,
            substeps: 16,
            solver_iterations: 1,
            mass_matrix_period: 1,
            arm_omega: 60.0,
            trunk_omega: 60.0,
            hand_saturation_error: 0.3,
            gravity_compensation: true,
            grasp: GraspConfig::default(),
        }
    }
}

fn is_every_step(period: &u32) -> bool {
    *period == 1
}

impl SimConfig {
    pub fn dt(&self) -> f64 {
        self.control_period / self.substeps as f64
    }

    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field, value: String, reason| {
            Err(SimError::Config {
                field,
                value,
                reason,
            })
        };
        if !(self.control_period > 0.0 && self.control_period.is_finite()) {
            return bad(
                "control_period",
                self.control_period.to_string(),
                "must be positive",
            );
        }
        if self.substeps == 0 {
            return bad("substeps", "0".into(), "must be at least 1");
        }
        if self.solver_iterations == 0 {
            return bad("solver_iterations", "0".into(), "must be at least 1");
        }
        if self.mass_matrix_period == 0 {
            return bad("mass_matrix_period", "0".into(), "must be at least 1");
        }
        for (f, v) in [
            ("arm_omega", self.arm_omega),
            ("trunk_omega", self.trunk_omega),
            ("hand_saturation_error", self.hand_saturation_error),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(f, v.to_string(), "must be positive");
            }
        }
        self.grasp.validate()?;
        Ok(())
    }
}

/// The initial joint pose: iDP3's deployment start pose (arms forward, elbows bent, hands open).
pub fn initial_pose(model: &RobotModel, layout: &JointLayout) -> Vec<f32> {
    let mut channels = vec![0.0f32; layout.len()];
    for (i, c) in layout.channels().iter().enumerate() {
        channels[i] = match c.name {
            "left_shoulder_pitch" | "right_shoulder_pitch" => -std::f32::consts::PI / 12.0,
            "left_elbow_pitch" | "right_elbow_pitch" => -1.6,
            "left_shoulder_roll" => 0.1,
            "right_shoulder_roll" => -0.1,
            "head_pitch" => 0.35,
            n if n.contains("_hand_") => 1.0,
            _ => 0.0,
        }
    }
    joint_targets_from_channels(model, layout, &channels)
}

/// Converts channel values into joint-id-indexed joint targets, with mimic joints following their
/// masters and every target clamped to its joint limits.
pub fn joint_targets_from_channels(
    model: &RobotModel,
    layout: &JointLayout,
    channels: &[f32],
) -> Vec<f32> {
    let mut q = vec![0.0f32; model.joints.len()];
    for (c, v) in layout.channels().iter().zip(channels) {
        q[c.joint] = c.unit.to_joint(*v);
    }
    for (j, js) in model.joints.iter().enumerate() {
        if let Some(m) = js.mimic {
            q[j] = m.multiplier * q[m.master] + m.offset;
        }
    }
    clamp_to_joint_limits(model, &mut q);
    q
}

/// Clamps joint-id-indexed positions to their joints' limits.
fn clamp_to_joint_limits(model: &RobotModel, q: &mut [f32]) {
    for (v, js) in q.iter_mut().zip(&model.joints) {
        if let Some(l) = js.limits {
            *v = v.clamp(l.lower, l.upper);
        }
    }
}

/// Running sums of squared tracking errors per joint.
#[derive(Clone, Debug, Default)]
pub struct TrackingStats {
    pub sum_sq: Vec<f64>,
    pub samples: u64,
}

impl TrackingStats {
    /// RMS over the given joints pooled.
    pub fn rms(&self, joints: &[usize]) -> f64 {
        if self.samples == 0 || joints.is_empty() {
            return 0.0;
        }
        (joints.iter().map(|&j| self.sum_sq[j]).sum::<f64>()
            / (self.samples as f64 * joints.len() as f64))
            .sqrt()
    }

    pub fn joint_rms(&self, joint: usize) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            (self.sum_sq[joint] / self.samples as f64).sqrt()
        }
    }
}

/// The simulated world.
pub struct Simulator {
    pub(crate) world: PhysicsWorld,
    pub(crate) robot: robot::SimRobot,
    pub(crate) env: world::Environment,
    layout: JointLayout,
    config: SimConfig,
    time: f64,
    steps: u64,
    collider_links: HashMap<ColliderHandle, (LinkId, usize)>,
    tracking: TrackingStats,
    tracked: Vec<usize>,
    contact_sum: u64,
    robot_contact_sum: u64,
    contact_samples: u64,
    grasp: grasp::GraspState,
}

impl Simulator {
    /// Builds the world of `instance` (one draw of `scene`) with `model` at its initial pose.
    pub fn new(
        scene: &Scene,
        instance: &SceneInstance,
        model: RobotModel,
        config: SimConfig,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = config.dt() as f32;
        world.integration_parameters.num_solver_iterations = config.solver_iterations;
        let layout = JointLayout::state32(&model)?;
        let q0 = initial_pose(&model, &layout);
        let cart_pose = Pose::from_parts(
            Vector::new(instance.cart_x as f32, instance.cart_y as f32, 0.0),
            Rotation::from_rotation_z(instance.cart_yaw as f32),
        );
        let mut collider_links = HashMap::new();
        let robot = robot::SimRobot::build(
            &mut world,
            model,
            cart_pose,
            instance.lift as f32,
            &q0,
            &config,
            &mut collider_links,
        )?;
        let grasp = grasp::GraspState::new(&robot.model, config.grasp.clone())?;
        let env = world::Environment::build(&mut world, scene, instance);
        let n = robot.model.joints.len();
        let tracked = robot.servoed_joints().collect();
        Ok(Self {
            world,
            robot,
            env,
            layout,
            config,
            time: 0.0,
            steps: 0,
            collider_links,
            tracking: TrackingStats {
                sum_sq: vec![0.0; n],
                samples: 0,
            },
            tracked,
            contact_sum: 0,
            robot_contact_sum: 0,
            contact_samples: 0,
            grasp,
        })
    }

    pub fn model(&self) -> &RobotModel {
        &self.robot.model
    }

    /// The 32-channel layout of commands and state.
    pub fn layout(&self) -> &JointLayout {
        &self.layout
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn dt(&self) -> f64 {
        self.config.dt()
    }

    /// Sets new joint targets (32 channels) reached by a linear ramp over `duration` seconds.
    pub fn command(&mut self, channels: &[f32], duration: f64) -> Result<(), SimError> {
        if channels.len() != self.layout.len() {
            return Err(SimError::CommandWidth {
                expected: self.layout.len(),
                got: channels.len(),
            });
        }
        if let Some((c, v)) = self
            .layout
            .channels()
            .iter()
            .zip(channels)
            .find(|(_, v)| !v.is_finite())
        {
            return Err(SimError::NonFinite {
                channel: c.name.to_string(),
                value: *v,
            });
        }
        let next = joint_targets_from_channels(&self.robot.model, &self.layout, channels);
        self.command_joints(next, duration);
        Ok(())
    }

    /// Sets joint-id-indexed targets directly, ramped over `duration`. Each target is clamped to
    /// its joint's range, as a servo's soft limit does: a reference beyond it would press the
    /// joint into its limit with up to the full effort, which the single-iteration limit
    /// constraint lets through by a hundredth of a radian or more at the 4.17 ms step.
    pub fn command_joints(&mut self, mut next: Vec<f32>, duration: f64) {
        clamp_to_joint_limits(&self.robot.model, &mut next);
        let r = &self.robot.reference;
        let prev: Vec<f32> = (0..next.len()).map(|j| r.at(j, self.time).0).collect();
        self.robot.reference = robot::ServoReference {
            prev,
            next,
            start: self.time,
            duration,
        };
    }

    /// One physics step.
    pub fn step(&mut self) -> Result<(), SimError> {
        let dt = self.config.dt();
        let t_end = self.time + dt;
        self.robot.pre_step(&mut self.world, t_end, dt as f32);
        self.update_grasps();
        self.world.step();
        self.robot.read_arm_state(&self.world);
        self.time = t_end;
        self.steps += 1;
        for &j in &self.tracked {
            let q = self.robot.q[j];
            if !q.is_finite() {
                return Err(SimError::Diverged {
                    time: self.time,
                    joint: self.robot.model.joints[j].name.clone(),
                    value: q,
                });
            }
            let e = (q - self.robot.reference.at(j, t_end).0) as f64;
            self.tracking.sum_sq[j] += e * e;
        }
        self.tracking.samples += 1;
        Ok(())
    }

    /// Steps until `seconds` more simulated time has passed (whole steps).
    pub fn advance(&mut self, seconds: f64) -> Result<(), SimError> {
        let n = (seconds / self.config.dt()).round() as u64;
        for _ in 0..n {
            self.step()?;
        }
        self.sample_contacts();
        Ok(())
    }

    /// Counts active contact pairs now (all, and robot-environment), for the mean contact count.
    pub fn sample_contacts(&mut self) {
        let (all, robot) = self.contact_counts();
        self.contact_sum += all as u64;
        self.robot_contact_sum += robot as u64;
        self.contact_samples += 1;
    }

    /// Active contact pairs now: (all pairs, pairs involving a robot link).
    pub fn contact_counts(&self) -> (usize, usize) {
        let mut all = 0;
        let mut robot = 0;
        for pair in self.world.narrow_phase.contact_pairs() {
            if !pair.has_any_active_contact() {
                continue;
            }
            all += 1;
            let is_robot = |h: ColliderHandle| {
                self.world
                    .colliders
                    .get(h)
                    .map(|c| robot::SimRobot::is_robot_group(c.collision_groups()))
                    .unwrap_or(false)
            };
            if is_robot(pair.collider1) || is_robot(pair.collider2) {
                robot += 1;
            }
        }
        (all, robot)
    }

    /// Mean contact counts over the samples taken: (all pairs, robot-environment pairs).
    pub fn mean_contacts(&self) -> (f64, f64) {
        if self.contact_samples == 0 {
            return (0.0, 0.0);
        }
        let n = self.contact_samples as f64;
        (
            self.contact_sum as f64 / n,
            self.robot_contact_sum as f64 / n,
        )
    }

    /// Measured channel positions (32-d iDP3 state).
    pub fn channel_positions(&self) -> Vec<f32> {
        self.layout
            .channels()
            .iter()
            .map(|c| c.unit.from_joint(self.robot.q[c.joint]))
            .collect()
    }

    /// Measured channel velocities (channel units per second).
    pub fn channel_velocities(&self) -> Vec<f32> {
        self.layout
            .channels()
            .iter()
            .map(|c| c.unit.speed_from_joint(self.robot.qd[c.joint]))
            .collect()
    }

    /// Measured joint positions indexed by joint id.
    pub fn joint_positions(&self) -> &[f32] {
        &self.robot.q
    }

    /// Current servo reference (joint-id indexed) at the current time.
    pub fn joint_reference(&self) -> Vec<f32> {
        (0..self.robot.q.len())
            .map(|j| self.robot.reference.at(j, self.time).0)
            .collect()
    }

    /// World pose of a robot link.
    pub fn link_pose(&self, link: LinkId) -> Pose {
        self.robot.link_pose(&self.world.bodies, link)
    }

    /// The loose objects of the scene, in scene order.
    pub fn objects(&self) -> &[EnvObject] {
        &self.env.objects
    }

    /// World pose of a loose object's base frame.
    pub fn object_pose(&self, index: usize) -> Pose {
        *self.world.bodies[self.env.objects[index].body].position()
    }

    /// Linear speed of a loose object (m/s).
    pub fn object_speed(&self, index: usize) -> f32 {
        self.world.bodies[self.env.objects[index].body]
            .linvel()
            .length()
    }

    /// Moves a loose object to a new resting pose (respawn after a round).
    pub fn place_object(&mut self, index: usize, position: [f64; 3], yaw: f64) {
        for k in 0..2 {
            if self.grasp.hands[k].held.map(|h| h.object) == Some(index) {
                self.grasp.hands[k].held = None;
            }
        }
        // Put down away from the hands: it touches the robot again at once.
        self.grasp.releasing.retain(|&(o, _)| o != index);
        let c = self.env.objects[index].collider;
        if self.env.objects[index].kind != "particle" {
            self.world.colliders[c].set_collision_groups(world::env_groups());
        }
        let b = &mut self.world.bodies[self.env.objects[index].body];
        b.set_position(
            Pose::from_parts(
                Vector::new(
                    position[0] as f32,
                    position[1] as f32,
                    position[2] as f32 + world::REST_CLEARANCE,
                ),
                Rotation::from_rotation_z(yaw as f32),
            ),
            true,
        );
        b.set_linvel(Vector::ZERO, true);
        b.set_angvel(Vector::ZERO, true);
    }

    /// The hand's commanded closure now (0 open, 1 closed): the mean commanded flexion of its four
    /// fingers, which is what the grasp assist and the task monitors read.
    pub fn hand_closure(&self, side: Side) -> f32 {
        let slot = &self.grasp.hands[side.index()];
        slot.closure(|j| self.robot.reference.at(j, self.time).0)
    }

    /// World position of a hand's grasp point ([`grasp::grasp_offset`]).
    pub fn grasp_point(&self, side: Side) -> Vector {
        let slot = &self.grasp.hands[side.index()];
        self.link_pose(slot.link)
            .transform_point(grasp::grasp_offset(side))
    }

    /// What a hand holds.
    pub fn held(&self, side: Side) -> Option<Held> {
        self.grasp.hands[side.index()].held
    }

    /// Distance (m) from a world point to a loose object's surface (0 inside).
    pub fn distance_to_object(&self, index: usize, point: Vector) -> f32 {
        let o = &self.env.objects[index];
        // From the body's pose: a collider's own pose is only synchronised during a step, and
        // an object placed since then must be measured where it now is.
        let collider = &self.world.colliders[o.collider];
        let pose = *self.world.bodies[o.body].position()
            * collider
                .position_wrt_parent()
                .copied()
                .unwrap_or(Pose::IDENTITY);
        grasp::distance_to(collider, pose, point)
    }

    /// Adds a loose object (a task prop) standing with its base at `position`; returns its index.
    pub fn add_object(&mut self, object: &crate::scene::Object, position: [f32; 3]) -> usize {
        let pose = Pose::from_translation(Vector::new(position[0], position[1], position[2]));
        self.env.add_object(&mut self.world, object, pose)
    }

    /// Adds a visual-only marker box (seen by the sensor, touched by nothing).
    pub fn add_marker(
        &mut self,
        material: SurfaceMaterial,
        pose: Pose,
        half: Vector,
    ) -> ColliderHandle {
        self.env.add_marker(&mut self.world, material, pose, half)
    }

    /// Removes a marker added by [`Self::add_marker`].
    pub fn remove_marker(&mut self, marker: ColliderHandle) {
        self.world.colliders.remove(
            marker,
            &mut self.world.islands,
            &mut self.world.bodies,
            &mut self.world.soft_bodies,
            false,
        );
    }

    /// Lets go of a held object: it touches the robot again once it is clear of the hand (see
    /// [`Self::restore_released`]), so a cup let go among the fingers is not flung by them.
    fn let_go(&mut self, object: usize, side: Side) {
        tracing::debug!(
            time = self.time,
            object,
            ?side,
            tilt = task::tilt(self, object),
            "grasp: let go"
        );
        self.grasp.releasing.push((object, side));
    }

    /// Opening fingers leave an object with the motion it shares with the hand: the hand's
    /// velocity at its centre of mass and the hand's spin. The attachment's corrections (toward
    /// the pose in the hand, against the table a held object is pressed onto) are not motion the
    /// object had; kept, they tip a tall bottle over the moment it is set down.
    fn move_with_hand(&mut self, object: usize, link: LinkId) {
        let body = self.env.objects[object].body;
        let (v, w) = self.hand_motion_at(link, self.world.bodies[body].center_of_mass());
        let b = &mut self.world.bodies[body];
        b.set_linvel(v, true);
        b.set_angvel(w, true);
    }

    /// The velocity of hand `link` at world point `point`, and its spin: how an object rigidly
    /// in that hand would move.
    fn hand_motion_at(&self, link: LinkId, point: Vector) -> (Vector, Vector) {
        let hand = self.robot.link_bodies[link]
            .expect("every link has a body")
            .handle;
        let hb = &self.world.bodies[hand];
        (hb.velocity_at_point(point), hb.angvel())
    }

    /// Released objects clear of the hand that let them go collide with the robot again.
    fn restore_released(&mut self) {
        const CLEAR: f32 = 0.06;
        let mut k = 0;
        while k < self.grasp.releasing.len() {
            let (o, side) = self.grasp.releasing[k];
            let still_held = self
                .grasp
                .hands
                .iter()
                .any(|h| h.held.map(|h| h.object) == Some(o));
            if still_held {
                self.grasp.releasing.swap_remove(k);
            } else if self.distance_to_object(o, self.grasp_point(side)) > CLEAR {
                let c = self.env.objects[o].collider;
                self.world.colliders[c].set_collision_groups(world::env_groups());
                self.grasp.releasing.swap_remove(k);
            } else {
                k += 1;
            }
        }
    }

    /// Whether the thumb and at least one finger of `slot`'s hand touch collider `c` now.
    fn pinches(&self, slot: &grasp::HandSlot, c: ColliderHandle) -> bool {
        let (mut thumb, mut finger) = (false, false);
        for pair in self.world.narrow_phase.contact_pairs_with(c) {
            if !pair.has_any_active_contact() {
                continue;
            }
            let other = if pair.collider1 == c {
                pair.collider2
            } else {
                pair.collider1
            };
            if let Some(&(link, _)) = self.collider_links.get(&other) {
                thumb |= slot.thumb_links.contains(&link);
                finger |= slot.finger_links.contains(&link);
            }
        }
        thumb && finger
    }

    /// The grasp assist, once per physics step before it (see [`grasp`]): closure edges, captures
    /// by contact, the force-limited hold, slips and releases.
    fn update_grasps(&mut self) {
        if !self.grasp.config.enabled {
            return;
        }
        self.restore_released();
        let t = self.time;
        let dt = self.config.dt() as f32;
        let cfg = self.grasp.config.clone();
        for k in 0..2 {
            let slot = &self.grasp.hands[k];
            let side = slot.side;
            let closure = slot.closure(|j| self.robot.reference.at(j, t).0);
            if closure < cfg.release_at {
                self.grasp.hands[k].closed_since = None;
            } else if closure >= cfg.close_at && slot.closed_since.is_none() {
                self.grasp.hands[k].closed_since = Some(t);
            }
            let slot = &self.grasp.hands[k];
            let hand = self.robot.link_pose(&self.world.bodies, slot.link);
            match slot.held {
                Some(h) if closure < cfg.release_at => {
                    self.grasp.hands[k].held = None;
                    self.move_with_hand(h.object, self.grasp.hands[k].link);
                    self.let_go(h.object, side);
                }
                Some(h) => {
                    let target = hand * h.relative;
                    let (v_ff, w_ff) = self.hand_motion_at(slot.link, target.translation);
                    let b = &mut self.world.bodies[self.env.objects[h.object].body];
                    let pose = *b.position();
                    let lag = target.translation - pose.translation;
                    let mut h = h;
                    if lag.length() > cfg.slip_distance {
                        // Held back (by the table, a wall, its load) beyond what friction holds:
                        // it slides in the fingers and is held where it now is.
                        let relative = hand.inverse() * pose;
                        h.relative = Pose::from_parts(relative.translation, h.relative.rotation);
                        self.grasp.hands[k].held = Some(h);
                        let point = hand.transform_point(grasp::grasp_offset(side));
                        if self.distance_to_object(h.object, point) > cfg.capture_distance {
                            tracing::debug!(time = t, object = h.object, "grasp: slipped out");
                            self.grasp.hands[k].held = None;
                            self.let_go(h.object, side);
                        }
                        continue;
                    }
                    tracing::trace!(
                        time = t,
                        object = h.object,
                        lag = lag.length(),
                        tilt = (pose.rotation * Vector::Z).z.clamp(-1.0, 1.0).acos(),
                        hand_tilt = (hand.rotation * Vector::X).z.clamp(-1.0, 1.0).acos(),
                        "grasp: holding"
                    );
                    let m = b.mass().max(1e-4);
                    let (v, w) = (b.linvel(), b.angvel());
                    let gravity = self.world.gravity;
                    // Back toward its place in the hand within one step, or over `hold_response`.
                    let response = cfg.hold_response.max(dt);
                    let dv = (lag / response + v_ff - v - gravity * dt)
                        .clamp_length_max(cfg.hold_force * dt / m);
                    b.set_linvel(v + dv, true);
                    let twist = target.rotation * pose.rotation.inverse();
                    let twist = if twist.w < 0.0 { -twist } else { twist };
                    let angle = twist.to_scaled_axis();
                    if angle.length() > cfg.slip_angle {
                        // Twisted in the fingers beyond their grip (a tilted cup set down on the
                        // table rights itself): it pivots and is held there.
                        let relative = hand.inverse() * pose;
                        h.relative = Pose::from_parts(h.relative.translation, relative.rotation);
                        self.grasp.hands[k].held = Some(h);
                        continue;
                    }
                    let inv = b.mass_properties().local_mprops.inv_principal_inertia;
                    let inertia = [inv.x, inv.y, inv.z]
                        .iter()
                        .filter(|&&i| i > 0.0)
                        .map(|&i| 1.0 / i)
                        .fold(1e-6f32, f32::max);
                    let dw =
                        (angle / dt + w_ff - w).clamp_length_max(cfg.hold_torque * dt / inertia);
                    b.set_angvel(w + dw, true);
                }
                None => {
                    let in_window = slot
                        .closed_since
                        .is_some_and(|t0| t - t0 <= cfg.close_window);
                    if !in_window {
                        continue;
                    }
                    let point = hand.transform_point(grasp::grasp_offset(side));
                    let taken: Vec<usize> = self
                        .grasp
                        .hands
                        .iter()
                        .filter_map(|s| s.held.map(|h| h.object))
                        .collect();
                    let slot = &self.grasp.hands[k];
                    let best = (0..self.env.objects.len())
                        .filter(|o| !taken.contains(o) && self.env.objects[*o].kind != "particle")
                        .map(|o| (o, self.distance_to_object(o, point)))
                        .filter(|&(_, d)| d <= cfg.capture_distance)
                        .filter(|&(o, _)| {
                            !cfg.require_contact || self.pinches(slot, self.env.objects[o].collider)
                        })
                        .min_by(|a, b| a.1.total_cmp(&b.1));
                    if let Some((o, _)) = best {
                        let obj = &self.env.objects[o];
                        let relative = hand.inverse() * *self.world.bodies[obj.body].position();
                        // A held object does not touch the robot: the fingers would fight the
                        // attachment. It still touches the world.
                        self.world.colliders[obj.collider]
                            .set_collision_groups(world::held_groups());
                        self.grasp.releasing.retain(|&(r, _)| r != o);
                        tracing::debug!(
                            time = t,
                            object = o,
                            ?side,
                            // How far the grasp point is from the object's axis.
                            off_axis = {
                                let l = relative.inverse_transform_point(grasp::grasp_offset(side));
                                (l.x * l.x + l.y * l.y).sqrt()
                            },
                            "grasp: taken"
                        );
                        let slot = &mut self.grasp.hands[k];
                        slot.captures += 1;
                        slot.held = Some(grasp::Held {
                            object: o,
                            capture: slot.captures,
                            relative,
                        });
                    }
                }
            }
        }
    }

    /// Tracking statistics since the last reset.
    pub fn tracking(&self) -> &TrackingStats {
        &self.tracking
    }

    /// Starts a fresh tracking and contact window (e.g. after a warm-up).
    pub fn reset_stats(&mut self) {
        self.tracking.sum_sq.iter_mut().for_each(|s| *s = 0.0);
        self.tracking.samples = 0;
        self.contact_sum = 0;
        self.robot_contact_sum = 0;
        self.contact_samples = 0;
    }

    /// Servo gains of a joint (kp, kd).
    pub fn joint_gains(&self, joint: usize) -> Option<(f32, f32)> {
        self.robot.gains(joint)
    }

    /// The link a collider belongs to, if it is part of the robot or cart.
    pub fn collider_link(&self, collider: ColliderHandle) -> Option<LinkId> {
        self.collider_links.get(&collider).map(|(l, _)| *l)
    }

    /// The link and the index of its URDF shape that a robot or cart collider stands for.
    pub fn collider_shape(&self, collider: ColliderHandle) -> Option<(LinkId, usize)> {
        self.collider_links.get(&collider).copied()
    }

    /// A digest of the full dynamic state (every body pose and velocity, bit-exact), for determinism checks.
    pub fn state_digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |x: f32| {
            for b in x.to_bits().to_le_bytes() {
                h ^= b as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (_, b) in self.world.bodies.iter() {
            let p = b.position();
            for v in [
                p.translation.x,
                p.translation.y,
                p.translation.z,
                p.rotation.x,
                p.rotation.y,
                p.rotation.z,
                p.rotation.w,
            ] {
                eat(v);
            }
            let (lv, av) = (b.linvel(), b.angvel());
            for v in [lv.x, lv.y, lv.z, av.x, av.y, av.z] {
                eat(v);
            }
        }
        h
    }
}

impl Simulator {
    /// Every collider in the world with its handle (robot, cart and environment).
    pub fn world_colliders(&self) -> impl Iterator<Item = (ColliderHandle, &Collider)> {
        self.world.colliders.iter()
    }

    /// The surface material of a collider (environment colliders; robot links are shaded by link).
    pub fn collider_material(&self, collider: &Collider) -> Option<&SurfaceMaterial> {
        if collider.user_data == world::ROBOT_USER_DATA {
            return None;
        }
        self.env.materials.get(collider.user_data as usize)
    }
}
