//! The point-cloud pipeline, stage by stage as plain functions, identical to iDP3's processing
//! (`../shared/reference/idp3-reference.md` section 2), so a real L515 backend reuses them unchanged.
//!
//! Egocentric (iDP3): clip depth to [0.01, 1.0] m, back-project in the camera frame, keep
//! 0.1 < z < 1.0, 5 mm voxel grid keeping the first point per voxel (output in sorted key order),
//! sample with replacement to N points (zero-padding when short), shuffle. No calibration or
//! segmentation. World frame (DP3): the same back-projection moved by the camera pose, cropped to a
//! workspace box, then farthest-point sampled.

use rapier3d::math::{Pose, Vector};
use wide::bytemuck::cast;
use wide::{f32x8, i32x8};

use super::camera::Intrinsics;
use crate::util::lanes::{floor_i32, FLOOR_RANGE};
use crate::util::rng::Rng;

/// A point: x, y, z (m) and r, g, b (0-255 as floats), iDP3's 6-d layout.
pub type Point = [f32; 6];

/// iDP3's depth clip.
pub const CLIP_MIN: f32 = 0.01;
pub const CLIP_MAX: f32 = 1.0;
/// iDP3's depth crop (strict inequalities).
pub const CROP_NEAR: f32 = 0.1;
pub const CROP_FAR: f32 = 1.0;
/// iDP3's voxel size (m).
pub const VOXEL: f32 = 0.005;

/// The camera-frame point of pixel `i` at depth `z`, with its colour.
#[inline]
fn pixel_point(i: usize, z: f32, color: Option<&[[u8; 3]]>, intr: &Intrinsics) -> Point {
    let w = intr.width as usize;
    let c = color.map(|c| c[i]).unwrap_or([0, 0, 0]);
    camera_point((i % w) as f32, (i / w) as f32, z, c, intr)
}

/// The camera-frame point of pixel (u, v) at depth `z` with colour `c`.
#[inline]
fn camera_point(u: f32, v: f32, z: f32, c: [u8; 3], intr: &Intrinsics) -> Point {
    [
        (u - intr.cx) * z / intr.fx,
        (v - intr.cy) * z / intr.fy,
        z,
        c[0] as f32,
        c[1] as f32,
        c[2] as f32,
    ]
}

/// Stage 1: clips depth in place (invalid zeros become `lo`, as in iDP3, and are cropped later).
pub fn clip_depth(depth: &mut [f32], lo: f32, hi: f32) {
    for z in depth {
        *z = z.clamp(lo, hi);
    }
}

/// Stage 2: back-projection in the camera frame (x right, y down, z forward), with colour when given.
pub fn back_project(depth: &[f32], color: Option<&[[u8; 3]]>, intr: &Intrinsics) -> Vec<Point> {
    depth
        .iter()
        .enumerate()
        .map(|(i, &z)| pixel_point(i, z, color, intr))
        .collect()
}

/// Stage 3: keeps points with near < z < far.
pub fn crop_depth_range(points: &mut Vec<Point>, near: f32, far: f32) {
    points.retain(|p| p[2] > near && p[2] < far);
}

/// Clip, back-projection and crop fused into one pass over the depth image (the same result as the
/// three stages in a row, without materialising the dropped points).
pub fn depth_to_camera_points(
    depth: &[f32],
    color: Option<&[[u8; 3]]>,
    intr: &Intrinsics,
) -> Vec<Point> {
    let mut out = Vec::with_capacity(depth.len() / 2);
    let w = (intr.width as usize).max(1);
    // Row by row, so the pixel coordinates need no division per point.
    for (v, row) in depth.chunks(w).enumerate() {
        for (u, &raw) in row.iter().enumerate() {
            let z = raw.clamp(CLIP_MIN, CLIP_MAX);
            if z > CROP_NEAR && z < CROP_FAR {
                let c = color.map(|c| c[v * w + u]).unwrap_or([0, 0, 0]);
                out.push(camera_point(u as f32, v as f32, z, c, intr));
            }
        }
    }
    out
}

