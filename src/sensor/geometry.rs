//! The world as the ray caster sees it: analytic primitives (boxes, spheres, capsules, cylinders)
//! with world poses and a material each, taken from the simulator's colliders for one frame.
//!
//! Intersections are exact (no tessellation) and done in each primitive's local frame.

use rapier3d::math::{Matrix, Pose, Vector};
use rapier3d::parry::shape::TypedShape;

use crate::sim::Simulator;

/// Shapes in their local frame; capsules and cylinders run along the local y axis (as parry's).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PrimShape {
    Cuboid { half: Vector },
    Ball { radius: f32 },
    Capsule { half_height: f32, radius: f32 },
    Cylinder { half_height: f32, radius: f32 },
}

/// Appearance shared by primitives: what the RGB shading and the noise model need.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub label: String,
    /// Linear RGB albedo in [0, 1].
    pub color: [f32; 3],
    /// Diffuse reflectivity in [0, 1] at the sensor's wavelength.
    pub reflectivity: f32,
    /// A 0.25 m checker modulates the albedo (floors), so images show motion and scale.
    pub checker: bool,
}

#[derive(Clone, Debug)]
pub struct Primitive {
    pub shape: PrimShape,
    pub pose: Pose,
    /// World-to-local rotation.
    pub inv_rot: Matrix,
    pub material: u16,
}

/// One frame's worth of geometry.
#[derive(Clone, Debug, Default)]
pub struct SceneGeometry {
    pub prims: Vec<Primitive>,
    pub materials: Vec<Material>,
}

impl Primitive {
    pub fn new(shape: PrimShape, pose: Pose, material: u16) -> Self {
        Self {
            shape,
            pose,
            inv_rot: Matrix::from_quat(pose.rotation.inverse()),
            material,
        }
    }

    /// Half extents of a local box that contains the shape.
    pub fn local_half_extents(&self) -> Vector {
        match self.shape {
            PrimShape::Cuboid { half } => half,
            PrimShape::Ball { radius } => Vector::splat(radius),
            PrimShape::Capsule {
                half_height,
                radius,
            } => Vector::new(radius, half_height + radius, radius),
            PrimShape::Cylinder {
                half_height,
                radius,
            } => Vector::new(radius, half_height, radius),
        }
    }

    /// Nearest hit of the ray `o + t d` (local frame) with `t_min < t < t_max`: (t, local normal).
    #[inline]
    pub fn intersect_local(
        &self,
        o: Vector,
        d: Vector,
        t_min: f32,
        t_max: f32,
    ) -> Option<(f32, Vector)> {
        match self.shape {
            PrimShape::Cuboid { half } => ray_box(o, d, half, t_min, t_max),
            PrimShape::Ball { radius } => ray_sphere(o, d, Vector::ZERO, radius, t_min, t_max),
            PrimShape::Cylinder {
                half_height,
                radius,
            } => ray_cylinder(o, d, half_height, radius, t_min, t_max, true),
            PrimShape::Capsule {
                half_height,
                radius,
            } => ray_capsule(o, d, half_height, radius, t_min, t_max),
        }
    }

    /// [`Self::intersect_local`] for a bundle of rays from one camera origin (`origin`, local
    /// frame), with camera-frame directions `dirs`: each ray whose best hit so far (`best_t`) lies
    /// beyond `zmin` is tested, and a closer hit replaces its entry in `best` with `(id, local
    /// normal)`. Returns whether any ray was tested. The shape is matched once per bundle, not
    /// once per ray; each ray sees exactly the tests, in the same order, as one at a time.
    #[allow(clippy::too_many_arguments)] // one bundle's state, kept in the caller's arrays
    pub fn intersect_bundle(
        &self,
        origin: Vector,
        cam_to_local: &Matrix,
        zmin: f32,
        t_min: f32,
        dirs: &[Vector],
        best_t: &mut [f32],
        best: &mut [(u32, Vector)],
        id: u32,
    ) -> bool {
        #[inline(always)]
        fn each(
            cam_to_local: &Matrix,
            zmin: f32,
            dirs: &[Vector],
            best_t: &mut [f32],
            best: &mut [(u32, Vector)],
            id: u32,
            hit: impl Fn(Vector, f32) -> Option<(f32, Vector)>,
        ) -> bool {
            let mut tested = false;
            for ((d, t_best), b) in dirs.iter().zip(best_t.iter_mut()).zip(best.iter_mut()) {
                if zmin < *t_best {
                    tested = true;
                    if let Some((t, n)) = hit(*cam_to_local * *d, *t_best) {
                        *t_best = t;
                        *b = (id, n);
                    }
                }
            }
            tested
        }
        let o = origin;
        match self.shape {
            PrimShape::Cuboid { half } => {
                each(cam_to_local, zmin, dirs, best_t, best, id, |d, t| {
                    ray_box(o, d, half, t_min, t)
                })
            }
            PrimShape::Ball { radius } => {
                each(cam_to_local, zmin, dirs, best_t, best, id, |d, t| {
                    ray_sphere(o, d, Vector::ZERO, radius, t_min, t)
                })
            }
            PrimShape::Cylinder {
                half_height,
                radius,
            } => each(cam_to_local, zmin, dirs, best_t, best, id, |d, t| {
                ray_cylinder(o, d, half_height, radius, t_min, t, true)
            }),
            PrimShape::Capsule {
                half_height,
                radius,
            } => each(cam_to_local, zmin, dirs, best_t, best, id, |d, t| {
                ray_capsule(o, d, half_height, radius, t_min, t)
            }),
        }
    }
}

