//! The ray caster's shading model, computed for one tile's pixels at a time as lanes.
//!
//! A hit is shaded by a headlight (the cosine of incidence) plus a key light from above, times the
//! material's albedo and, on checkered materials, a 0.25 m world-space checker; a miss gets a dim
//! background that brightens towards the world's up direction; both are gamma-2 encoded.
//!
//! Why lanes: shading a pixel at a time ran as scalar code with a branch per pixel (hit or miss,
//! checker or not) and a table lookup per channel, and was a fifth of a demonstration's CPU time.
//! Here every quantity of a tile is an array of [`LANES`] floats, taken eight at a time in
//! `wide::f32x8` lanes (the compiler left plain loops over the arrays scalar), every pass is
//! branch-free (both sides computed, one selected), and the gamma curve is computed (a square
//! root per channel in vector registers) rather than looked up. Each value
//! goes through the same floating-point operations in the same order as the per-pixel
//! formulation (kept as the tests' reference), so images are bit-identical to it.

use rapier3d::math::{Matrix, Pose, Vector};
use wide::bytemuck::cast;
use wide::{f32x8, i32x8};

use crate::util::lanes::floor_i32;

/// Pixels per tile (8 x 8).
pub const LANES: usize = 64;

/// What the shading of a frame shares: the camera's pose and the lights in the camera's terms.
#[derive(Clone, Copy, Debug)]
pub struct Lighting {
    /// The key light's direction in the camera frame.
    pub light_cam: Vector,
    /// The world's up direction in the camera frame.
    pub up_cam: Vector,
    /// Camera-to-world rotation and camera position (for the world-space checker).
    pub cam_rot: Matrix,
    pub cam_origin: Vector,
}

impl Lighting {
    /// The fixed key light (from above, slightly to the side), for a camera at `cam_pose`
    /// (optical frame).
    pub fn new(cam_pose: &Pose) -> Self {
        let light = Vector::new(0.3, 0.2, 0.93).normalize();
        let world_to_cam = cam_pose.inverse().rotation;
        Self {
            light_cam: world_to_cam * light,
            up_cam: world_to_cam * Vector::Z,
            cam_rot: Matrix::from_quat(cam_pose.rotation),
            cam_origin: cam_pose.translation,
        }
    }
}

/// One tile's rays and what they hit, a lane per pixel. Lanes past the tile's pixels (edge tiles)
/// hold whatever was left there; their results are not read.
pub struct TileLanes {
    /// Ray direction (x, y, 1) in the camera frame.
    pub dx: [f32; LANES],
    pub dy: [f32; LANES],
    /// 1 where the ray hit something, 0 where it did not.
    pub hit: [f32; LANES],
    /// Hit distance along the ray (its z-depth, as the direction has z = 1).
    pub t: [f32; LANES],
    /// Surface normal in the camera frame.
    pub n: [[f32; LANES]; 3],
    /// The hit material's albedo, and 1 where it is checkered (0 elsewhere).
    pub albedo: [[f32; LANES]; 3],
    pub checker: [f32; LANES],
}

impl Default for TileLanes {
    fn default() -> Self {
        Self {
            dx: [0.0; LANES],
            dy: [0.0; LANES],
            hit: [0.0; LANES],
            t: [0.0; LANES],
            n: [[0.0; LANES]; 3],
            albedo: [[0.0; LANES]; 3],
            checker: [0.0; LANES],
        }
    }
}

/// A tile's shading: |cos| of incidence (0 for a miss) and the encoded colour, by channel.
pub struct TileShade {
    pub cos: [f32; LANES],
    pub rgb: [[u8; LANES]; 3],
}

impl Default for TileShade {
    fn default() -> Self {
        Self {
            cos: [0.0; LANES],
            rgb: [[0; LANES]; 3],
        }
    }
}

/// Gamma-2 encoding of linear values, quantised as a 1025-entry table would be: each value is
/// clamped to [0, 1] and truncated to a multiple of 1/1024 before the square root.
#[inline(always)]
fn gamma(c: f32x8) -> [u8; 8] {
    // A NaN becomes 0 (as the scalar clamp's NaN did, through the saturating conversion). The
    // conversions need no saturation: their inputs lie in [0, 1024] and [0.5, 255.5].
    let i = (c.max(f32x8::ZERO).min(f32x8::ONE) * f32x8::splat(1024.0)).fast_trunc_int();
    // i / 1024 is exact, so the multiplication is the scalar division.
    let v = (f32x8::from_i32x8(i) * f32x8::splat(1.0 / 1024.0)).sqrt() * f32x8::splat(255.0)
        + f32x8::splat(0.5);
    v.fast_trunc_int().to_array().map(|x| x as u8)
}