/// floor(x / size) without a libm call: truncate, then step down for negative non-integers.
#[inline]
fn voxel_cell(x: f32, size: f32) -> i64 {
    let q = x / size;
    let t = q as i64;
    if (t as f32) > q {
        t - 1
    } else {
        t
    }
}

/// The voxel key iDP3 uses: g = floor(xyz / size), key = gx + gy * 10^4 + gz * 10^8.
#[inline]
pub fn voxel_key(p: &Point, size: f32) -> i64 {
    voxel_cell(p[0], size) + voxel_cell(p[1], size) * 10_000 + voxel_cell(p[2], size) * 100_000_000
}

/// Stage 4: voxel grid sampling, the first point of each voxel, in ascending key order (as
/// `np.unique(..., return_index=True)` gives). No averaging.
pub fn voxel_grid_first(points: &[Point], size: f32) -> Vec<Point> {
    // A point whose key equals the previous point's is never the first of its voxel, so it can be
    // dropped before sorting (points from a depth image arrive in scan order, neighbours share voxels).
    let mut keyed: Vec<(i64, u32)> = Vec::with_capacity(points.len() / 2);
    let mut prev = None;
    for (i, p) in points.iter().enumerate() {
        let k = voxel_key(p, size);
        if prev != Some(k) {
            keyed.push((k, i as u32));
            prev = Some(k);
        }
    }
    // Sort by (key, index): packed into one u64 when the keys allow it (much faster to sort).
    const IDX_BITS: u32 = 24;
    const BIAS: i64 = 1 << 38;
    let packable = points.len() < (1 << IDX_BITS) && keyed.iter().all(|(k, _)| k.abs() < BIAS);
    let mut out = Vec::with_capacity(keyed.len());
    if packable {
        let mut packed: Vec<u64> = keyed
            .iter()
            .map(|&(k, i)| (((k + BIAS) as u64) << IDX_BITS) | i as u64)
            .collect();
        packed.sort_unstable();
        let mut last = u64::MAX;
        for p in packed {
            let k = p >> IDX_BITS;
            if k != last {
                out.push(points[(p & ((1 << IDX_BITS) - 1)) as usize]);
                last = k;
            }
        }
    } else {
        keyed.sort_unstable();
        let mut last = None;
        for (k, i) in keyed {
            if last != Some(k) {
                out.push(points[i as usize]);
                last = Some(k);
            }
        }
    }
    out
}

/// The largest box (in voxels) the unordered voxel grid marks in a dense bit grid (32 MB).
const DENSE_GRID_CELLS: u64 = 1 << 28;

