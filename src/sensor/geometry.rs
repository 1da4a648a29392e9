//! The world as the ray caster sees it: analytic primitives (boxes, spheres, capsules, cylinders)
//! with world poses and a material each, taken from the simulator's colliders for one frame.
//!
//! Intersections are exact (no tessellation) and done in each primitive's local frame.

use rapier3d::math::{Matrix, Pose, Vector};
use rapier3d::parry::shape::TypedShape;
use wide::f32x8;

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

    /// [`Self::intersect_local`] for a bundle of rays (see [`RayBundle`]): each ray whose best hit
    /// so far (`hits.t`) lies beyond the bundle's `zmin` is tested, and a closer hit replaces its
    /// entry in `hits`, with its normal turned into the camera frame (what shading reads, so each
    /// pixel's is ready when the tile is done). Returns whether any ray was tested. The shape is
    /// matched once per bundle, not once per ray; each ray sees exactly the tests, in the same
    /// order, as one at a time. Boxes (most of a scene) are tested eight rays at a time in vector
    /// lanes, with the same floating-point operations as [`ray_box`], so the hits are
    /// bit-identical to it.
    pub fn intersect_bundle(&self, rays: &RayBundle<'_>, hits: &mut BundleHits, id: u32) -> bool {
        let (o, t_min) = (rays.origin, rays.t_min);
        let scalar = |from: usize,
                      hits: &mut BundleHits,
                      hit: &dyn Fn(Vector, f32) -> Option<(f32, Vector)>| {
            each(rays, from, hits, id, hit)
        };
        match self.shape {
            PrimShape::Cuboid { half } => {
                let (tested, done) = box_lanes(rays, half, hits, id);
                let rest = scalar(done, hits, &|d, t| ray_box(o, d, half, t_min, t));
                tested | rest
            }
            PrimShape::Ball { radius } => scalar(0, hits, &|d, t| {
                ray_sphere(o, d, Vector::ZERO, radius, t_min, t)
            }),
            PrimShape::Cylinder {
                half_height,
                radius,
            } => scalar(0, hits, &|d, t| {
                ray_cylinder(o, d, half_height, radius, t_min, t, true)
            }),
            PrimShape::Capsule {
                half_height,
                radius,
            } => scalar(0, hits, &|d, t| {
                ray_capsule(o, d, half_height, radius, t_min, t)
            }),
        }
    }
}

/// Rays per bundle: the renderer's 8 x 8-pixel tile.
pub const BUNDLE: usize = 64;

/// One tile's rays as one primitive sees them: from one camera origin, with camera-frame
/// directions `(dx[k], dy[k], 1)`.
pub struct RayBundle<'a> {
    /// The camera origin in the primitive's local frame.
    pub origin: Vector,
    /// Camera-to-local rotation (for the directions) and its inverse (for the normals).
    pub cam_to_local: &'a Matrix,
    pub local_to_cam: &'a Matrix,
    /// The nearest depth the primitive can have in this tile: rays already hit nearer skip it.
    pub zmin: f32,
    /// Hits at or below this distance do not count.
    pub t_min: f32,
    pub dx: &'a [f32],
    pub dy: &'a [f32],
}

/// The nearest hit each ray of a bundle has found so far, a lane per ray.
pub struct BundleHits {
    /// Distance of the hit along the ray (its z-depth), or the search limit while there is none.
    pub t: [f32; BUNDLE],
    /// Id of the primitive hit, `u32::MAX` for none.
    pub id: [u32; BUNDLE],
    /// The hit's camera-frame normal by component (meaningful only where `id` is set).
    pub n: [[f32; BUNDLE]; 3],
}

impl Default for BundleHits {
    fn default() -> Self {
        Self {
            t: [0.0; BUNDLE],
            id: [u32::MAX; BUNDLE],
            n: [[0.0; BUNDLE]; 3],
        }
    }
}

impl BundleHits {
    /// No hits for the first `n` rays, searched up to `t_max`.
    pub fn reset(&mut self, n: usize, t_max: f32) {
        self.t[..n].fill(t_max);
        self.id[..n].fill(u32::MAX);
    }

