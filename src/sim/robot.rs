//! The GR1-on-cart robot inside Rapier, and its joint servos.
//!
//! Design (measured in `../shared/reference/rapier-speed.md`, re-measured by `idp3 bench sim`):
//! - The cart is a fixed body; the lift joint places the pelvis at the episode's height.
//! - Pelvis, waist and head are kinematic bodies. Their six joints are servoed by a joint-space PD
//!   model (backward Euler, load inertia from the URDF, effort-limited), and the bodies follow by
//!   forward kinematics. The torso therefore does not react to arm and contact forces (the real
//!   waist servos are stiff; a dynamic waist costs about 30 percent of the step rate).
//! - Each arm with its Inspire hand is its own reduced-coordinate multibody (7 arm + 12 hand DoF),
//!   rooted on a fixed mount that is teleported to the torso pose every step. Fixed, not kinematic,
//!   roots avoid Rapier 0.36's double integration of multibodies on kinematic roots.
//! - The PD law of every arm and hand joint runs as an implicit multibody joint spring and damper
//!   (backward Euler inside the exactly solved mass-matrix system), with velocity and gravity
//!   feed-forward folded into the spring's rest position. That keeps tracking exact with a single
//!   solver iteration. Springs have no torque limit of their own, so the rest position is pulled in
//!   each step until the torque the spring would apply at the current state is within the URDF effort.
//! - Hand mimic joints (finger intermediates, thumb distal) are servoed to `multiplier * master`,
//!   the coupling the real hand's linkage enforces.
//! - Robot links do not collide with each other, only with the environment.

use std::collections::HashMap;

use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::*;

use crate::robot::{JointId, JointKind, LinkId, RobotModel};

use super::{SimConfig, SimError, GROUP_CART, GROUP_ENV, GROUP_ROBOT};

/// How the trunk (waist and head) and the arms are split.
const ARM_ROOT_JOINTS: [&str; 2] = ["left_shoulder_pitch_joint", "right_shoulder_pitch_joint"];
const CART_LIFT_JOINT: &str = "cart_lift_joint";

/// A rigid body standing for one link and the links welded to it by fixed joints.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LinkBody {
    pub handle: RigidBodyHandle,
    /// Pose of the link in the body frame.
    pub offset: Pose,
}

/// The joint-space servo model of the kinematic trunk joints.
#[derive(Clone, Debug)]
struct TrunkServo {
    joints: Vec<JointId>,
    q: Vec<f32>,
    qd: Vec<f32>,
    inertia: Vec<f32>,
    kp: Vec<f32>,
    kd: Vec<f32>,
}

/// One servoed degree of freedom of an arm multibody.
#[derive(Clone, Debug)]
struct ArmDof {
    joint: JointId,
    link_id: usize,
    body: RigidBodyHandle,
    /// Index (within the arm) of the DoF whose child body carries this one's parent body.
    parent: Option<usize>,
    kp: f32,
    kd: f32,
    effort: f32,
    axis_local: Vector,
}

#[derive(Clone, Debug)]
struct Arm {
    mount: RigidBodyHandle,
    handle: MultibodyJointHandle,
    dofs: Vec<ArmDof>,
}

/// First-order hold between two joint-target vectors over one control period, as servo drives do.
#[derive(Clone, Debug)]
pub(crate) struct ServoReference {
    pub prev: Vec<f32>,
    pub next: Vec<f32>,
    pub start: f64,
    pub duration: f64,
}