/// The same points as [`voxel_grid_first`] (the first point of every voxel) in first-occurrence
/// order instead of key order, found with a dense bit grid (or a hash set for widely spread
/// points) rather than a sort. The egocentric pipeline
/// uses it: the next stage samples uniformly with replacement and shuffles, so the order of its
/// input does not change the distribution of the result.
pub fn voxel_grid_first_unordered(points: &[Point], size: f32) -> Vec<Point> {
    let cell = |x: f32| voxel_cell(x, size);
    let cells: Vec<[i64; 3]> = points
        .iter()
        .map(|p| [cell(p[0]), cell(p[1]), cell(p[2])])
        .collect();
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for c in &cells {
        for k in 0..3 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
    }
    let dims: Vec<u64> = (0..3).map(|k| (hi[k] - lo[k] + 1).max(1) as u64).collect();
    let volume = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
    let mut out = Vec::with_capacity(points.len() / 2);
    if !points.is_empty() && volume <= DENSE_GRID_CELLS {
        // A dense bit grid over the occupied box: neighbouring pixels touch neighbouring bits, so
        // this stays in cache where a hash table would not (an egocentric cloud's box is ~1 MB).
        let mut bits = vec![0u64; volume.div_ceil(64) as usize];
        for (p, c) in points.iter().zip(&cells) {
            let idx = ((c[2] - lo[2]) as u64 * dims[1] + (c[1] - lo[1]) as u64) * dims[0]
                + (c[0] - lo[0]) as u64;
            let (w, b) = ((idx >> 6) as usize, 1u64 << (idx & 63));
            if bits[w] & b == 0 {
                bits[w] |= b;
                out.push(*p);
            }
        }
        return out;
    }
    let cap = (points.len() * 2).next_power_of_two().max(16);
    let mask = cap - 1;
    const EMPTY: i64 = i64::MIN;
    let mut table = vec![EMPTY; cap];
    for p in points {
        let k = voxel_key(p, size);
        let mut slot = ((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 20) as usize & mask;
        loop {
            let e = table[slot];
            if e == k {
                break;
            }
            if e == EMPTY {
                table[slot] = k;
                out.push(*p);
                break;
            }
            slot = (slot + 1) & mask;
        }
    }
    out
}

/// A bit per voxel of a box, in 4 x 4 x 4 blocks of one word each, all zero between uses: the
/// voxels a cloud has marked are cleared after it, not the whole box.
#[derive(Default)]
struct VoxelMarks {
    words: Vec<u64>,
    /// The words a cloud has set (its first `touched_len`).
    touched: Vec<u32>,
    touched_len: usize,
    /// Room for every pixel's point: lanes write unconditionally and advance on a new voxel.
    points: Vec<Point>,
}

thread_local! {
    /// One grid per thread, reused by every cloud the thread makes (a megabyte to zero per frame
    /// otherwise).
    static MARKS: std::cell::RefCell<VoxelMarks> = std::cell::RefCell::default();
}

/// The voxel box every point the egocentric crop can keep falls in, from the image size and the
/// intrinsics alone (x and y are monotonic in the pixel and the depth, so the corners of the
/// image at the crop's depths bound them), with two voxels of margin for rounding; `None` when
/// the box is too large for a dense grid.
fn crop_voxel_box(intr: &Intrinsics, rows: usize, size: f32) -> Option<([i32; 3], [u64; 3])> {
    let (w, h) = (intr.width.max(1) as f32, rows.max(1) as f32);
    let mut lo = [f32::MAX; 3];
    let mut hi = [f32::MIN; 3];
    for z in [CROP_NEAR, CROP_FAR] {
        for (u, v) in [(0.0, 0.0), (w - 1.0, h - 1.0)] {
            let p = [(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z];
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] / size);
                hi[k] = hi[k].max(p[k] / size);
            }
        }
    }
    let range = FLOOR_RANGE / 2.0;
    if lo.iter().chain(&hi).any(|q| !(q.abs() < range)) {
        return None;
    }
    let lo = lo.map(|q| q.floor() as i32 - 2);
    let blocks: [u64; 3] =
        std::array::from_fn(|k| ((hi[k].floor() as i32 + 2 - lo[k]) / 4 + 1) as u64);
    let words = blocks[0].checked_mul(blocks[1])?.checked_mul(blocks[2])?;
    (words <= DENSE_GRID_CELLS / 64).then_some((lo, blocks))
}

/// The egocentric pipeline's clip, back-projection, crop and voxel grid fused:
/// `voxel_grid_first_unordered(&depth_to_camera_points(depth, color, intr), size)`, the same
/// points in the same order, bit for bit.
///
/// Why: the stages in a row cost a sixth of a demonstration's CPU time in passes over
/// intermediate arrays (every kept point, then its voxel, then a bit grid over the occupied box,
/// zeroed per frame). Here eight pixels of a row are back-projected at once in vector lanes, and
/// each kept pixel's voxel is marked in a grid over a box known from the intrinsics, so a point
/// is written only when it is the first of its voxel.
pub fn camera_voxel_points(
    depth: &[f32],
    color: Option<&[[u8; 3]]>,
    intr: &Intrinsics,
    size: f32,
) -> Vec<Point> {
    let w = (intr.width as usize).max(1);
    let stage_by_stage =
        || voxel_grid_first_unordered(&depth_to_camera_points(depth, color, intr), size);
    let Some((lo, blocks)) = crop_voxel_box(intr, depth.len().div_ceil(w), size) else {
        return stage_by_stage();
    };
    MARKS.with_borrow_mut(|marks| {
        let words = (blocks[0] * blocks[1] * blocks[2]) as usize;
        if marks.words.len() < words {
            marks.words.resize(words, 0);
        }
        // Eight lanes past the last pixel: the padding of a row's last chunk.
        let room = depth.len() + 8;
        if marks.points.len() < room {
            marks.points.resize(room, [0.0; 6]);
            marks.touched.resize(room, 0);
        }
        let found = mark_first_points(depth, color, intr, size, lo, blocks, marks);
        for &word in &marks.touched[..marks.touched_len] {
            marks.words[word as usize] = 0;
        }
        marks.touched_len = 0;
        match found {
            Some(n) => marks.points[..n].to_vec(),
            None => stage_by_stage(),
        }
    })
}