/// Capsule along local y: the open cylinder and the two end spheres.
#[inline]
fn ray_capsule(
    o: Vector,
    d: Vector,
    half_height: f32,
    radius: f32,
    t_min: f32,
    t_max: f32,
) -> Option<(f32, Vector)> {
    let mut best = ray_cylinder(o, d, half_height, radius, t_min, t_max, false);
    for c in [
        Vector::new(0.0, half_height, 0.0),
        Vector::new(0.0, -half_height, 0.0),
    ] {
        let limit = best.map(|b| b.0).unwrap_or(t_max);
        if let Some(h) = ray_sphere(o, d, c, radius, t_min, limit) {
            best = Some(h);
        }
    }
    best
}

#[inline]
fn ray_box(o: Vector, d: Vector, half: Vector, t_min: f32, t_max: f32) -> Option<(f32, Vector)> {
    let inv = Vector::ONE / d;
    let t0 = (-half - o) * inv;
    let t1 = (half - o) * inv;
    let tn = t0.min(t1);
    let tf = t0.max(t1);
    let t_near = tn.max_element();
    let t_far = tf.min_element();
    if t_near > t_far || t_far <= t_min || t_near >= t_max {
        return None;
    }
    if t_near > t_min {
        let axis = if tn.x >= tn.y && tn.x >= tn.z {
            0
        } else if tn.y >= tn.z {
            1
        } else {
            2
        };
        let mut n = Vector::ZERO;
        n[axis] = -d[axis].signum();
        Some((t_near, n))
    } else {
        // The ray starts inside the box: report the exit (seen from inside, e.g. a room).
        if t_far >= t_max {
            return None;
        }
        let axis = if tf.x <= tf.y && tf.x <= tf.z {
            0
        } else if tf.y <= tf.z {
            1
        } else {
            2
        };
        let mut n = Vector::ZERO;
        n[axis] = -d[axis].signum();
        Some((t_far, n))
    }
}

#[inline]
fn ray_sphere(
    o: Vector,
    d: Vector,
    c: Vector,
    r: f32,
    t_min: f32,
    t_max: f32,
) -> Option<(f32, Vector)> {
    let oc = o - c;
    let a = d.dot(d);
    let b = oc.dot(d);
    let cc = oc.dot(oc) - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let mut t = (-b - sq) / a;
    if t <= t_min {
        t = (-b + sq) / a;
    }
    if t <= t_min || t >= t_max {
        return None;
    }
    Some((t, (oc + d * t) / r))
}

/// Cylinder along local y, |y| <= h, radius r; with or without the end caps.
#[inline]
fn ray_cylinder(
    o: Vector,
    d: Vector,
    h: f32,
    r: f32,
    t_min: f32,
    t_max: f32,
    caps: bool,
) -> Option<(f32, Vector)> {
    let mut best: Option<(f32, Vector)> = None;
    let mut limit = t_max;
    let a = d.x * d.x + d.z * d.z;
    if a > 1e-12 {
        let b = o.x * d.x + o.z * d.z;
        let c = o.x * o.x + o.z * o.z - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-b - sq) / a, (-b + sq) / a] {
                if t > t_min && t < limit {
                    let y = o.y + t * d.y;
                    if y.abs() <= h {
                        let p = o + d * t;
                        best = Some((t, Vector::new(p.x / r, 0.0, p.z / r)));
                        limit = t;
                        break;
                    }
                }
            }
        }
    }
    if caps && d.y.abs() > 1e-12 {
        for s in [1.0f32, -1.0] {
            let t = (s * h - o.y) / d.y;
            if t > t_min && t < limit {
                let (x, z) = (o.x + t * d.x, o.z + t * d.z);
                if x * x + z * z <= r * r {
                    best = Some((t, Vector::new(0.0, s, 0.0)));
                    limit = t;
                }
            }
        }
    }
    best
}