impl ServoReference {
    /// Reference position and velocity of joint `j` at time `t`.
    pub fn at(&self, j: usize, t: f64) -> (f32, f32) {
        let s = if self.duration > 0.0 {
            ((t - self.start) / self.duration).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let d = self.next[j] - self.prev[j];
        let v = if s < 1.0 && self.duration > 0.0 {
            d / self.duration as f32
        } else {
            0.0
        };
        (self.prev[j] + d * s as f32, v)
    }
}

pub(crate) struct SimRobot {
    pub model: RobotModel,
    pub link_bodies: Vec<Option<LinkBody>>,
    pub base_pose: Pose,
    trunk: TrunkServo,
    /// Every trunk link in topological order, with its body when it is a body link (links welded to
    /// a body by fixed joints have none but still need their pose for their children).
    trunk_links: Vec<(LinkId, Option<RigidBodyHandle>)>,
    /// Scratch: trunk link poses.
    trunk_poses: Vec<Pose>,
    torso_link: LinkId,
    base_link: LinkId,
    arms: Vec<Arm>,
    pub reference: ServoReference,
    /// Latest measured position and velocity per joint id (0 for fixed joints).
    pub q: Vec<f32>,
    pub qd: Vec<f32>,
    gravity: Vector,
    gravity_compensation: bool,
    /// Scratch: per-DoF subtree mass and first mass moment.
    scratch_m: Vec<f32>,
    scratch_mc: Vec<Vector>,
    /// Per-joint effort limit (0 for fixed joints).
    effort: Vec<f32>,
}

/// The body link a link is welded to (walking up through fixed joints).
fn body_link(model: &RobotModel, mut l: LinkId) -> (LinkId, Pose) {
    let mut offset = Pose::IDENTITY;
    while let Some(j) = model.links[l].parent_joint {
        let js = &model.joints[j];
        if js.kind != JointKind::Fixed {
            break;
        }
        offset = js.origin * offset;
        l = js.parent;
    }
    (l, offset)
}

fn collider_shape(g: &crate::robot::Geometry) -> SharedShape {
    use crate::robot::Geometry as G;
    match *g {
        G::Box { half_extents } => {
            SharedShape::cuboid(half_extents.x, half_extents.y, half_extents.z)
        }
        G::Sphere { radius } => SharedShape::ball(radius),
        G::Capsule {
            radius,
            half_length,
        } => SharedShape::capsule_z(half_length, radius),
        // Rapier cylinders run along y; the URDF's along z.
        G::Cylinder {
            radius,
            half_length,
        } => SharedShape::cylinder(half_length, radius),
    }
}

fn shape_pose(g: &crate::robot::Geometry, origin: Pose) -> Pose {
    match g {
        crate::robot::Geometry::Cylinder { .. } => {
            origin * Pose::from_rotation(Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2))
        }
        _ => origin,
    }
}