/// The lanes pass of [`camera_voxel_points`]: the number of points written to `marks.points`,
/// or `None` when a point falls outside the box (which the margin rules out, but the result must
/// not depend on it). Branch-free per lane: which lanes are kept and which voxels are new is
/// data the processor cannot predict.
fn mark_first_points(
    depth: &[f32],
    color: Option<&[[u8; 3]]>,
    intr: &Intrinsics,
    size: f32,
    lo: [i32; 3],
    blocks: [u64; 3],
    marks: &mut VoxelMarks,
) -> Option<usize> {
    let w = (intr.width as usize).max(1);
    let s = f32x8::splat;
    let (cx, cy, fx, fy, size8) = (s(intr.cx), s(intr.cy), s(intr.fx), s(intr.fy), s(size));
    let lane_u = f32x8::new(std::array::from_fn(|i| i as f32));
    let (lo8, top) = (
        lo.map(i32x8::splat),
        blocks.map(|b| i32x8::splat(b as i32 * 4)),
    );
    let VoxelMarks {
        words,
        touched,
        touched_len,
        points,
    } = marks;
    let mut n = 0;
    for (v, row) in depth.chunks(w).enumerate() {
        let y_pix = s(v as f32);
        for (j, chunk) in row.chunks(8).enumerate() {
            let mut raw = [0.0f32; 8];
            raw[..chunk.len()].copy_from_slice(chunk);
            // The clip to [CLIP_MIN, CLIP_MAX] changes no depth the crop keeps, so the crop alone
            // decides (zero padding past the row's end is cropped too).
            let z = f32x8::new(raw);
            let keep = z.simd_gt(s(CROP_NEAR)) & z.simd_lt(s(CROP_FAR));
            let lanes = keep.to_bitmask();
            if lanes == 0 {
                continue;
            }
            let u0 = j * 8;
            let x = (s(u0 as f32) + lane_u - cx) * z / fx;
            let y = (y_pix - cy) * z / fy;
            // Voxel coordinates relative to the box; a kept lane outside it ends the pass.
            let r = [x, y, z].map(|c| floor_i32(c / size8));
            let r: [i32x8; 3] = std::array::from_fn(|k| r[k] - lo8[k]);
            let outside = (0..3).fold(i32x8::ZERO, |m, k| {
                m | r[k].simd_lt(i32x8::ZERO) | r[k].simd_ge(top[k])
            });
            let outside: f32x8 = cast(outside);
            if (outside & keep).any() {
                return None;
            }
            let r = r.map(|r| r.to_array());
            let (x, y, z) = (x.to_array(), y.to_array(), z.to_array());
            let base = v * w + u0;
            for i in 0..8 {
                let kept = (lanes >> i) & 1 != 0;
                // A lane that is not kept touches word 0 with an empty bit and writes no point.
                let c = [r[0][i], r[1][i], r[2][i]].map(|c| if kept { c as u64 } else { 0 });
                let word =
                    (((c[2] >> 2) * blocks[1] + (c[1] >> 2)) * blocks[0] + (c[0] >> 2)) as usize;
                let bit = (1u64 << (((c[2] & 3) << 4) | ((c[1] & 3) << 2) | (c[0] & 3)))
                    & (kept as u64).wrapping_neg();
                let old = words[word];
                words[word] = old | bit;
                touched[*touched_len] = word as u32;
                *touched_len += (old == 0 && bit != 0) as usize;
                let rgb = match color {
                    Some(c) => c[if kept { base + i } else { 0 }],
                    None => [0, 0, 0],
                };
                points[n] = [
                    x[i],
                    y[i],
                    z[i],
                    rgb[0] as f32,
                    rgb[1] as f32,
                    rgb[2] as f32,
                ];
                n += (old & bit == 0 && kept) as usize;
            }
        }
    }
    Some(n)
}