#[inline(always)]
fn load(a: &[f32; LANES], j: usize) -> f32x8 {
    f32x8::new(std::array::from_fn(|i| a[j * 8 + i]))
}

/// Shades a tile, eight lanes at a time, branch-free (both sides computed, one selected): the
/// incidence and the shade factor of a hit or the background level of a miss, then, with
/// `colour`, the three channels.
pub fn shade_tile(l: &Lighting, px: &TileLanes, out: &mut TileShade, colour: bool) {
    let s = f32x8::splat;
    let (lc, up, r, o) = (l.light_cam, l.up_cam, l.cam_rot, l.cam_origin);
    const SKY: [(f32, f32); 3] = [(0.35, 0.2), (0.37, 0.2), (0.4, 0.25)];
    for j in 0..LANES / 8 {
        let (dx, dy, t) = (load(&px.dx, j), load(&px.dy, j), load(&px.t, j));
        let (nx, ny, nz) = (load(&px.n[0], j), load(&px.n[1], j), load(&px.n[2], j));
        // |d|^-1 and n.d exactly as `Vec3::length_squared`, `sqrt().recip()` and `dot` give them.
        let inv_len = f32x8::ONE / ((dx * dx + dy * dy) + f32x8::ONE).sqrt();
        let n_dot_d = (nx * dx + ny * dy) + nz;
        let cos = (n_dot_d * inv_len).abs();
        let hit = load(&px.hit, j).simd_gt(f32x8::ZERO);
        out.cos[j * 8..][..8].copy_from_slice(hit.select(cos, f32x8::ZERO).as_array());
        if !colour {
            // Depth-only frames need the cosine alone (the noise model's grazing-angle term).
            continue;
        }
        // The normal turned to face the camera, against the key light: -(n.l) when it faced away.
        let n_dot_l = (nx * s(lc.x) + ny * s(lc.y)) + nz * s(lc.z);
        let key = n_dot_d
            .simd_gt(f32x8::ZERO)
            .select(-n_dot_l, n_dot_l)
            .max(f32x8::ZERO);
        // The world point, camera origin + rotation * (d t), for the checker.
        let (vx, vy) = (dx * t, dy * t);
        let wx = s(o.x) + ((s(r.x_axis.x) * vx + s(r.y_axis.x) * vy) + s(r.z_axis.x) * t);
        let wy = s(o.y) + ((s(r.x_axis.y) * vx + s(r.y_axis.y) * vy) + s(r.z_axis.y) * t);
        let parity = (floor_i32(wx * s(4.0)) + floor_i32(wy * s(4.0))) & i32x8::ONE;
        let odd: f32x8 = cast(parity.simd_eq(i32x8::ONE));
        let darker = odd & load(&px.checker, j).simd_gt(f32x8::ZERO);
        let k_checker = darker.select(s(0.82), f32x8::ONE);
        let shade = k_checker * ((s(0.25) + s(0.45) * cos) + s(0.3) * key);
        // A miss: the normalised direction against the world's up.
        let d_up = ((dx * inv_len) * s(up.x) + (dy * inv_len) * s(up.y)) + inv_len * s(up.z);
        let sky = (d_up * s(0.5) + s(0.5)).max(f32x8::ZERO).min(f32x8::ONE);
        for (c, &(base, gain)) in SKY.iter().enumerate() {
            let lit = load(&px.albedo[c], j) * shade;
            let v = hit.select(lit, s(base) + s(gain) * sky);
            out.rgb[c][j * 8..][..8].copy_from_slice(&gamma(v));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;
    use rapier3d::math::Rotation;

    /// The per-pixel formulation the lanes reproduce bit for bit: (|cos|, colour) of one ray with
    /// direction `d` (z = 1) that hit at `t` with camera-frame normal `n` (`None`: a miss).
    fn reference(
        l: &Lighting,
        d: Vector,
        hit: Option<(f32, Vector, [f32; 3], bool)>,
    ) -> (f32, [u8; 3]) {
        let table = |c: f32| {
            let i = (c.clamp(0.0, 1.0) * 1024.0) as i32 as usize;
            ((i as f32 / 1024.0).sqrt() * 255.0 + 0.5) as u8
        };
        let Some((t, n, color, checker)) = hit else {
            let up = (d.normalize().dot(l.up_cam) * 0.5 + 0.5).clamp(0.0, 1.0);
            return (
                0.0,
                [
                    table(0.35 + 0.2 * up),
                    table(0.37 + 0.2 * up),
                    table(0.4 + 0.25 * up),
                ],
            );
        };
        let cos = (n.dot(d) * (d.length_squared()).sqrt().recip()).abs();
        let mut k = 1.0;
        if checker {
            let p = l.cam_origin + l.cam_rot * (d * t);
            let (a, b) = ((p.x * 4.0).floor() as i64, (p.y * 4.0).floor() as i64);
            k = if (a + b) & 1 == 0 { 1.0 } else { 0.82 };
        }
        let nf = if n.dot(d) > 0.0 { -n } else { n };
        let key = nf.dot(l.light_cam).max(0.0);
        let s = k * (0.25 + 0.45 * cos + 0.3 * key);
        (
            cos,
            [
                table(color[0] * s),
                table(color[1] * s),
                table(color[2] * s),
            ],
        )
    }

    /// Every lane matches the per-pixel formulation bit for bit: hits and misses, checkered and
    /// plain, normals facing towards and away from the camera, colours that saturate, checker
    /// cells on both sides of the world origin.
    #[test]
    fn lanes_shade_as_the_per_pixel_formulation_bit_for_bit() {
        let mut rng = Rng::new(11);
        let mut u = |lo: f32, hi: f32| lo + (hi - lo) * rng.uniform() as f32;
        let mut checked = [0usize; 4];
        for tile in 0..200 {
            let axis = Vector::new(u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0) + 0.01).normalize();
            let light = Lighting::new(&Pose::from_parts(
                Vector::new(u(-3.0, 3.0), u(-3.0, 3.0), u(0.0, 2.0)),
                Rotation::from_axis_angle(axis, u(-3.1, 3.1)),
            ));
            let mut lanes = TileLanes::default();
            let mut hits = Vec::new();
            for k in 0..LANES {
                lanes.dx[k] = u(-0.8, 0.8);
                lanes.dy[k] = u(-0.6, 0.6);
                let hit = tile % 7 != 0 && u(0.0, 1.0) < 0.8;
                let n = Vector::new(u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0)).normalize();
                let color = [u(0.0, 1.6), u(0.0, 1.0), u(0.0, 0.3)];
                let checker = u(0.0, 1.0) < 0.5;
                let t = u(0.05, 6.0);
                lanes.hit[k] = if hit { 1.0 } else { 0.0 };
                lanes.t[k] = if hit { t } else { 0.0 };
                for c in 0..3 {
                    lanes.n[c][k] = if hit { n[c] } else { 0.0 };
                    lanes.albedo[c][k] = if hit { color[c] } else { 0.0 };
                }
                lanes.checker[k] = if hit && checker { 1.0 } else { 0.0 };
                hits.push(hit.then_some((t, n, color, checker)));
            }
            let mut out = TileShade::default();
            shade_tile(&light, &lanes, &mut out, true);
            for (k, h) in hits.iter().enumerate() {
                let d = Vector::new(lanes.dx[k], lanes.dy[k], 1.0);
                let (cos, rgb) = reference(&light, d, *h);
                let got = [out.rgb[0][k], out.rgb[1][k], out.rgb[2][k]];
                assert_eq!(
                    (out.cos[k].to_bits(), got),
                    (cos.to_bits(), rgb),
                    "tile {tile} lane {k}: {h:?}"
                );
                checked[match h {
                    None => 0,
                    Some((_, _, _, false)) => 1,
                    Some((_, n, _, true)) if n.dot(d) > 0.0 => 2,
                    Some(_) => 3,
                }] += 1;
            }
        }
        assert!(
            checked.iter().all(|&c| c > 1000),
            "every case is covered: {checked:?}"
        );
    }

    /// The encoding spans the whole byte range and clamps out-of-range and NaN values.
    #[test]
    fn gamma_clamps_and_spans_the_byte_range() {
        let c = f32x8::new([0.0, -3.0, f32::NAN, 1.0, 7.0, 0.25, 1e-7, 0.5]);
        assert_eq!(gamma(c), [0, 0, 0, 255, 255, 128, 0, 180]);
    }
}
