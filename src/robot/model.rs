//! The robot description: a kinematic tree of links and joints read from URDF with `urdf-rs`.
//!
//! This is the single source of truth for names, frames, limits, masses and collision shapes. The
//! simulator builds its bodies from it, the safety layer takes its limits from it, and kinematics
//! (camera poses, the teleoperation IK of `teleop::ik`) run on it without a physics engine.

use std::collections::HashMap;
use std::path::Path;

use rapier3d::math::{Matrix, Pose, Rotation, Vector};

use super::RobotError;

/// Index of a link in [`RobotModel::links`].
pub type LinkId = usize;
/// Index of a joint in [`RobotModel::joints`].
pub type JointId = usize;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
    Fixed,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    pub lower: f32,
    pub upper: f32,
    /// Maximum torque (N m) or force (N).
    pub effort: f32,
    /// Maximum speed (rad/s or m/s).
    pub velocity: f32,
}

/// A joint that follows another one: `q = multiplier * q_master + offset` (URDF `<mimic>`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mimic {
    pub master: JointId,
    pub multiplier: f32,
    pub offset: f32,
}

#[derive(Clone, Debug)]
pub struct JointSpec {
    pub name: String,
    pub kind: JointKind,
    pub parent: LinkId,
    pub child: LinkId,
    /// Pose of the joint frame (= the child link frame at q = 0) in the parent link frame.
    pub origin: Pose,
    /// Unit axis in the joint frame.
    pub axis: Vector,
    pub limits: Option<JointLimits>,
    pub mimic: Option<Mimic>,
}

impl JointSpec {
    /// Pose of the child link in the parent link frame at joint position `q`.
    pub fn child_pose(&self, q: f32) -> Pose {
        match self.kind {
            JointKind::Revolute => {
                self.origin * Pose::from_rotation(Rotation::from_axis_angle(self.axis, q))
            }
            JointKind::Prismatic => self.origin * Pose::from_translation(self.axis * q),
            JointKind::Fixed => self.origin,
        }
    }