/// Stage 5: exactly `n` points: zero-padded when short, otherwise drawn uniformly with replacement;
/// then shuffled.
pub fn sample_uniform(points: &[Point], n: usize, rng: &mut Rng) -> Vec<Point> {
    let mut out: Vec<Point> = if points.len() < n {
        let mut v = points.to_vec();
        v.resize(n, [0.0; 6]);
        v
    } else {
        (0..n).map(|_| points[rng.below(points.len())]).collect()
    };
    shuffle(&mut out, rng);
    out
}

pub fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i + 1);
        v.swap(i, j);
    }
}

/// The whole egocentric pipeline: depth (m, 0 = no return) to an `n`-point camera-frame cloud.
pub fn egocentric_cloud(
    depth: &[f32],
    color: Option<&[[u8; 3]]>,
    intr: &Intrinsics,
    n: usize,
    rng: &mut Rng,
) -> Vec<Point> {
    let vox = camera_voxel_points(depth, color, intr, VOXEL);
    sample_uniform(&vox, n, rng)
}

/// Moves camera-frame points into the world frame with the camera pose.
pub fn transform_points(points: &mut [Point], pose: &Pose) {
    for p in points {
        let q = pose.transform_point(Vector::new(p[0], p[1], p[2]));
        p[0] = q.x;
        p[1] = q.y;
        p[2] = q.z;
    }
}

/// Keeps points inside the axis-aligned box [lo, hi].
pub fn crop_box(points: &mut Vec<Point>, lo: [f32; 3], hi: [f32; 3]) {
    points.retain(|p| (0..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k]));
}