/// Luminance-derived reflectivity for robot parts (white shells reflect, black hands much less).
fn reflectivity_from_color(c: [f32; 3]) -> f32 {
    (0.08 + 0.85 * (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])).clamp(0.02, 0.95)
}

impl SceneGeometry {
    /// Collects every collider of the simulator (robot links included) as primitives at their current poses.
    pub fn from_sim(sim: &Simulator) -> Self {
        let mut geo = SceneGeometry::default();
        let mut env_index: std::collections::HashMap<String, u16> =
            std::collections::HashMap::new();
        let mut robot_index: std::collections::HashMap<(usize, usize), u16> =
            std::collections::HashMap::new();
        for (handle, collider) in sim.world_colliders() {
            let material = if let Some((link, shape)) = sim.collider_shape(handle) {
                *robot_index.entry((link, shape)).or_insert_with(|| {
                    let m = &sim.model().links[link];
                    let color = m.shapes[shape].color;
                    geo.materials.push(Material {
                        label: m.name.clone(),
                        color,
                        reflectivity: reflectivity_from_color(color),
                        checker: false,
                    });
                    (geo.materials.len() - 1) as u16
                })
            } else if let Some(sm) = sim.collider_material(collider) {
                *env_index.entry(sm.label.clone()).or_insert_with(|| {
                    geo.materials.push(Material {
                        label: sm.label.clone(),
                        color: sm.color,
                        reflectivity: sm.reflectivity,
                        checker: sm.label == "floor",
                    });
                    (geo.materials.len() - 1) as u16
                })
            } else {
                continue;
            };
            geo.push_shape(
                collider.shape().as_typed_shape(),
                *collider.position(),
                material,
            );
        }
        geo
    }

    fn push_shape(&mut self, shape: TypedShape<'_>, pose: Pose, material: u16) {
        match shape {
            TypedShape::Cuboid(c) => self.prims.push(Primitive::new(
                PrimShape::Cuboid {
                    half: c.half_extents,
                },
                pose,
                material,
            )),
            TypedShape::Ball(b) => self.prims.push(Primitive::new(
                PrimShape::Ball { radius: b.radius },
                pose,
                material,
            )),
            TypedShape::Cylinder(c) => self.prims.push(Primitive::new(
                PrimShape::Cylinder {
                    half_height: c.half_height,
                    radius: c.radius,
                },
                pose,
                material,
            )),
            TypedShape::Capsule(c) => {
                let (a, b) = (c.segment.a, c.segment.b);
                let axis = b - a;
                let len = axis.length();
                let rot = if len > 1e-9 {
                    rapier3d::math::Rotation::from_rotation_arc(Vector::Y, axis / len)
                } else {
                    rapier3d::math::Rotation::IDENTITY
                };
                let local = Pose::from_parts((a + b) * 0.5, rot);
                self.prims.push(Primitive::new(
                    PrimShape::Capsule {
                        half_height: len / 2.0,
                        radius: c.radius,
                    },
                    pose * local,
                    material,
                ));
            }
            TypedShape::Compound(c) => {
                for (sub_pose, sub) in c.shapes() {
                    self.push_shape(sub.as_typed_shape(), pose * *sub_pose, material);
                }
            }
            _ => {}
        }
    }

    /// Every primitive as triangles (world frame), for exporting the scene to a triangle-based peer.
    pub fn triangles(&self) -> Vec<[Vector; 3]> {
        let mut out = Vec::new();
        for p in &self.prims {
            let (verts, idx) = match p.shape {
                PrimShape::Cuboid { half } => {
                    rapier3d::parry::shape::Cuboid::new(half).to_trimesh()
                }
                PrimShape::Ball { radius } => {
                    rapier3d::parry::shape::Ball::new(radius).to_trimesh(24, 16)
                }
                PrimShape::Capsule {
                    half_height,
                    radius,
                } => rapier3d::parry::shape::Capsule::new_y(half_height, radius).to_trimesh(24, 12),
                PrimShape::Cylinder {
                    half_height,
                    radius,
                } => rapier3d::parry::shape::Cylinder::new(half_height, radius).to_trimesh(48),
            };
            for t in idx {
                out.push([
                    p.pose.transform_point(verts[t[0] as usize]),
                    p.pose.transform_point(verts[t[1] as usize]),
                    p.pose.transform_point(verts[t[2] as usize]),
                ]);
            }
        }
        out
    }
}
