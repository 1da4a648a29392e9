//! The CPU ray caster: primary rays through every pixel against the frame's analytic primitives.
//!
//! Primary rays share one origin, so instead of a general BVH each primitive's bounding box is
//! projected into the image once per frame and listed in the 8 x 8-pixel tiles it can cover, sorted
//! by the nearest depth it can have. A ray walks its tile's short list near-to-far and stops as
//! soon as the next primitive cannot be closer than its hit. Tiles are processed in parallel bands.

use rapier3d::math::{Matrix, Pose, Vector};
use rayon::prelude::*;

use super::camera::Intrinsics;
use super::geometry::{BundleHits, PrimShape, RayBundle, SceneGeometry, BUNDLE};
use super::shade::{shade_tile, Lighting, TileLanes, TileShade};

const TILE: usize = 8;
// A tile's pixels are the shading's lanes.
const _: () = assert!(TILE * TILE == super::shade::LANES && TILE * TILE == BUNDLE);
/// Geometry closer than this (m, z-depth) is not seen: far below any depth camera's minimum range.
const NEAR: f32 = 1e-3;
/// Material index of pixels that hit nothing.
pub const NO_HIT: u16 = u16::MAX;

/// What one frame's rays found (before any sensor noise).
#[derive(Clone, Debug)]
pub struct RenderOutput {
    pub intrinsics: Intrinsics,
    /// Exact z-depth in metres, 0 where the ray hit nothing within range.
    pub depth: Vec<f32>,
    /// |cos| of the angle between the ray and the surface normal (0 where no hit).
    pub cos_incidence: Vec<f32>,
    /// Material index per pixel into `SceneGeometry::materials`, or [`NO_HIT`].
    pub material: Vec<u16>,
    /// Shaded colour (sRGB-ish, gamma 2), empty unless requested.
    pub color: Vec<[u8; 3]>,
}

#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// Rays stop at this z-depth (m).
    pub max_depth: f32,
    /// Compute the shaded colour as well.
    pub shade: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            max_depth: 20.0,
            shade: true,
        }
    }
}

/// How a pixel that hit a primitive looks to the shading: its material index, albedo, and 1 for a
/// checkered material (0 otherwise).
struct Look {
    material: u16,
    albedo: [f32; 3],
    checker: f32,
}

/// A pixel that hit nothing.
const MISS: Look = Look {
    material: NO_HIT,
    albedo: [0.0; 3],
    checker: 0.0,
};

/// Per-frame, per-primitive data in the camera's terms.
struct FramePrim {
    /// Camera origin in the primitive's local frame.
    origin: Vector,
    /// Camera-to-local rotation (applied to camera-frame ray directions).
    cam_to_local: Matrix,
    /// Local-to-camera rotation (for normals).
    local_to_cam: Matrix,
}

/// Bounds on where the rays of one tile can meet a primitive's local box, by interval arithmetic on
/// the box's three slabs. The rays of a tile have directions (x, y, 1) with x and y in the tile's
/// ranges, so each local direction component is a linear function of (x, y) and its range over the
/// tile is exact; each slab's entry and exit depths then have bounds too.
///
/// Why: a primitive's projected box gives one nearest depth for all its tiles. The floor and the
/// table span the image from just below the camera, so every ray tested the floor first and mostly
/// hit the table in front of it (28 percent of all intersection tests in a Pick&Place
/// demonstration). Per tile, the floor's entry lies beyond the table's and is skipped.
struct SlabBound {
    /// Columns of the camera-to-local rotation: local direction = c0 x + c1 y + c2.
    c: [Vector; 3],
    origin: Vector,
    half: Vector,
}

/// Relative slack on the bounds, far above the rounding of the per-ray arithmetic they stand in for.
const BOUND_SLACK: f32 = 1e-4;

impl SlabBound {
    fn new(fp: &FramePrim, half: Vector) -> Self {
        Self {
            c: [
                fp.cam_to_local.x_axis,
                fp.cam_to_local.y_axis,
                fp.cam_to_local.z_axis,
            ],
            origin: fp.origin,
            half,
        }
    }