/// Farthest-point sampling to `n` points, starting from the first point (deterministic; ties go to
/// the lower index). Returns all points, zero-padded to `n`, when there are fewer than `n`.
///
/// Exact, but fast: the points are bucketed in a uniform grid. A new sample can only lower the
/// distance of points closer to it than the current sampling radius, so each step visits only
/// the grid cells within that radius, and each cell keeps its maximum so the next farthest point
/// is found without scanning every point.
pub fn farthest_point_sample(points: &[Point], n: usize) -> Vec<Point> {
    if points.len() <= n {
        let mut v = points.to_vec();
        v.resize(n, [0.0; 6]);
        return v;
    }
    let m = points.len();
    let mut lo = [f32::MAX; 3];
    let mut hi = [f32::MIN; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // About 32 points per cell.
    let g = ((m as f64 / 32.0).cbrt().ceil() as usize).clamp(1, 64);
    let size: Vec<f32> = (0..3)
        .map(|k| ((hi[k] - lo[k]) / g as f32).max(1e-9))
        .collect();
    let cell_of = |p: &Point| -> [usize; 3] {
        [0, 1, 2].map(|k| (((p[k] - lo[k]) / size[k]) as usize).min(g - 1))
    };
    let cell_index = |c: [usize; 3]| (c[2] * g + c[1]) * g + c[0];
    let n_cells = g * g * g;
    // Counting sort of the points by cell (stable, so indices ascend within a cell).
    let mut start = vec![0usize; n_cells + 1];
    let cells: Vec<usize> = points.iter().map(|p| cell_index(cell_of(p))).collect();
    for &c in &cells {
        start[c + 1] += 1;
    }
    for c in 0..n_cells {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; m];
    for (i, &c) in cells.iter().enumerate() {
        order[fill[c]] = i as u32;
        fill[c] += 1;
    }
    let xs: Vec<f32> = order.iter().map(|&i| points[i as usize][0]).collect();
    let ys: Vec<f32> = order.iter().map(|&i| points[i as usize][1]).collect();
    let zs: Vec<f32> = order.iter().map(|&i| points[i as usize][2]).collect();
    let mut dist = vec![f32::INFINITY; m];
    // Per cell: the largest distance and the (sorted) position of the point holding it.
    let mut cell_max = vec![(f32::NEG_INFINITY, usize::MAX); n_cells];
    for c in 0..n_cells {
        if start[c] < start[c + 1] {
            cell_max[c] = (f32::INFINITY, start[c]);
        }
    }
    let better = |a: (f32, usize), b: (f32, usize), order: &[u32]| {
        a.0 > b.0
            || (a.0 == b.0 && a.1 != usize::MAX && (b.1 == usize::MAX || order[a.1] < order[b.1]))
    };
    let mut out = Vec::with_capacity(n);
    let mut current = order
        .iter()
        .position(|&i| i == 0)
        .expect("point 0 is in the grid");
    let mut radius2 = f32::INFINITY;
    for _ in 0..n {
        out.push(points[order[current] as usize]);
        let (cx, cy, cz) = (xs[current], ys[current], zs[current]);
        // Cells within the sampling radius of the new sample.
        let r = radius2.sqrt();
        let range = |k: usize, v: f32| -> (usize, usize) {
            if !r.is_finite() {
                return (0, g - 1);
            }
            let a = (((v - r - lo[k]) / size[k]).floor().max(0.0) as usize).min(g - 1);
            let b = (((v + r - lo[k]) / size[k]).floor().max(0.0) as usize).min(g - 1);
            (a, b)
        };
        let ((x0, x1), (y0, y1), (z0, z1)) = (range(0, cx), range(1, cy), range(2, cz));
        for gz in z0..=z1 {
            for gy in y0..=y1 {
                for gx in x0..=x1 {
                    let c = cell_index([gx, gy, gz]);
                    let (s0, s1) = (start[c], start[c + 1]);
                    if s0 == s1 {
                        continue;
                    }
                    let mut best = (f32::NEG_INFINITY, usize::MAX);
                    for i in s0..s1 {
                        let (dx, dy, dz) = (xs[i] - cx, ys[i] - cy, zs[i] - cz);
                        let v = (dx * dx + dy * dy + dz * dz).min(dist[i]);
                        dist[i] = v;
                        if v > best.0 {
                            best = (v, i);
                        }
                    }
                    cell_max[c] = best;
                }
            }
        }
        let mut best = (f32::NEG_INFINITY, usize::MAX);
        for &cm in &cell_max {
            if better(cm, best, &order) {
                best = cm;
            }
        }
        current = best.1;
        radius2 = best.0;
    }
    out
}

/// The textbook O(n m) farthest-point sampling, kept as the reference the fast one is tested against.
pub fn farthest_point_sample_reference(points: &[Point], n: usize) -> Vec<Point> {
    if points.len() <= n {
        let mut v = points.to_vec();
        v.resize(n, [0.0; 6]);
        return v;
    }
    let mut dist = vec![f32::INFINITY; points.len()];
    let mut out = Vec::with_capacity(n);
    let mut current = 0usize;
    for _ in 0..n {
        out.push(points[current]);
        let c = points[current];
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, p) in points.iter().enumerate() {
            let d = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2))
                .min(dist[i]);
            dist[i] = d;
            if d > best.0 {
                best = (d, i);
            }
        }
        current = best.1;
    }
    out
}

/// DP3's world-frame cloud: back-projection (all valid returns up to `max_depth`), the camera pose,
/// a workspace crop, then farthest-point sampling to `n`.
pub fn world_cloud(
    depth: &[f32],
    color: Option<&[[u8; 3]]>,
    intr: &Intrinsics,
    camera_pose: &Pose,
    workspace: ([f32; 3], [f32; 3]),
    n: usize,
) -> Vec<Point> {
    let mut pts = back_project(depth, color, intr);
    pts.retain(|p| p[2] > 0.0);
    transform_points(&mut pts, camera_pose);
    crop_box(&mut pts, workspace.0, workspace.1);
    farthest_point_sample(&pts, n)
}