    #[inline(always)]
    fn set(&mut self, k: usize, t: f32, id: u32, n: Vector) {
        self.t[k] = t;
        self.id[k] = id;
        self.n[0][k] = n.x;
        self.n[1][k] = n.y;
        self.n[2][k] = n.z;
    }
}

/// Rays `from..` of a bundle one at a time against `hit(local direction, t_max)`.
#[inline(always)]
fn each(
    rays: &RayBundle<'_>,
    from: usize,
    hits: &mut BundleHits,
    id: u32,
    hit: &dyn Fn(Vector, f32) -> Option<(f32, Vector)>,
) -> bool {
    let mut tested = false;
    for k in from..rays.dx.len() {
        if rays.zmin < hits.t[k] {
            tested = true;
            let d = *rays.cam_to_local * Vector::new(rays.dx[k], rays.dy[k], 1.0);
            if let Some((t, n)) = hit(d, hits.t[k]) {
                hits.set(k, t, id, *rays.local_to_cam * n);
            }
        }
    }
    tested
}

/// [`ray_box`] for the bundle's rays eight at a time, as far as whole groups of eight go: returns
/// whether any ray was tested and how many rays were covered (the rest go one at a time). Every
/// lane goes through `ray_box`'s operations in its order (glam's matrix product, `<`/`>`
/// selections for min and max, the same comparisons), so it finds the same hits bit for bit; a
/// lane whose direction is not a number takes the scalar path.
#[inline(always)]
fn box_lanes(rays: &RayBundle<'_>, half: Vector, hits: &mut BundleHits, id: u32) -> (bool, usize) {
    let RayBundle {
        origin: o,
        cam_to_local,
        local_to_cam,
        zmin,
        t_min,
        dx,
        dy,
    } = *rays;
    let s = f32x8::splat;
    let load = |a: &[f32], j: usize| f32x8::new(a[j..j + 8].try_into().expect("8 lanes"));
    // glam's min and max (`a < b ? a : b`), not the NaN-aware ones of `wide`.
    let min = |a: f32x8, b: f32x8| a.simd_lt(b).bitselect(a, b);
    let max = |a: f32x8, b: f32x8| a.simd_gt(b).bitselect(a, b);
    let (c0, c1, c2) = (
        cam_to_local.x_axis,
        cam_to_local.y_axis,
        cam_to_local.z_axis,
    );
    // The slab numerators, as `ray_box` forms them.
    let (lo, hi) = (-half - o, half - o);
    let (one, sign) = (s(1.0), s(-0.0));
    let (zmin_l, t_min_l) = (s(zmin), s(t_min));
    let full = dx.len() / 8 * 8;
    let mut tested = false;
    for j in (0..full).step_by(8) {
        let tb = load(&hits.t, j);
        let test = zmin_l.simd_lt(tb);
        if !test.any() {
            continue;
        }
        tested = true;
        let (x, y) = (load(dx, j), load(dy, j));
        // glam's `Mat3 * Vec3`: x_axis * x, plus y_axis * y, plus z_axis * z (z = 1).
        let d: [f32x8; 3] = std::array::from_fn(|k| s(c0[k]) * x + s(c1[k]) * y + s(c2[k]) * one);
        let inv = d.map(|v| one / v);
        let t0: [f32x8; 3] = std::array::from_fn(|k| s(lo[k]) * inv[k]);
        let t1: [f32x8; 3] = std::array::from_fn(|k| s(hi[k]) * inv[k]);
        let tn: [f32x8; 3] = std::array::from_fn(|k| min(t0[k], t1[k]));
        let tf: [f32x8; 3] = std::array::from_fn(|k| max(t0[k], t1[k]));
        let t_near = max(tn[0], max(tn[1], tn[2]));
        let t_far = min(tf[0], min(tf[1], tf[2]));
        let miss = t_near.simd_gt(t_far) | t_far.simd_le(t_min_l) | t_near.simd_ge(tb);
        let enters = t_near.simd_gt(t_min_l);
        let exit_beyond = t_far.simd_ge(tb);
        let hit = test & !miss & (enters | !exit_beyond);
        let nan = d[0].is_nan() | d[1].is_nan() | d[2].is_nan();
        let lanes = hit & !nan;
        // The face: the first axis of the largest entry (smallest exit, from inside).
        let near0 = tn[0].simd_ge(tn[1]) & tn[0].simd_ge(tn[2]);
        let near1 = !near0 & tn[1].simd_ge(tn[2]);
        let far0 = tf[0].simd_le(tf[1]) & tf[0].simd_le(tf[2]);
        let far1 = !far0 & tf[1].simd_le(tf[2]);
        let axis0 = enters.bitselect(near0, far0);
        let axis1 = enters.bitselect(near1, far1);
        let axis2 = !(axis0 | axis1);
        // -signum(d) on the face's axis (d is a number here), +0 on the others.
        let face = |axis: f32x8, dk: f32x8| axis & ((dk & sign) ^ sign | one);
        let t = enters.bitselect(t_near, t_far);
        let n_local = [face(axis0, d[0]), face(axis1, d[1]), face(axis2, d[2])];
        // Into the camera frame, as glam's `Mat3 * Vec3` turns it.
        let (l0, l1, l2) = (
            local_to_cam.x_axis,
            local_to_cam.y_axis,
            local_to_cam.z_axis,
        );
        let n_new: [f32x8; 3] = std::array::from_fn(|k| {
            s(l0[k]) * n_local[0] + s(l1[k]) * n_local[1] + s(l2[k]) * n_local[2]
        });
        let mask = lanes.to_bitmask();
        if mask != 0 {
            let t_out = lanes.bitselect(t, tb).to_array();
            hits.t[j..j + 8].copy_from_slice(&t_out);
            for (k, nk) in n_new.iter().enumerate() {
                let old = load(&hits.n[k], j);
                hits.n[k][j..j + 8].copy_from_slice(&lanes.bitselect(*nk, old).to_array());
            }
            for k in 0..8 {
                if (mask >> k) & 1 != 0 {
                    hits.id[j + k] = id;
                }
            }
        }
        // Lanes whose direction is not a number: one at a time, exactly as `ray_box` does.
        let mut odd = (test & nan).to_bitmask();
        while odd != 0 {
            let k = j + odd.trailing_zeros() as usize;
            odd &= odd - 1;
            let d = *cam_to_local * Vector::new(dx[k], dy[k], 1.0);
            if let Some((t, n)) = ray_box(o, d, half, t_min, hits.t[k]) {
                hits.set(k, t, id, *local_to_cam * n);
            }
        }
    }
    (tested, full)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;

    /// The bundle test as it was before boxes took eight rays at a time: every ray through
    /// [`ray_box`] on its own.
    fn box_bundle_reference(prim: &Primitive, rays: &RayBundle<'_>, hits: &mut BundleHits) {
        let PrimShape::Cuboid { half } = prim.shape else {
            unreachable!("a box")
        };
        for k in 0..rays.dx.len() {
            if rays.zmin < hits.t[k] {
                let d = *rays.cam_to_local * Vector::new(rays.dx[k], rays.dy[k], 1.0);
                if let Some((t, n)) = ray_box(rays.origin, d, half, rays.t_min, hits.t[k]) {
                    hits.set(k, t, 9, *rays.local_to_cam * n);
                }
            }
        }
    }

    fn rotation(rng: &mut Rng, axis_aligned: bool) -> Matrix {
        if axis_aligned {
            // A quarter turn about a coordinate axis: local directions with exact zeros.
            let axis = [Vector::X, Vector::Y, Vector::Z][rng.below(3)];
            let turns = rng.below(4) as f32;
            return Matrix::from_axis_angle(axis, turns * std::f32::consts::FRAC_PI_2);
        }
        let axis = Vector::new(
            rng.range(-1.0, 1.0) as f32,
            rng.range(-1.0, 1.0) as f32,
            rng.range(-1.0, 1.0) as f32,
        )
        .normalize_or(Vector::Z);
        Matrix::from_axis_angle(axis, rng.range(-3.1, 3.1) as f32)
    }

    #[test]
    fn boxes_in_lanes_hit_exactly_as_one_ray_at_a_time() {
        let mut rng = Rng::new(7);
        let (mut hits_seen, mut from_inside, mut odd_lanes) = (0usize, 0usize, 0usize);
        for case in 0..3000 {
            let half = Vector::new(
                rng.range(0.0, 0.8) as f32,
                rng.range(0.01, 0.8) as f32,
                rng.range(0.01, 0.8) as f32,
            );
            let prim = Primitive::new(PrimShape::Cuboid { half }, Pose::IDENTITY, 0);
            // Origins outside, inside and exactly on a face plane.
            let mut origin = Vector::new(
                rng.range(-2.0, 2.0) as f32,
                rng.range(-2.0, 2.0) as f32,
                rng.range(-2.0, 2.0) as f32,
            );
            if case % 7 == 0 {
                origin.x = half.x;
            }
            let inside = origin.abs().cmple(half).all();
            let cam_to_local = rotation(&mut rng, case % 5 == 0);
            let n = [64usize, 61, 8, 3, 17][case % 5];
            let (mut dx, mut dy) = (vec![0.0f32; n], vec![0.0f32; n]);
            for k in 0..n {
                dx[k] = rng.range(-0.8, 0.8) as f32;
                dy[k] = rng.range(-0.6, 0.6) as f32;
                match rng.below(10) {
                    0 => dx[k] = 0.0,
                    1 => dy[k] = -0.0,
                    _ => {}
                }
            }
            let nan_ray = (case % 11 == 0).then(|| rng.below(n));
            if let Some(k) = nan_ray {
                dx[k] = f32::NAN;
            }
            let mut a = BundleHits::default();
            for k in 0..n {
                // Some rays already hit nearer than the box can be, some far beyond.
                a.t[k] = if rng.below(4) == 0 {
                    rng.range(0.0, 0.5) as f32
                } else {
                    rng.range(0.5, 10.0) as f32
                };
                a.id[k] = if rng.below(2) == 0 { 3 } else { u32::MAX };
                for c in 0..3 {
                    a.n[c][k] = rng.range(-1.0, 1.0) as f32;
                }
            }
            let mut b = BundleHits {
                t: a.t,
                id: a.id,
                n: a.n,
            };
            let b_before = b.t;
            let to_cam = cam_to_local.transpose();
            let rays = RayBundle {
                origin,
                cam_to_local: &cam_to_local,
                local_to_cam: &to_cam,
                zmin: rng.range(0.0, 1.0) as f32,
                t_min: 1e-3,
                dx: &dx,
                dy: &dy,
            };
            let tested = prim.intersect_bundle(&rays, &mut a, 9);
            box_bundle_reference(&prim, &rays, &mut b);
            let want = (0..n).any(|k| rays.zmin < b_before[k]);
            assert_eq!(tested, want, "case {case}: tested");
            // A NaN ray that is tested (in a lane group or the tail) goes one at a time.
            odd_lanes += nan_ray.is_some_and(|k| rays.zmin < b_before[k]) as usize;
            for k in 0..n {
                let same = a.t[k].to_bits() == b.t[k].to_bits()
                    && a.id[k] == b.id[k]
                    && (0..3).all(|c| a.n[c][k].to_bits() == b.n[c][k].to_bits());
                assert!(
                    same,
                    "case {case}, ray {k}: {} {} {:?} against {} {} {:?}",
                    a.t[k],
                    a.id[k],
                    [a.n[0][k], a.n[1][k], a.n[2][k]],
                    b.t[k],
                    b.id[k],
                    [b.n[0][k], b.n[1][k], b.n[2][k]]
                );
                if b.id[k] == 9 {
                    hits_seen += 1;
                    from_inside += inside as usize;
                }
            }
        }
        // The cases must reach both of the box's paths and the lanes that go one at a time.
        assert!(hits_seen > 2000, "hits: {hits_seen}");
        assert!(from_inside > 100, "hits from inside: {from_inside}");
        assert!(odd_lanes > 100, "tested NaN rays: {odd_lanes}");
    }
}