impl SimRobot {
    /// Builds the robot in `world` with the cart at `cart_pose`, the pelvis `lift` above it and the
    /// joints at `q0` (joint-id indexed). Returns the robot and a map from collider to link.
    pub fn build(
        world: &mut PhysicsWorld,
        model: RobotModel,
        cart_pose: Pose,
        lift: f32,
        q0: &[f32],
        config: &SimConfig,
        collider_links: &mut HashMap<ColliderHandle, (LinkId, usize)>,
    ) -> Result<Self, SimError> {
        let lift_joint = model.require_joint(CART_LIFT_JOINT)?;
        let cart_link = model.joints[lift_joint].parent;
        let base_link = model.joints[lift_joint].child;
        let arm_roots: Vec<JointId> = ARM_ROOT_JOINTS
            .iter()
            .map(|n| model.require_joint(n))
            .collect::<Result<_, _>>()?;
        let torso_link = model.joints[arm_roots[0]].parent;
        if model.joints[arm_roots[1]].parent != torso_link {
            return Err(SimError::Model(
                "both shoulders must hang from the same torso link".into(),
            ));
        }

        let mut q = q0.to_vec();
        q[lift_joint] = lift;
        let poses = model.forward_kinematics(cart_pose, &q);
        let base_pose = poses[base_link];

        // Which realisation each body link gets.
        let arm_of = |l: LinkId| arm_roots.iter().position(|&j| model.is_below(l, j));
        let n_links = model.links.len();
        let mut link_bodies: Vec<Option<LinkBody>> = vec![None; n_links];
        let mut body_of_link: Vec<(LinkId, Pose)> =
            (0..n_links).map(|l| body_link(&model, l)).collect();
        body_of_link[cart_link] = (cart_link, Pose::IDENTITY);

        // Mass properties per body link: the sum of its welded links.
        let mut mprops: HashMap<LinkId, MassProperties> = HashMap::new();
        for (l, (b, off)) in body_of_link.iter().enumerate() {
            if let Some(inr) = model.links[l].inertial {
                let mp = MassProperties::with_inertia_matrix(inr.com, inr.mass, inr.inertia)
                    .transform_by(off);
                *mprops.entry(*b).or_default() += mp;
            }
        }

        let robot_groups = InteractionGroups::new(GROUP_ROBOT, GROUP_ENV, InteractionTestMode::And);
        let cart_groups = InteractionGroups::new(GROUP_CART, GROUP_ENV, InteractionTestMode::And);

        // Create one body per body link.
        let mut topo_links = vec![model.root];
        for &j in model.joints_topological() {
            topo_links.push(model.joints[j].child);
        }
        for &l in &topo_links {
            let (b, _) = body_of_link[l];
            if b != l {
                continue;
            }
            let builder = if l == cart_link {
                RigidBodyBuilder::fixed()
            } else if arm_of(l).is_some() {
                RigidBodyBuilder::dynamic().additional_mass_properties(
                    mprops.get(&l).copied().unwrap_or(MassProperties::default()),
                )
            } else {
                RigidBodyBuilder::kinematic_position_based()
            };
            let handle = world
                .bodies
                .insert(builder.pose(poses[l]).can_sleep(false).build());
            link_bodies[l] = Some(LinkBody {
                handle,
                offset: Pose::IDENTITY,
            });
        }
        let trunk_links: Vec<(LinkId, Option<RigidBodyHandle>)> = topo_links
            .iter()
            .copied()
            .filter(|&l| l != cart_link && arm_of(l).is_none())
            .map(|l| {
                (
                    l,
                    if body_of_link[l].0 == l {
                        link_bodies[l].map(|b| b.handle)
                    } else {
                        None
                    },
                )
            })
            .collect();
        for l in 0..n_links {
            let (b, off) = body_of_link[l];
            if b != l {
                let handle = link_bodies[b].expect("body link created").handle;
                link_bodies[l] = Some(LinkBody {
                    handle,
                    offset: off,
                });
            }
        }
        // Colliders, density 0: the bodies' mass comes from the URDF inertials.
        for l in 0..n_links {
            let lb = link_bodies[l].expect("every link has a body");
            let groups = if body_of_link[l].0 == cart_link {
                cart_groups
            } else {
                robot_groups
            };
            for (k, s) in model.links[l].shapes.iter().enumerate() {
                let c = ColliderBuilder::new(collider_shape(&s.geometry))
                    .position(lb.offset * shape_pose(&s.geometry, s.origin))
                    .density(0.0)
                    .friction(1.0)
                    .collision_groups(groups)
                    .user_data(super::world::ROBOT_USER_DATA)
                    .build();
                let ch = world
                    .colliders
                    .insert_with_parent(c, lb.handle, &mut world.bodies);
                collider_links.insert(ch, (l, k));
            }
        }

        // The trunk servo: every actuated joint that is neither in an arm nor the lift.
        let trunk_joints: Vec<JointId> = model
            .joints_topological()
            .iter()
            .copied()
            .filter(|&j| {
                model.joints[j].kind == JointKind::Revolute
                    && arm_of(model.joints[j].child).is_none()
            })
            .collect();
        let inertia: Vec<f32> = trunk_joints
            .iter()
            .map(|&j| model.axis_inertia(j, &poses).max(1e-4))
            .collect();
        let w = config.trunk_omega;
        let trunk = TrunkServo {
            q: trunk_joints.iter().map(|&j| q[j]).collect(),
            qd: vec![0.0; trunk_joints.len()],
            kp: inertia.iter().map(|m| m * w * w).collect(),
            kd: inertia.iter().map(|m| 2.0 * m * w).collect(),
            inertia,
            joints: trunk_joints,
        };

        // The arms: one multibody each, rooted on a fixed mount at the torso pose.
        let torso_pose = poses[torso_link];
        let mut arms = Vec::new();
        for &root_joint in &arm_roots {
            let mount = world
                .bodies
                .insert(RigidBodyBuilder::fixed().pose(torso_pose).build());
            let joints: Vec<JointId> = model
                .joints_topological()
                .iter()
                .copied()
                .filter(|&j| {
                    model.joints[j].kind == JointKind::Revolute
                        && (j == root_joint || model.is_below(model.joints[j].parent, root_joint))
                })
                .collect();
            let mut handle = None;
            let mut dofs: Vec<ArmDof> = Vec::new();
            for &j in &joints {
                let js = &model.joints[j];
                let (parent_body, parent_offset) = if j == root_joint {
                    (mount, Pose::IDENTITY)
                } else {
                    let lb = link_bodies[js.parent].expect("body");
                    (lb.handle, lb.offset)
                };
                let child = link_bodies[js.child].expect("body").handle;
                let align = Pose::from_rotation(Rotation::from_rotation_arc(Vector::X, js.axis));
                let limits = js.limits.expect("revolute joints have limits");
                let joint = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
                    .local_frame1(parent_offset * js.origin * align)
                    .local_frame2(align)
                    .limits(JointAxis::AngX, [limits.lower, limits.upper])
                    .build();
                let h = world
                    .multibody_joints
                    .insert(parent_body, child, joint, true)
                    .ok_or_else(|| {
                        SimError::Model(format!(
                            "Rapier refused joint '{}' in the arm multibody",
                            js.name
                        ))
                    })?;
                handle.get_or_insert(h);
                let parent = dofs.iter().position(|d| d.body == parent_body);
                let m = model.axis_inertia(j, &poses).max(1e-7);
                let is_hand = js.name.starts_with("L_") || js.name.starts_with("R_");
                let kp = if is_hand {
                    (limits.effort / config.hand_saturation_error)
                        .max(m * config.arm_omega * config.arm_omega)
                } else {
                    m * config.arm_omega * config.arm_omega
                };
                let kd = 2.0 * (kp * m).sqrt();
                dofs.push(ArmDof {
                    joint: j,
                    link_id: 0,
                    body: child,
                    parent,
                    kp,
                    kd,
                    effort: limits.effort,
                    axis_local: js.axis,
                });
            }
            let handle = handle.ok_or_else(|| SimError::Model("an arm has no joints".into()))?;
            let (mb, _) = world
                .multibody_joints
                .get_mut(handle)
                .expect("arm multibody");
            mb.set_self_contacts_enabled(false);
            mb.set_mass_matrix_period(config.mass_matrix_period);
            mb.damping_mut().fill(0.0);
            let mut disp = vec![0.0; mb.ndofs()];
            for d in dofs.iter_mut() {
                let link = mb
                    .links()
                    .find(|l| l.rigid_body_handle() == d.body)
                    .expect("link of arm body");
                d.link_id = link.link_id();
                let a = link.assembly_id();
                disp[a] = q[d.joint];
            }
            for d in &dofs {
                let a = mb.link(d.link_id).expect("link").assembly_id();
                mb.damping_mut()[a] = d.kd;
            }
            mb.apply_displacements(&disp);
            mb.forward_kinematics(&world.bodies, true);
            mb.update_rigid_bodies(&mut world.bodies, true);
            arms.push(Arm {
                mount,
                handle,
                dofs,
            });
        }

        let n_joints = model.joints.len();
        let effort = model
            .joints
            .iter()
            .map(|j| j.limits.map(|l| l.effort).unwrap_or(0.0))
            .collect();
        let max_dofs = arms.iter().map(|a| a.dofs.len()).max().unwrap_or(0);
        let mut robot = Self {
            link_bodies,
            base_pose,
            trunk,
            trunk_links,
            trunk_poses: poses.clone(),
            torso_link,
            base_link,
            arms,
            reference: ServoReference {
                prev: q.clone(),
                next: q.clone(),
                start: 0.0,
                duration: 0.0,
            },
            q: q.clone(),
            qd: vec![0.0; n_joints],
            gravity: Vector::new(0.0, 0.0, -9.81),
            gravity_compensation: config.gravity_compensation,
            scratch_m: vec![0.0; max_dofs],
            scratch_mc: vec![Vector::ZERO; max_dofs],
            effort,
            model,
        };
        robot.read_arm_state(world);
        Ok(robot)
    }