    /// A lower bound on the depth at which any ray of the tile with direction ranges [x0, x1] and
    /// [y0, y1] enters the box, or `None` when every such ray misses it.
    #[inline]
    fn tile_depth(&self, x0: f32, x1: f32, y0: f32, y1: f32) -> Option<f32> {
        let mut enter = f32::MIN;
        let mut exit = f32::MAX;
        for k in 0..3 {
            let (a, b, c) = (self.c[0][k], self.c[1][k], self.c[2][k]);
            let lo = c + (a * x0).min(a * x1) + (b * y0).min(b * y1);
            let hi = c + (a * x0).max(a * x1) + (b * y0).max(b * y1);
            let (o, hk) = (self.origin[k], self.half[k]);
            if lo > 0.0 {
                // Moving up the axis: in at -h, out at +h.
                let n_in = -hk - o;
                let n_out = hk - o;
                enter = enter.max(if n_in > 0.0 { n_in / hi } else { n_in / lo });
                exit = exit.min(if n_out > 0.0 { n_out / lo } else { n_out / hi });
            } else if hi < 0.0 {
                let n_in = hk - o;
                let n_out = -hk - o;
                enter = enter.max(if n_in < 0.0 { n_in / lo } else { n_in / hi });
                exit = exit.min(if n_out < 0.0 { n_out / hi } else { n_out / lo });
            } else if o < -hk {
                // Some rays run parallel to the slab and never reach it; the others enter late.
                if hi <= 0.0 {
                    return None;
                }
                enter = enter.max((-hk - o) / hi);
            } else if o > hk {
                if lo >= 0.0 {
                    return None;
                }
                enter = enter.max((hk - o) / lo);
            }
        }
        let enter = enter - BOUND_SLACK * enter.abs() - 1e-6;
        let exit = exit + BOUND_SLACK * exit.abs() + 1e-6;
        (enter <= exit && exit > NEAR).then_some(enter)
    }
}