    pub fn is_actuated(&self) -> bool {
        self.kind != JointKind::Fixed
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Geometry {
    Box {
        half_extents: Vector,
    },
    Sphere {
        radius: f32,
    },
    /// Along the local z axis; `half_length` is half the distance between the cap centres.
    Capsule {
        radius: f32,
        half_length: f32,
    },
    /// Along the local z axis.
    Cylinder {
        radius: f32,
        half_length: f32,
    },
}

#[derive(Clone, Debug)]
pub struct ShapeSpec {
    /// Pose of the shape in its link frame.
    pub origin: Pose,
    pub geometry: Geometry,
    /// Linear RGB in [0, 1] from the URDF material (grey when absent).
    pub color: [f32; 3],
}

#[derive(Clone, Copy, Debug)]
pub struct Inertial {
    pub mass: f32,
    /// Centre of mass in the link frame.
    pub com: Vector,
    /// Inertia tensor about the centre of mass, in link-frame axes.
    pub inertia: Matrix,
}

#[derive(Clone, Debug)]
pub struct LinkSpec {
    pub name: String,
    pub parent_joint: Option<JointId>,
    pub child_joints: Vec<JointId>,
    pub inertial: Option<Inertial>,
    pub shapes: Vec<ShapeSpec>,
}

/// A tree-shaped robot read from URDF.
#[derive(Clone, Debug)]
pub struct RobotModel {
    pub name: String,
    pub links: Vec<LinkSpec>,
    pub joints: Vec<JointSpec>,
    pub root: LinkId,
    link_index: HashMap<String, LinkId>,
    joint_index: HashMap<String, JointId>,
    /// Joints in an order where every parent joint precedes its children.
    topo_joints: Vec<JointId>,
}

/// The robot shipped with the harness (GR1T2 with Inspire hands on a cart).
pub const DEFAULT_URDF: &str = include_str!("../../scenes/robots/gr1t2_cart.urdf");
/// Name under which the embedded URDF appears in error messages.
pub const DEFAULT_URDF_NAME: &str = "scenes/robots/gr1t2_cart.urdf (embedded)";

fn v3(v: &urdf_rs::Vec3) -> Vector {
    Vector::new(v.0[0] as f32, v.0[1] as f32, v.0[2] as f32)
}

/// URDF rpy: extrinsic rotations about x, then y, then z.
pub fn rotation_from_rpy(r: f32, p: f32, y: f32) -> Rotation {
    Rotation::from_rotation_z(y) * Rotation::from_rotation_y(p) * Rotation::from_rotation_x(r)
}

fn pose(p: &urdf_rs::Pose) -> Pose {
    Pose::from_parts(
        v3(&p.xyz),
        rotation_from_rpy(p.rpy.0[0] as f32, p.rpy.0[1] as f32, p.rpy.0[2] as f32),
    )
}

impl RobotModel {
    /// The harness's GR1T2-on-cart robot.
    pub fn default_gr1() -> Result<Self, RobotError> {
        Self::from_urdf_str(DEFAULT_URDF, DEFAULT_URDF_NAME)
    }

    pub fn from_file(path: &Path) -> Result<Self, RobotError> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_urdf_str(&text, &path.display().to_string())
    }

    /// Parses and checks a URDF. `source` names the file in errors.
    pub fn from_urdf_str(text: &str, source: &str) -> Result<Self, RobotError> {
        let urdf = urdf_rs::read_from_string(text).map_err(|e| RobotError::Urdf {
            file: source.to_string(),
            source: e,
        })?;
        let invalid = |item: String, message: String| RobotError::Invalid {
            file: source.to_string(),
            item,
            message,
        };

        let materials: HashMap<String, [f32; 3]> = urdf
            .materials
            .iter()
            .filter_map(|m| {
                m.color.as_ref().map(|c| {
                    (
                        m.name.clone(),
                        [c.rgba.0[0] as f32, c.rgba.0[1] as f32, c.rgba.0[2] as f32],
                    )
                })
            })
            .collect();

        let mut link_index = HashMap::new();
        let mut links = Vec::with_capacity(urdf.links.len());
        for l in &urdf.links {
            if link_index.insert(l.name.clone(), links.len()).is_some() {
                return Err(invalid(
                    format!("link '{}'", l.name),
                    "defined twice".into(),
                ));
            }
            let inertial = if l.inertial.mass.value > 0.0 {
                let i = &l.inertial.inertia;
                let rot = pose(&l.inertial.origin).rotation;
                let local = Matrix::from_cols(
                    Vector::new(i.ixx as f32, i.ixy as f32, i.ixz as f32),
                    Vector::new(i.ixy as f32, i.iyy as f32, i.iyz as f32),
                    Vector::new(i.ixz as f32, i.iyz as f32, i.izz as f32),
                );
                let r = Matrix::from_quat(rot);
                Some(Inertial {
                    mass: l.inertial.mass.value as f32,
                    com: v3(&l.inertial.origin.xyz),
                    inertia: r * local * r.transpose(),
                })
            } else {
                None
            };
            // Visual colours, matched to collisions by position in the list (the generator writes them in pairs).
            let colors: Vec<[f32; 3]> = l
                .visual
                .iter()
                .map(|v| {
                    v.material
                        .as_ref()
                        .and_then(|m| {
                            m.color
                                .as_ref()
                                .map(|c| {
                                    [c.rgba.0[0] as f32, c.rgba.0[1] as f32, c.rgba.0[2] as f32]
                                })
                                .or_else(|| materials.get(&m.name).copied())
                        })
                        .unwrap_or([0.6, 0.6, 0.6])
                })
                .collect();
            let mut shapes = Vec::new();
            for (k, c) in l.collision.iter().enumerate() {
                let what = || format!("link '{}' collision {k}", l.name);
                let positive = |x: f64, field: &str| -> Result<f32, RobotError> {
                    if x.is_finite() && x > 0.0 {
                        Ok(x as f32)
                    } else {
                        Err(invalid(
                            what(),
                            format!("{field} must be positive, got {x}"),
                        ))
                    }
                };
                let geometry = match &c.geometry {
                    urdf_rs::Geometry::Box { size } => Geometry::Box {
                        half_extents: Vector::new(positive(size.0[0], "box size x")?, positive(size.0[1], "box size y")?, positive(size.0[2], "box size z")?) * 0.5,
                    },
                    urdf_rs::Geometry::Sphere { radius } => Geometry::Sphere { radius: positive(*radius, "radius")? },
                    urdf_rs::Geometry::Capsule { radius, length } => Geometry::Capsule { radius: positive(*radius, "radius")?, half_length: positive(*length, "length")? * 0.5 },
                    urdf_rs::Geometry::Cylinder { radius, length } => Geometry::Cylinder { radius: positive(*radius, "radius")?, half_length: positive(*length, "length")? * 0.5 },
                    urdf_rs::Geometry::Mesh { filename, .. } => {
                        return Err(invalid(what(), format!("mesh '{filename}' is not supported: use box, sphere, capsule or cylinder primitives")))
                    }
                };
                shapes.push(ShapeSpec {
                    origin: pose(&c.origin),
                    geometry,
                    color: colors.get(k).copied().unwrap_or([0.6, 0.6, 0.6]),
                });
            }
            links.push(LinkSpec {
                name: l.name.clone(),
                parent_joint: None,
                child_joints: Vec::new(),
                inertial,
                shapes,
            });
        }

        let mut joint_index = HashMap::new();
        let mut joints = Vec::with_capacity(urdf.joints.len());
        for j in &urdf.joints {
            let what = || format!("joint '{}'", j.name);
            let parent = *link_index.get(&j.parent.link).ok_or_else(|| {
                invalid(
                    what(),
                    format!("parent link '{}' does not exist", j.parent.link),
                )
            })?;
            let child = *link_index.get(&j.child.link).ok_or_else(|| {
                invalid(
                    what(),
                    format!("child link '{}' does not exist", j.child.link),
                )
            })?;
            let kind = match j.joint_type {
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                urdf_rs::JointType::Fixed => JointKind::Fixed,
                ref other => {
                    return Err(invalid(
                        what(),
                        format!(
                            "joint type {other:?} is not supported (revolute, prismatic or fixed)"
                        ),
                    ))
                }
            };
            let axis = v3(&j.axis.xyz);
            if kind != JointKind::Fixed && !(axis.length() > 1e-6) {
                return Err(invalid(what(), "axis must be non-zero".into()));
            }
            let limits = if kind == JointKind::Fixed {
                None
            } else {
                let l = &j.limit;
                if !(l.lower <= l.upper) || !l.lower.is_finite() || !l.upper.is_finite() {
                    return Err(invalid(
                        what(),
                        format!("limit lower {} must not exceed upper {}", l.lower, l.upper),
                    ));
                }
                if !(l.effort > 0.0) || !(l.velocity > 0.0) {
                    return Err(invalid(
                        what(),
                        format!(
                            "limit effort ({}) and velocity ({}) must be positive",
                            l.effort, l.velocity
                        ),
                    ));
                }
                Some(JointLimits {
                    lower: l.lower as f32,
                    upper: l.upper as f32,
                    effort: l.effort as f32,
                    velocity: l.velocity as f32,
                })
            };
            if links[child].parent_joint.is_some() {
                return Err(invalid(
                    what(),
                    format!("link '{}' has two parent joints", j.child.link),
                ));
            }
            let id = joints.len();
            if joint_index.insert(j.name.clone(), id).is_some() {
                return Err(invalid(what(), "defined twice".into()));
            }
            links[child].parent_joint = Some(id);
            links[parent].child_joints.push(id);
            joints.push(JointSpec {
                name: j.name.clone(),
                kind,
                parent,
                child,
                origin: pose(&j.origin),
                axis: if kind == JointKind::Fixed {
                    Vector::X
                } else {
                    axis.normalize()
                },
                limits,
                mimic: None,
            });
        }
        for j in &urdf.joints {
            if let Some(m) = &j.mimic {
                let master = *joint_index.get(&m.joint).ok_or_else(|| {
                    invalid(
                        format!("joint '{}'", j.name),
                        format!("mimics unknown joint '{}'", m.joint),
                    )
                })?;
                let id = joint_index[&j.name];
                joints[id].mimic = Some(Mimic {
                    master,
                    multiplier: m.multiplier.unwrap_or(1.0) as f32,
                    offset: m.offset.unwrap_or(0.0) as f32,
                });
            }
        }
        let roots: Vec<LinkId> = (0..links.len())
            .filter(|&l| links[l].parent_joint.is_none())
            .collect();
        if roots.len() != 1 {
            let names: Vec<&str> = roots.iter().map(|&l| links[l].name.as_str()).collect();
            return Err(invalid(
                "robot".into(),
                format!(
                    "expected exactly one root link, found {}: {names:?}",
                    roots.len()
                ),
            ));
        }
        let root = roots[0];
        let mut topo_joints = Vec::with_capacity(joints.len());
        let mut stack = vec![root];
        while let Some(l) = stack.pop() {
            for &j in links[l].child_joints.iter().rev() {
                topo_joints.push(j);
                stack.push(joints[j].child);
            }
        }
        if topo_joints.len() != joints.len() {
            return Err(invalid(
                "robot".into(),
                "the joints do not form a tree (a loop or a detached part)".into(),
            ));
        }
        Ok(Self {
            name: urdf.name,
            links,
            joints,
            root,
            link_index,
            joint_index,
            topo_joints,
        })
    }

    pub fn link_id(&self, name: &str) -> Option<LinkId> {
        self.link_index.get(name).copied()
    }

    pub fn joint_id(&self, name: &str) -> Option<JointId> {
        self.joint_index.get(name).copied()
    }

    /// Like [`Self::link_id`], with an error naming the missing link.
    pub fn require_link(&self, name: &str) -> Result<LinkId, RobotError> {
        self.link_id(name).ok_or_else(|| RobotError::MissingLink {
            robot: self.name.clone(),
            link: name.to_string(),
        })
    }

    /// Like [`Self::joint_id`], with an error naming the missing joint.
    pub fn require_joint(&self, name: &str) -> Result<JointId, RobotError> {
        self.joint_id(name).ok_or_else(|| RobotError::MissingJoint {
            robot: self.name.clone(),
            joint: name.to_string(),
        })
    }

    /// Joints ordered parent-before-child.
    pub fn joints_topological(&self) -> &[JointId] {
        &self.topo_joints
    }

    /// World pose of every link for joint positions `q` (indexed by joint id; fixed joints ignore theirs).
    pub fn forward_kinematics(&self, root_pose: Pose, q: &[f32]) -> Vec<Pose> {
        let mut poses = vec![Pose::IDENTITY; self.links.len()];
        poses[self.root] = root_pose;
        for &j in &self.topo_joints {
            let js = &self.joints[j];
            poses[js.child] = poses[js.parent] * js.child_pose(q[j]);
        }
        poses
    }

    /// Links in the subtree below (and including) `link`.
    pub fn subtree_links(&self, link: LinkId) -> Vec<LinkId> {
        let mut out = vec![link];
        let mut i = 0;
        while i < out.len() {
            for &j in &self.links[out[i]].child_joints {
                out.push(self.joints[j].child);
            }
            i += 1;
        }
        out
    }

    /// Whether `link` lies below joint `joint` in the tree.
    pub fn is_below(&self, link: LinkId, joint: JointId) -> bool {
        let mut l = link;
        while let Some(j) = self.links[l].parent_joint {
            if j == joint {
                return true;
            }
            l = self.joints[j].parent;
        }
        false
    }

    /// Total mass of the links in `links`.
    pub fn mass_of(&self, links: &[LinkId]) -> f32 {
        links
            .iter()
            .filter_map(|&l| self.links[l].inertial.map(|i| i.mass))
            .sum()
    }

    /// Inertia of the subtree below revolute joint `joint` about its axis, with the subtree held rigid
    /// in the pose `link_poses` (the diagonal entry of the joint-space inertia matrix of a fixed-base
    /// chain). Used to scale servo gains by the load each joint moves.
    pub fn axis_inertia(&self, joint: JointId, link_poses: &[Pose]) -> f32 {
        let js = &self.joints[joint];
        let frame = link_poses[js.child];
        let axis = frame.rotation * js.axis;
        let p = frame.translation;
        let mut total = 0.0;
        for l in self.subtree_links(js.child) {
            if let Some(inr) = self.links[l].inertial {
                let r = Matrix::from_quat(link_poses[l].rotation);
                let world_inertia = r * inr.inertia * r.transpose();
                let com = link_poses[l].transform_point(inr.com);
                let d = com - p;
                let perp = d - axis * d.dot(axis);
                total += axis.dot(world_inertia * axis) + inr.mass * perp.length_squared();
            }
        }
        total
    }
}