    /// World pose of `link` as the physics currently has it.
    pub fn link_pose(&self, bodies: &RigidBodySet, link: LinkId) -> Pose {
        let lb = self.link_bodies[link].expect("every link has a body");
        *bodies[lb.handle].position() * lb.offset
    }

    /// Whether a collider belongs to the robot (not the cart).
    pub fn is_robot_group(groups: InteractionGroups) -> bool {
        groups.memberships.contains(GROUP_ROBOT)
    }

    /// Advances the servos to time `t_end` = now + dt and prepares the bodies for one physics step.
    pub fn pre_step(&mut self, world: &mut PhysicsWorld, t_end: f64, dt: f32) {
        // Trunk: implicit PD with effort limits, then FK onto the kinematic bodies.
        let tr = &mut self.trunk;
        for (i, &j) in tr.joints.iter().enumerate() {
            let (qt, vt) = self.reference.at(j, t_end);
            let (m, kp, kd) = (tr.inertia[i], tr.kp[i], tr.kd[i]);
            let (q, qd) = (tr.q[i], tr.qd[i]);
            let mut v = (m * qd / dt + kp * (qt - q) + kd * vt) / (m / dt + kp * dt + kd);
            let tau = (m * (v - qd) / dt).clamp(-self.effort[j], self.effort[j]);
            v = qd + tau * dt / m;
            let mut qn = q + v * dt;
            let l = self.model.joints[j].limits.expect("revolute");
            if qn < l.lower || qn > l.upper {
                qn = qn.clamp(l.lower, l.upper);
                v = 0.0;
            }
            tr.q[i] = qn;
            tr.qd[i] = v;
            self.q[j] = qn;
            self.qd[j] = v;
        }
        let poses = &mut self.trunk_poses;
        poses[self.base_link] = self.base_pose;
        for &(l, h) in &self.trunk_links {
            if let Some(j) = self.model.links[l].parent_joint {
                let js = &self.model.joints[j];
                if js.kind != JointKind::Prismatic {
                    poses[l] = poses[js.parent] * js.child_pose(self.q[j]);
                }
            }
            if let Some(h) = h {
                world.bodies[h].set_next_kinematic_position(poses[l]);
            }
        }

        // Arms: teleport the mounts to the torso's current pose, then set the springs.
        let torso_now = self.link_pose(&world.bodies, self.torso_link);
        for arm in &self.arms {
            world.bodies[arm.mount].set_position(torso_now, false);
        }
        let g = self.gravity;
        for arm in &self.arms {
            let n = arm.dofs.len();
            if self.gravity_compensation {
                for (k, d) in arm.dofs.iter().enumerate() {
                    let b = &world.bodies[d.body];
                    self.scratch_m[k] = b.mass();
                    self.scratch_mc[k] = b.center_of_mass() * b.mass();
                }
                for k in (0..n).rev() {
                    if let Some(p) = arm.dofs[k].parent {
                        self.scratch_m[p] += self.scratch_m[k];
                        let mc = self.scratch_mc[k];
                        self.scratch_mc[p] += mc;
                    }
                }
            }
            let (mb, _) = world
                .multibody_joints
                .get_mut(arm.handle)
                .expect("arm multibody");
            for (k, d) in arm.dofs.iter().enumerate() {
                let (qt, vt) = self.reference.at(d.joint, t_end);
                let (q, qd) = (self.q[d.joint], self.qd[d.joint]);
                let tau_g = if self.gravity_compensation {
                    let pose = world.bodies[d.body].position();
                    let axis = pose.rotation * d.axis_local;
                    let moment = self.scratch_mc[k] - pose.translation * self.scratch_m[k];
                    moment.cross(g).dot(axis)
                } else {
                    0.0
                };
                let mut rest = qt + (d.kd / d.kp) * vt - tau_g / d.kp;
                let tau = d.kp * (rest - q) - d.kd * qd;
                if tau.abs() > d.effort {
                    rest = q + (tau.clamp(-d.effort, d.effort) + d.kd * qd) / d.kp;
                }
                let link = mb.link_mut(d.link_id).expect("arm link");
                link.joint.set_spring(3, d.kp, rest);
            }
        }
    }