/// Renders `geo` from a camera at `cam_pose` (optical frame: x right, y down, z forward).
pub fn render(
    geo: &SceneGeometry,
    cam_pose: &Pose,
    intr: &Intrinsics,
    opts: &RenderOptions,
) -> RenderOutput {
    let (w, h) = (intr.width as usize, intr.height as usize);
    let cam_rot = Matrix::from_quat(cam_pose.rotation);
    let cam_inv = cam_pose.inverse();
    let tiles_x = w.div_ceil(TILE);
    let tiles_y = h.div_ceil(TILE);

    // Project every primitive into the tiles it may cover.
    let mut frame_prims = Vec::with_capacity(geo.prims.len());
    let mut covers: Vec<(usize, usize, usize, usize, f32)> = Vec::with_capacity(geo.prims.len());
    for p in &geo.prims {
        let cam_to_local = p.inv_rot * cam_rot;
        frame_prims.push(FramePrim {
            origin: p.inv_rot * (cam_pose.translation - p.pose.translation),
            cam_to_local,
            local_to_cam: cam_to_local.transpose(),
        });
        let he = p.local_half_extents();
        // Camera-frame corners of the primitive's box; the part in front of the near plane is the
        // convex hull of the front corners and the points where box edges cross the plane.
        let mut corners = [Vector::ZERO; 8];
        for (k, c) in corners.iter_mut().enumerate() {
            let local = Vector::new(
                if k & 1 == 0 { -he.x } else { he.x },
                if k & 2 == 0 { -he.y } else { he.y },
                if k & 4 == 0 { -he.z } else { he.z },
            );
            *c = cam_inv.transform_point(p.pose.transform_point(local));
        }
        let (mut umin, mut umax, mut vmin, mut vmax, mut zmin, mut zmax) =
            (f32::MAX, f32::MIN, f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        let mut add = |pc: Vector| {
            let (u, v) = (
                intr.fx * pc.x / pc.z + intr.cx,
                intr.fy * pc.y / pc.z + intr.cy,
            );
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        };
        for c in &corners {
            zmin = zmin.min(c.z);
            zmax = zmax.max(c.z);
            if c.z >= NEAR {
                add(*c);
            }
        }
        if zmin < NEAR && zmax > NEAR {
            for a in 0..8usize {
                for bit in [1usize, 2, 4] {
                    let b = a | bit;
                    if b == a {
                        continue;
                    }
                    let (ca, cb) = (corners[a], corners[b]);
                    if (ca.z < NEAR) != (cb.z < NEAR) {
                        let t = (NEAR - ca.z) / (cb.z - ca.z);
                        add(ca + (cb - ca) * t);
                    }
                }
            }
        }
        zmin = zmin.max(NEAR);
        if zmax <= NEAR || zmin >= opts.max_depth {
            covers.push((1, 0, 1, 0, 0.0));
            continue;
        }
        if umax < -1.0 || vmax < -1.0 || umin > w as f32 + 1.0 || vmin > h as f32 + 1.0 {
            covers.push((1, 0, 1, 0, 0.0));
            continue;
        }
        let tx0 = ((umin - 1.0).max(0.0) as usize / TILE).min(tiles_x - 1);
        let tx1 = ((umax + 1.0).max(0.0) as usize / TILE).min(tiles_x - 1);
        let ty0 = ((vmin - 1.0).max(0.0) as usize / TILE).min(tiles_y - 1);
        let ty1 = ((vmax + 1.0).max(0.0) as usize / TILE).min(tiles_y - 1);
        covers.push((tx0, tx1, ty0, ty1, zmin));
    }
    // Ray directions per column and row (z = 1), so no division per pixel.
    let xs: Vec<f32> = (0..w).map(|u| (u as f32 - intr.cx) / intr.fx).collect();
    let ys: Vec<f32> = (0..h).map(|v| (v as f32 - intr.cy) / intr.fy).collect();
    // Every (tile, primitive) pair the projected boxes give, with the tile's own depth bound; pairs
    // whose rays all miss the primitive's box are dropped.
    let n_tiles = tiles_x * tiles_y;
    let mut pairs: Vec<(u32, f32, u32)> = Vec::new();
    for (pi, &(tx0, tx1, ty0, ty1, zmin)) in covers.iter().enumerate() {
        if tx0 > tx1 || ty0 > ty1 {
            continue;
        }
        let slabs = SlabBound::new(&frame_prims[pi], geo.prims[pi].local_half_extents());
        for ty in ty0..=ty1 {
            let (y0, y1) = (ys[ty * TILE], ys[((ty + 1) * TILE).min(h) - 1]);
            for tx in tx0..=tx1 {
                let (x0, x1) = (xs[tx * TILE], xs[((tx + 1) * TILE).min(w) - 1]);
                if let Some(z) = slabs.tile_depth(x0, x1, y0, y1) {
                    pairs.push(((ty * tiles_x + tx) as u32, z.max(zmin), pi as u32));
                }
            }
        }
    }
    // Tile lists in compressed rows: counts, offsets, then entries sorted by nearest depth.
    let mut offsets = vec![0u32; n_tiles + 1];
    for &(t, _, _) in &pairs {
        offsets[t as usize + 1] += 1;
    }
    for i in 0..n_tiles {
        offsets[i + 1] += offsets[i];
    }
    let mut fill = offsets.clone();
    let mut entries = vec![(0.0f32, 0u32); pairs.len()];
    for &(t, z, pi) in &pairs {
        entries[fill[t as usize] as usize] = (z, pi);
        fill[t as usize] += 1;
    }
    for t in 0..n_tiles {
        entries[offsets[t] as usize..offsets[t + 1] as usize]
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    }

    let mut depth = vec![0.0f32; w * h];
    let mut cos_incidence = vec![0.0f32; w * h];
    let mut material = vec![NO_HIT; w * h];
    let mut color = if opts.shade {
        vec![[0u8; 3]; w * h]
    } else {
        Vec::new()
    };
    let band = TILE * w;
    let lighting = Lighting::new(cam_pose);
    // What a pixel needs of the primitive it hit, looked up once per frame.
    let looks: Vec<Look> = geo
        .prims
        .iter()
        .map(|p| {
            let m = geo.materials.get(p.material as usize);
            Look {
                material: p.material,
                albedo: m.map_or([0.0; 3], |m| m.color),
                checker: if m.is_some_and(|m| m.checker) {
                    1.0
                } else {
                    0.0
                },
            }
        })
        .collect();

    // A tile at a time: its rays meet each listed primitive in turn (the shape matched once per
    // tile, not per ray), then the tile is shaded as lanes.
    let shade_band = |ty: usize,
                      d_band: &mut [f32],
                      c_band: &mut [f32],
                      m_band: &mut [u16],
                      col_band: Option<&mut [[u8; 3]]>| {
        let mut col_band = col_band;
        let rows = d_band.len() / w;
        let mut hits = BundleHits::default();
        let mut lanes = TileLanes::default();
        let mut shaded = TileShade::default();
        let mut mats = [NO_HIT; TILE * TILE];
        for tx in 0..tiles_x {
            let list = &entries
                [offsets[ty * tiles_x + tx] as usize..offsets[ty * tiles_x + tx + 1] as usize];
            let u0 = tx * TILE;
            let cols = (w - u0).min(TILE);
            let n = rows * cols;
            for r in 0..rows {
                for c in 0..cols {
                    lanes.dx[r * cols + c] = xs[u0 + c];
                    lanes.dy[r * cols + c] = ys[ty * TILE + r];
                }
            }
            hits.reset(n, opts.max_depth);
            for &(zmin, pi) in list {
                let fp = &frame_prims[pi as usize];
                let rays = RayBundle {
                    origin: fp.origin,
                    cam_to_local: &fp.cam_to_local,
                    local_to_cam: &fp.local_to_cam,
                    zmin,
                    t_min: NEAR,
                    dx: &lanes.dx[..n],
                    dy: &lanes.dy[..n],
                };
                let tested = geo.prims[pi as usize].intersect_bundle(&rays, &mut hits, pi);
                // The list is sorted by nearest depth: no later entry can be closer either.
                if !tested {
                    break;
                }
            }
            // Each hit's depth, camera-frame normal and look, into the lanes.
            #[allow(clippy::needless_range_loop)] // one index into eight arrays
            for k in 0..n {
                let pi = hits.id[k];
                let hit = pi != u32::MAX;
                let look = if hit { &looks[pi as usize] } else { &MISS };
                lanes.hit[k] = if hit { 1.0 } else { 0.0 };
                lanes.t[k] = if hit { hits.t[k] } else { 0.0 };
                for c in 0..3 {
                    lanes.n[c][k] = if hit { hits.n[c][k] } else { 0.0 };
                    lanes.albedo[c][k] = look.albedo[c];
                }
                lanes.checker[k] = look.checker;
                mats[k] = look.material;
            }
            shade_tile(&lighting, &lanes, &mut shaded, opts.shade);
            for r in 0..rows {
                let (i0, k0) = (r * w + u0, r * cols);
                d_band[i0..i0 + cols].copy_from_slice(&lanes.t[k0..k0 + cols]);
                c_band[i0..i0 + cols].copy_from_slice(&shaded.cos[k0..k0 + cols]);
                m_band[i0..i0 + cols].copy_from_slice(&mats[k0..k0 + cols]);
                if let Some(col) = col_band.as_deref_mut() {
                    for (c, px) in col[i0..i0 + cols].iter_mut().enumerate() {
                        let k = k0 + c;
                        *px = [shaded.rgb[0][k], shaded.rgb[1][k], shaded.rgb[2][k]];
                    }
                }
            }
        }
    };

    if opts.shade {
        depth
            .par_chunks_mut(band)
            .zip(cos_incidence.par_chunks_mut(band))
            .zip(material.par_chunks_mut(band))
            .zip(color.par_chunks_mut(band))
            .enumerate()
            .for_each(|(ty, (((d, c), m), col))| shade_band(ty, d, c, m, Some(col)));
    } else {
        depth
            .par_chunks_mut(band)
            .zip(cos_incidence.par_chunks_mut(band))
            .zip(material.par_chunks_mut(band))
            .enumerate()
            .for_each(|(ty, ((d, c), m))| shade_band(ty, d, c, m, None));
    }
    // Misses are reported as 0 (no return), as the L515 does.
    RenderOutput {
        intrinsics: *intr,
        depth,
        cos_incidence,
        material,
        color,
    }
}

/// The shape kinds present, for reports.
pub fn shape_counts(geo: &SceneGeometry) -> [usize; 4] {
    let mut c = [0; 4];
    for p in &geo.prims {
        c[match p.shape {
            PrimShape::Cuboid { .. } => 0,
            PrimShape::Ball { .. } => 1,
            PrimShape::Capsule { .. } => 2,
            PrimShape::Cylinder { .. } => 3,
        }] += 1;
    }
    c
}