    /// Reads the arm joints' positions and velocities after a physics step.
    pub fn read_arm_state(&mut self, world: &PhysicsWorld) {
        for arm in &self.arms {
            let (mb, _) = world
                .multibody_joints
                .get(arm.handle)
                .expect("arm multibody");
            for d in &arm.dofs {
                let link = mb.link(d.link_id).expect("arm link");
                self.q[d.joint] = link.joint.coords()[3];
                self.qd[d.joint] = mb.joint_velocity(link)[0];
            }
        }
    }

    /// Every servoed joint: the trunk joints and the arm and hand joints.
    pub fn servoed_joints(&self) -> impl Iterator<Item = JointId> + '_ {
        self.trunk.joints.iter().copied().chain(
            self.arms
                .iter()
                .flat_map(|a| a.dofs.iter().map(|d| d.joint)),
        )
    }

    /// Servo gains (kp, kd) of a joint, for reports and the peer benchmark.
    pub fn gains(&self, joint: JointId) -> Option<(f32, f32)> {
        if let Some(i) = self.trunk.joints.iter().position(|&j| j == joint) {
            return Some((self.trunk.kp[i], self.trunk.kd[i]));
        }
        self.arms
            .iter()
            .flat_map(|a| a.dofs.iter())
            .find(|d| d.joint == joint)
            .map(|d| (d.kp, d.kd))
    }
}
