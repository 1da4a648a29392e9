//! The L515 depth noise model: seeded, per-pixel deterministic (a counter-based hash of seed, frame
//! and pixel), so a frame renders identically however the work is split across threads.
//!
//! Defaults and their sources (`../shared/reference/gr1-robot-and-sensors.md` section 4):
//! - Range noise: sigma = 2.5 mm at 1 m on a 95 percent reflective target (datasheet), growing as
//!   (z / 1 m)^0.83, which also meets the quoted 15.5 mm at 9 m; scaled by sqrt(0.95 / reflectivity)
//!   since a weaker return is noisier.
//! - Dropout: the return strength is modelled as reflectivity * cos(incidence) / z^2. Returns near or
//!   below `dropout_signal` vanish (a smooth step of width `dropout_width`). The threshold makes a
//!   15 percent target vanish near 4 m and a black (5 percent) one at about 1 m, as reported for the
//!   L515, and takes out grazing surfaces.
//! - Flying pixels: where neighbouring true depths jump by more than `edge_jump` (+ 2 percent of
//!   depth), a pixel takes a mixed depth between the two surfaces with probability `flying_prob`.
//! - Quantisation to the L515's fixed 0.25 mm depth unit; returns outside [min_distance, max_distance]
//!   read 0 (iDP3 lowered min_distance to 0.05 m).

use crate::util::InvalidConfig;
use serde::{Deserialize, Serialize};

use wide::{f32x8, i32x8};

use super::render::{RenderOutput, NO_HIT};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseConfig {
    /// Depth standard deviation at 1 m on a 95 percent target (m).
    pub sigma_1m: f32,
    /// Growth exponent of sigma with range.
    pub sigma_exponent: f32,
    /// Scale sigma by sqrt(0.95 / reflectivity).
    pub reflectivity_scaling: bool,
    /// Return strength (reflectivity * cos / z^2) at which half the returns drop out.
    pub dropout_signal: f32,
    pub dropout_width: f32,
    /// Depth jump between neighbours that counts as a discontinuity (m).
    pub edge_jump: f32,
    /// Probability that a pixel at a discontinuity becomes a mixed-depth flying pixel.
    pub flying_prob: f32,
    /// Depth unit (m); 0 disables quantisation.
    pub depth_unit: f32,
    /// Closest valid return (m).
    pub min_distance: f32,
    /// Farthest valid return (m).
    pub max_distance: f32,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            sigma_1m: 0.0025,
            sigma_exponent: 0.83,
            reflectivity_scaling: true,
            dropout_signal: 0.04,
            dropout_width: 0.01,
            edge_jump: 0.03,
            flying_prob: 0.3,
            depth_unit: 0.00025,
            min_distance: 0.25,
            max_distance: 9.0,
        }
    }
}

impl NoiseConfig {
    /// No noise, no dropout, no flying pixels, no quantisation: exact depth within the range limits.
    pub fn zero() -> Self {
        Self {
            sigma_1m: 0.0,
            reflectivity_scaling: false,
            dropout_signal: 0.0,
            dropout_width: 0.0,
            flying_prob: 0.0,
            depth_unit: 0.0,
            ..Self::default()
        }
    }

    /// The configuration iDP3 ran its L515 with (min_distance lowered to 0.05 m).
    pub fn idp3() -> Self {
        Self {
            min_distance: 0.05,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        let nonneg = [
            ("sigma_1m", self.sigma_1m),
            ("sigma_exponent", self.sigma_exponent),
            ("dropout_signal", self.dropout_signal),
            ("dropout_width", self.dropout_width),
            ("edge_jump", self.edge_jump),
            ("depth_unit", self.depth_unit),
            ("min_distance", self.min_distance),
        ];
        for (n, v) in nonneg {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(InvalidConfig::new(n, v, "must be zero or positive").within("noise"));
            }
        }
        if !(0.0..=1.0).contains(&self.flying_prob) {
            return Err(
                InvalidConfig::new("flying_prob", self.flying_prob, "must lie in [0, 1]")
                    .within("noise"),
            );
        }
        if !(self.max_distance > self.min_distance) {
            return Err(InvalidConfig::new(
                "max_distance",
                self.max_distance,
                format!("must exceed `min_distance` = {}", self.min_distance),
            )
            .within("noise"));
        }
        Ok(())
    }

    /// Standard deviation of a return at depth z from a surface of the given reflectivity.
    pub fn sigma(&self, z: f32, reflectivity: f32) -> f32 {
        let s = self.sigma_1m * z.max(0.0).powf(self.sigma_exponent);
        if self.reflectivity_scaling {
            s * (0.95 / reflectivity.max(0.01)).sqrt()
        } else {
            s
        }
    }

    /// Probability that a return drops out.
    pub fn dropout_probability(&self, z: f32, cos: f32, reflectivity: f32) -> f32 {
        if self.dropout_signal <= 0.0 {
            return 0.0;
        }
        let s = reflectivity * cos / (z * z).max(1e-6);
        if self.dropout_width <= 0.0 {
            return if s < self.dropout_signal { 1.0 } else { 0.0 };
        }
        let x = (s - self.dropout_signal) / self.dropout_width;
        if x > 30.0 {
            // exp(-30) ~ 1e-13: a strong return never drops out (and skips the exponential).
            return 0.0;
        }
        1.0 / (1.0 + x.exp())
    }
}

/// sigma(z) / sigma_1m tabulated on [0, max_distance] (linear interpolation; 0.01 percent accurate),
/// since a power per pixel is most of the model's cost.
struct RangeTable {
    /// Entries per metre.
    inv_step: f32,
    values: Vec<f32>,
}

impl RangeTable {
    fn new(cfg: &NoiseConfig) -> Self {
        let n = 2048;
        let step = cfg.max_distance.max(1e-3) * 1.6 / n as f32;
        let values = (0..=n + 1)
            .map(|i| (i as f32 * step).powf(cfg.sigma_exponent))
            .collect();
        Self {
            inv_step: 1.0 / step,
            values,
        }
    }

    #[inline]
    fn pow(&self, z: f32) -> f32 {
        let x = (z * self.inv_step).max(0.0);
        // Through i32 (saturating, like the min after it): cheaper than converting to usize.
        let i = (x as i32 as usize).min(self.values.len() - 2);
        let f = x - i as f32;
        self.values[i] + (self.values[i + 1] - self.values[i]) * f
    }
}

/// The per-frame, per-stream part of the counter-based hash.
#[inline]
fn stream_base(seed: u64, frame: u64, stream: u64) -> u64 {
    seed ^ frame.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ stream.wrapping_mul(0x1656_67B1_9E37_79F9)
}

/// Counter-based random numbers (a SplitMix64 finaliser): independent of thread scheduling.
#[inline]
fn hash_pixel(base: u64, pixel: u64) -> u64 {
    let mut z = base ^ pixel.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The two 24-bit halves of a hash that [`units`] turns into uniforms, as i32 (exact, and one
/// conversion instruction where u64 takes several).
#[inline(always)]
fn unit_bits(h: u64) -> (i32, i32) {
    ((h >> 40) as i32, ((h >> 8) & 0xFF_FFFF) as i32)
}

/// The spacing of [`units`]' values: 2^-24.
const UNIT: f32 = 1.0 / (1u64 << 24) as f32;

/// Two independent uniforms in (0, 1) from one hash (its high and low halves).
#[inline]
fn units(h: u64) -> (f32, f32) {
    let (a, b) = unit_bits(h);
    ((a as f32 + 0.5) * UNIT, (b as f32 + 0.5) * UNIT)
}

/// Standard normal by inverse-CDF lookup: 4096 equal-probability cells, each at its exact conditional
/// midpoint quantile, interpolated. Mean 0, variance 1 to 0.1 percent; tails end at about 3.7 sigma.
fn normal_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let n = 4096;
        let mut t: Vec<f32> = (0..=n)
            .map(|i| inverse_normal_cdf((i as f64 + 0.5) / (n as f64 + 1.0)) as f32)
            .collect();
        // Rescale so the table's own variance is exactly 1.
        let var = t.iter().map(|x| (*x as f64) * (*x as f64)).sum::<f64>() / t.len() as f64;
        let k = (1.0 / var.sqrt()) as f32;
        t.iter_mut().for_each(|x| *x *= k);
        t
    })
}

/// Acklam's rational approximation of the inverse standard normal CDF (relative error < 1.2e-9).
#[allow(clippy::excessive_precision)] // the published coefficients, as published
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239e0,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838e0,
        -2.549732539343734e0,
        4.374664141464968e0,
        2.938163982698783e0,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996e0,
        3.754408661907416e0,
    ];
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -inverse_normal_cdf(1.0 - p)
    }
}

#[inline]
fn standard_normal(table: &[f32], u: f32) -> f32 {
    let x = u * (table.len() - 1) as f32;
    let i = (x as i32 as usize).min(table.len() - 2);
    let f = x - i as f32;
    table[i] + (table[i + 1] - table[i]) * f
}

/// `x as u32 as f32` for `x > 0`: through i32 below 2^31 (one instruction each way, where u32
/// takes a branchy sequence without AVX-512), the same integer and the same rounding.
#[inline(always)]
fn round_half_up_positive(x: f32) -> f32 {
    if x < 2_147_483_648.0 {
        x as i32 as f32
    } else {
        x as u32 as f32
    }
}

/// The flying-pixel stage over one frame: a pixel whose depth jumps against a 4-neighbour may take
/// a depth mixed with that neighbour's.
struct Flying<'a> {
    depth: &'a [f32],
    material: &'a [u16],
    w: usize,
    h: usize,
    far: f32,
    edge_jump: f32,
    prob: f32,
    base: u64,
}

impl Flying<'_> {
    /// One pixel, in full (row borders and the lanes where a jump was found).
    #[inline]
    fn pixel(&self, v: usize, u: usize) -> f32 {
        let (w, h) = (self.w, self.h);
        let i = v * w + u;
        let z = self.depth[i];
        if z <= 0.0 || self.material[i] == NO_HIT {
            return 0.0;
        }
        // A missing neighbour (at the image border) reads as the pixel itself: never a jump.
        // No return counts as far. Neighbours in the order right, left, below, above; the first
        // that jumps is the other surface.
        let far_if_none = |zn: f32| if zn <= 0.0 { self.far } else { zn };
        let right = far_if_none(if u + 1 < w { self.depth[i + 1] } else { z });
        let left = far_if_none(if u > 0 { self.depth[i - 1] } else { z });
        let below = far_if_none(if v + 1 < h { self.depth[i + w] } else { z });
        let above = far_if_none(if v > 0 { self.depth[i - w] } else { z });
        let jump = self.edge_jump + 0.02 * z;
        let jumps = |zn: f32| (zn - z).abs() > jump;
        if !(jumps(right) | jumps(left) | jumps(below) | jumps(above)) {
            return z;
        }
        let zn = if jumps(right) {
            right
        } else if jumps(left) {
            left
        } else if jumps(below) {
            below
        } else {
            above
        };
        let (p, a) = units(hash_pixel(self.base, i as u64));
        if p < self.prob {
            z + (zn - z) * a
        } else {
            z
        }
    }

    /// Row `v` into `out`. Eight interior pixels at a time test their jumps as lanes (the same
    /// arithmetic as [`Self::pixel`], so the same results); the few lanes with a jump, and the
    /// row's first and last pixels, go through [`Self::pixel`].
    fn row(&self, v: usize, out: &mut [f32]) {
        let (w, h) = (self.w, self.h);
        if w == 0 {
            return;
        }
        let row = v * w;
        let cur = &self.depth[row..row + w];
        let up = if v > 0 {
            &self.depth[row - w..row]
        } else {
            cur
        };
        let down = if v + 1 < h {
            &self.depth[row + w..row + 2 * w]
        } else {
            cur
        };
        let mats = &self.material[row..row + w];
        let load = |s: &[f32]| f32x8::new(s[..8].try_into().expect("8 lanes"));
        let (zero, far) = (f32x8::ZERO, f32x8::splat(self.far));
        let far_if_none = |zn: f32x8| zn.simd_le(zero).bitselect(far, zn);
        let (edge, slope) = (f32x8::splat(self.edge_jump), f32x8::splat(0.02));
        let mut u = 1;
        // Lanes u..u + 8 read their right neighbours up to u + 8, which must lie in the row.
        while u + 9 <= w {
            let z = load(&cur[u..]);
            let jump = edge + slope * z;
            let jumps = |zn: f32x8| (zn - z).abs().simd_gt(jump);
            let any = jumps(far_if_none(load(&cur[u + 1..])))
                | jumps(far_if_none(load(&cur[u - 1..])))
                | jumps(far_if_none(load(&down[u..])))
                | jumps(far_if_none(load(&up[u..])));
            // Lanes with no return (z <= 0; a NaN depth counts as a return, as in `pixel`).
            let none = z.simd_le(zero).to_bitmask();
            let zs = z.to_array();
            let o = &mut out[u..u + 8];
            for k in 0..8 {
                let skip = (none >> k) & 1 != 0 || mats[u + k] == NO_HIT;
                o[k] = if skip { 0.0 } else { zs[k] };
            }
            let mut flagged = any.to_bitmask() & !none;
            while flagged != 0 {
                let k = flagged.trailing_zeros() as usize;
                flagged &= flagged - 1;
                o[k] = self.pixel(v, u + k);
            }
            u += 8;
        }
        out[0] = self.pixel(v, 0);
        for (k, o) in out.iter_mut().enumerate().take(w).skip(u.max(1)) {
            *o = self.pixel(v, k);
        }
    }
}

/// `(x as i32 as usize).min(last)` per lane for `x >= 0` (saturating beyond i32, as the
/// conversion does), and the index as a float: the table lookups' index and `j as f32`.
#[inline(always)]
fn table_index(x: f32x8, last: usize) -> ([usize; 8], f32x8) {
    let last = last.min(i32::MAX as usize) as i32;
    let t = x.fast_trunc_int();
    // Truncation past i32 gives i32::MIN, where the saturating conversion gives i32::MAX.
    let over = t.simd_lt(i32x8::ZERO) | t.simd_gt(i32x8::splat(last));
    let j = over.select(i32x8::splat(last), t);
    (j.to_array().map(|j| j as usize), f32x8::from_i32x8(j))
}

/// The range stage over one frame (after the flying pixels): dropout, range noise, quantisation
/// and the range limits of each return, from its own counter-based draw.
struct RangeNoise<'a> {
    cfg: &'a NoiseConfig,
    table: &'a RangeTable,
    normals: &'a [f32],
    /// Per material: reflectivity and sigma at 1 m.
    materials: &'a [(f32, f32)],
    unknown: (f32, f32),
    largest_deviate: f32,
    skip_above: f32,
    strong: f32,
    return_base: u64,
    inv_unit: f32,
    material: &'a [u16],
    cos_incidence: &'a [f32],
}

impl RangeNoise<'_> {
    /// The measured depth of pixel `i` whose depth after mixing is `zm` (positive or not a
    /// number); 0 for no return.
    #[inline]
    fn pixel(&self, i: usize, mut zm: f32) -> f32 {
        let cfg = self.cfg;
        let (rho, sigma_scale) = self
            .materials
            .get(self.material[i] as usize)
            .copied()
            .unwrap_or(self.unknown);
        let sigma = sigma_scale * self.table.pow(zm);
        if zm - sigma * self.largest_deviate > self.skip_above {
            return 0.0;
        }
        let (u_drop, u_normal) = units(hash_pixel(self.return_base, i as u64));
        let cos = self.cos_incidence[i];
        if cfg.dropout_signal > 0.0
            && rho * cos <= self.strong * (zm * zm).max(1e-6)
            && u_drop < cfg.dropout_probability(zm, cos, rho)
        {
            return 0.0;
        }
        if sigma > 0.0 {
            zm += sigma * standard_normal(self.normals, u_normal);
        }
        if self.inv_unit > 0.0 && zm > 0.0 {
            // Round half up by truncation (depths are positive; avoids a libm call per pixel).
            zm = round_half_up_positive(zm * self.inv_unit + 0.5) * cfg.depth_unit;
        }
        if zm >= cfg.min_distance && zm <= cfg.max_distance {
            zm
        } else {
            0.0
        }
    }

    /// Pixels `i..i + 8` in place, as [`Self::pixel`] gives them bit for bit: the arithmetic in
    /// vector lanes, in the same operations and order; the table lookups, the hashes and the
    /// rare exponential of a weak return per lane. A pixel without a return (depth 0 or below)
    /// is left as it is; one whose depth is not a number goes through [`Self::pixel`].
    #[inline]
    fn lanes(&self, i: usize, out: &mut [f32; 8]) {
        let cfg = self.cfg;
        let s = f32x8::splat;
        let z = f32x8::new(*out);
        let live = z.simd_gt(f32x8::ZERO);
        let nan = z.is_nan();
        let (live_bits, nan_bits) = (live.to_bitmask(), nan.to_bitmask());
        if live_bits == 0 && nan_bits == 0 {
            return;
        }
        let zs = z.to_array();
        // Per lane: the material's reflectivity and sigma scale, and the range table's entries.
        let (mut rho, mut scale) = ([0.0f32; 8], [0.0f32; 8]);
        let (mut p0, mut p1) = ([0.0f32; 8], [0.0f32; 8]);
        let table = &self.table.values;
        // `RangeTable::pow`'s index and fraction (lanes without a return read entry 0).
        let x = live.select((z * s(self.table.inv_step)).max(f32x8::ZERO), f32x8::ZERO);
        let (j, jf) = table_index(x, table.len() - 2);
        for k in 0..8 {
            (rho[k], scale[k]) = self
                .materials
                .get(self.material[i + k] as usize)
                .copied()
                .unwrap_or(self.unknown);
            (p0[k], p1[k]) = (table[j[k]], table[j[k] + 1]);
        }
        let (p0, p1) = (f32x8::new(p0), f32x8::new(p1));
        let pow = p0 + (p1 - p0) * (x - jf);
        let sigma = f32x8::new(scale) * pow;
        let near = !(z - sigma * s(self.largest_deviate)).simd_gt(s(self.skip_above));
        let mut work = (live & near).to_bitmask();
        // The draws: two 24-bit uniforms per pixel from its hash, as `units` forms them.
        let (mut a, mut b) = ([0i32; 8], [0i32; 8]);
        for k in 0..8 {
            (a[k], b[k]) = unit_bits(hash_pixel(self.return_base, (i + k) as u64));
        }
        let unit = |v: [i32; 8]| (f32x8::from_i32x8(i32x8::new(v)) + s(0.5)) * s(UNIT);
        let (u_drop, u_normal) = (unit(a), unit(b));
        if cfg.dropout_signal > 0.0 {
            let cos = f32x8::new(self.cos_incidence[i..i + 8].try_into().expect("8 lanes"));
            let weak = (f32x8::new(rho) * cos).simd_le(s(self.strong) * (z * z).max(s(1e-6)));
            let mut weak = weak.to_bitmask() & work;
            let (cs, ud) = (cos.to_array(), u_drop.to_array());
            while weak != 0 {
                let k = weak.trailing_zeros() as usize;
                weak &= weak - 1;
                if ud[k] < cfg.dropout_probability(zs[k], cs[k], rho[k]) {
                    work &= !(1 << k);
                }
            }
        }
        // `standard_normal`'s lookup per lane, its interpolation in lanes.
        let x = u_normal * s((self.normals.len() - 1) as f32);
        let (j, jf) = table_index(x, self.normals.len() - 2);
        let (mut q0, mut q1) = ([0.0f32; 8], [0.0f32; 8]);
        for k in 0..8 {
            (q0[k], q1[k]) = (self.normals[j[k]], self.normals[j[k] + 1]);
        }
        let (q0, q1) = (f32x8::new(q0), f32x8::new(q1));
        let deviate = q0 + (q1 - q0) * (x - jf);
        let mut zm = sigma.simd_gt(f32x8::ZERO).select(z + sigma * deviate, z);
        let mut wide_lanes = 0;
        if self.inv_unit > 0.0 {
            let v = zm * s(self.inv_unit) + s(0.5);
            // Below 2^31 the truncation through i32 is `round_half_up_positive`'s; beyond, per lane.
            wide_lanes = v.simd_ge(s(2_147_483_648.0)).to_bitmask();
            let rounded = f32x8::from_i32x8(v.fast_trunc_int()) * s(cfg.depth_unit);
            zm = zm.simd_gt(f32x8::ZERO).select(rounded, zm);
        }
        let inside = zm.simd_ge(s(cfg.min_distance)) & zm.simd_le(s(cfg.max_distance));
        let result = (inside & zm).to_array();
        for k in 0..8 {
            if (nan_bits >> k) & 1 != 0 || (wide_lanes >> k) & 1 != 0 && (work >> k) & 1 != 0 {
                out[k] = self.pixel(i + k, zs[k]);
            } else if (live_bits >> k) & 1 != 0 {
                out[k] = if (work >> k) & 1 != 0 { result[k] } else { 0.0 };
            }
        }
    }
}

/// Applies the noise model to exact depth. Returns measured depth (m), 0 where there is no return.
/// `reflectivity` gives each material's reflectivity.
pub fn apply_noise(
    frame: &RenderOutput,
    reflectivity: &[f32],
    cfg: &NoiseConfig,
    seed: u64,
    frame_index: u64,
) -> Vec<f32> {
    apply_noise_within(frame, reflectivity, cfg, seed, frame_index, f32::INFINITY)
}

/// As [`apply_noise`], but a return that cannot read below `limit` (m) whatever its noise draw
/// reads 0 (no return), without drawing its dropout and range noise. For consumers that discard
/// depths at or beyond `limit` anyway (the egocentric cloud's 1 m crop): what they keep is
/// identical, pixel for pixel, since every pixel's noise is its own counter-based draw. The bound
/// is the pixel's depth after mixing, less the largest normal deviate of the table times its
/// sigma, half a depth unit of rounding and 0.1 mm for float rounding.
pub fn apply_noise_within(
    frame: &RenderOutput,
    reflectivity: &[f32],
    cfg: &NoiseConfig,
    seed: u64,
    frame_index: u64,
    limit: f32,
) -> Vec<f32> {
    let (w, h) = (
        frame.intrinsics.width as usize,
        frame.intrinsics.height as usize,
    );
    let mut out = vec![0.0f32; w * h];
    let table = RangeTable::new(cfg);
    let normals = normal_table();
    // Per material: reflectivity and sigma at 1 m; labels without a reflectivity read as 0.5
    // with the unscaled sigma.
    let materials: Vec<(f32, f32)> = reflectivity
        .iter()
        .map(|&rho| {
            let scale = if cfg.reflectivity_scaling {
                cfg.sigma_1m * (0.95 / rho.max(0.01)).sqrt()
            } else {
                cfg.sigma_1m
            };
            (rho, scale)
        })
        .collect();
    let unknown = (0.5, cfg.sigma_1m);
    let largest_deviate = normals.iter().fold(0.0f32, |a, x| a.max(x.abs()));
    let skip_above = limit + 0.5 * cfg.depth_unit + 1e-4;
    // Returns stronger than this signal drop out with probability below exp(-30) (what
    // `dropout_probability` rounds to 0): tested by multiplication, without its division and
    // exponential, since most returns are strong.
    let strong = if cfg.dropout_width > 0.0 {
        cfg.dropout_signal + 30.0 * cfg.dropout_width
    } else {
        cfg.dropout_signal
    };
    let depth = &frame.depth;
    let far = cfg.max_distance;
    let (flying_base, return_base) = (
        stream_base(seed, frame_index, 1),
        stream_base(seed, frame_index, 2),
    );
    let inv_unit = if cfg.depth_unit > 0.0 {
        1.0 / cfg.depth_unit
    } else {
        0.0
    };
    if cfg.flying_prob > 0.0 {
        let flying = Flying {
            depth,
            material: &frame.material,
            w,
            h,
            far,
            edge_jump: cfg.edge_jump,
            prob: cfg.flying_prob,
            base: flying_base,
        };
        for v in 0..h {
            flying.row(v, &mut out[v * w..(v + 1) * w]);
        }
    } else {
        for ((o, &z), &m) in out.iter_mut().zip(depth).zip(&frame.material) {
            if !(z <= 0.0 || m == NO_HIT) {
                *o = z;
            }
        }
    }
    // The range noise in a pass of its own, eight pixels at a time (the tail and any lane whose
    // depth is not a number one at a time).
    let range = RangeNoise {
        cfg,
        table: &table,
        normals,
        materials: &materials,
        unknown,
        largest_deviate,
        skip_above,
        strong,
        return_base,
        inv_unit,
        material: &frame.material,
        cos_incidence: &frame.cos_incidence,
    };
    let full = out.len() / 8 * 8;
    for i in (0..full).step_by(8) {
        range.lanes(i, (&mut out[i..i + 8]).try_into().expect("8 lanes"));
    }
    for (i, o) in out.iter_mut().enumerate().skip(full) {
        if !(*o <= 0.0) {
            *o = range.pixel(i, *o);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::camera::Intrinsics;
    use crate::util::rng::Rng;

    /// The noise model as it was before its flying-pixel and range stages worked eight pixels at
    /// a time: the vectorised one must give the same depths bit for bit.
    fn apply_noise_within_reference(
        frame: &RenderOutput,
        reflectivity: &[f32],
        cfg: &NoiseConfig,
        seed: u64,
        frame_index: u64,
        limit: f32,
    ) -> Vec<f32> {
        let (w, h) = (
            frame.intrinsics.width as usize,
            frame.intrinsics.height as usize,
        );
        let mut out = vec![0.0f32; w * h];
        let table = RangeTable::new(cfg);
        let normals = normal_table();
        // Per material: reflectivity and sigma at 1 m; labels without a reflectivity read as 0.5
        // with the unscaled sigma.
        let materials: Vec<(f32, f32)> = reflectivity
            .iter()
            .map(|&rho| {
                let scale = if cfg.reflectivity_scaling {
                    cfg.sigma_1m * (0.95 / rho.max(0.01)).sqrt()
                } else {
                    cfg.sigma_1m
                };
                (rho, scale)
            })
            .collect();
        let unknown = (0.5, cfg.sigma_1m);
        let largest_deviate = normals.iter().fold(0.0f32, |a, x| a.max(x.abs()));
        let skip_above = limit + 0.5 * cfg.depth_unit + 1e-4;
        // Returns stronger than this signal drop out with probability below exp(-30) (what
        // `dropout_probability` rounds to 0): tested by multiplication, without its division and
        // exponential, since most returns are strong.
        let strong = if cfg.dropout_width > 0.0 {
            cfg.dropout_signal + 30.0 * cfg.dropout_width
        } else {
            cfg.dropout_signal
        };
        let depth = &frame.depth;
        let far = cfg.max_distance;
        let (flying_base, return_base) = (
            stream_base(seed, frame_index, 1),
            stream_base(seed, frame_index, 2),
        );
        let inv_unit = if cfg.depth_unit > 0.0 {
            1.0 / cfg.depth_unit
        } else {
            0.0
        };
        for v in 0..h {
            let row = v * w;
            let cur = &depth[row..row + w];
            // A missing neighbour (at the image border) reads as the pixel itself: never a jump.
            let up = if v > 0 { &depth[row - w..row] } else { cur };
            let down = if v + 1 < h {
                &depth[row + w..row + 2 * w]
            } else {
                cur
            };
            let mats = &frame.material[row..row + w];
            for u in 0..w {
                let i = row + u;
                let z = cur[u];
                let m = mats[u];
                if z <= 0.0 || m == NO_HIT {
                    continue;
                }
                let mut zm = z;
                if cfg.flying_prob > 0.0 {
                    // A discontinuity with a 4-neighbour (no return counts as far): maybe a mixed
                    // return. Neighbours in the order right, left, below, above; the first that
                    // jumps is the other surface.
                    let jump = cfg.edge_jump + 0.02 * z;
                    let far_if_none = |zn: f32| if zn <= 0.0 { far } else { zn };
                    let right = far_if_none(if u + 1 < w { cur[u + 1] } else { z });
                    let left = far_if_none(if u > 0 { cur[u - 1] } else { z });
                    let below = far_if_none(down[u]);
                    let above = far_if_none(up[u]);
                    let jumps = |zn: f32| (zn - z).abs() > jump;
                    if jumps(right) | jumps(left) | jumps(below) | jumps(above) {
                        let zn = if jumps(right) {
                            right
                        } else if jumps(left) {
                            left
                        } else if jumps(below) {
                            below
                        } else {
                            above
                        };
                        let (p, a) = units(hash_pixel(flying_base, i as u64));
                        if p < cfg.flying_prob {
                            zm = z + (zn - z) * a;
                        }
                    }
                }
                out[i] = zm;
            }
        }
        // The range noise in a pass of its own: a shorter loop body lets the processor overlap more
        // pixels' table lookups and hashes (measured: the two passes take a tenth less time than one).
        for (i, o) in out.iter_mut().enumerate() {
            let mut zm = *o;
            if zm <= 0.0 {
                continue;
            }
            *o = 0.0;
            let (rho, sigma_scale) = materials
                .get(frame.material[i] as usize)
                .copied()
                .unwrap_or(unknown);
            let sigma = sigma_scale * table.pow(zm);
            if zm - sigma * largest_deviate > skip_above {
                continue;
            }
            let (u_drop, u_normal) = units(hash_pixel(return_base, i as u64));
            let cos = frame.cos_incidence[i];
            if cfg.dropout_signal > 0.0
                && rho * cos <= strong * (zm * zm).max(1e-6)
                && u_drop < cfg.dropout_probability(zm, cos, rho)
            {
                continue;
            }
            if sigma > 0.0 {
                zm += sigma * standard_normal(normals, u_normal);
            }
            if inv_unit > 0.0 && zm > 0.0 {
                // Round half up by truncation (depths are positive; avoids a libm call per pixel).
                zm = ((zm * inv_unit + 0.5) as u32) as f32 * cfg.depth_unit;
            }
            if zm >= cfg.min_distance && zm <= cfg.max_distance {
                *o = zm;
            }
        }
        out
    }

    /// A frame of `w` x `h` with depth steps (discontinuities), holes, misses, an unknown
    /// material and, optionally, NaN depths.
    fn frame(w: u32, h: u32, seed: u64, nan: bool) -> RenderOutput {
        let mut rng = Rng::new(seed);
        let n = (w * h) as usize;
        let (mut depth, mut cos, mut material) = (vec![0.0; n], vec![0.0; n], vec![NO_HIT; n]);
        let mut level = 0.6f32;
        for i in 0..n {
            let r = rng.uniform();
            if r < 0.08 {
                level = 0.2 + 3.0 * rng.uniform() as f32;
            }
            let hole = rng.uniform() < 0.05;
            if !hole {
                depth[i] = level + 0.004 * rng.uniform() as f32;
                cos[i] = rng.uniform() as f32;
                material[i] = (rng.next_u64() % 4) as u16;
            }
            if rng.uniform() < 0.01 {
                // A return without a material, and a material without a return.
                material[i] = if hole { 1 } else { NO_HIT };
            }
            if nan && rng.uniform() < 0.01 {
                depth[i] = f32::NAN;
            }
        }
        RenderOutput {
            intrinsics: Intrinsics::from_fov(w, h, 70.0, 55.0),
            depth,
            cos_incidence: cos,
            material,
            color: Vec::new(),
        }
    }

    #[test]
    fn vectorised_noise_matches_the_scalar_model_bit_for_bit() {
        let always = NoiseConfig {
            flying_prob: 1.0,
            ..NoiseConfig::default()
        };
        let configs = [
            NoiseConfig::default(),
            NoiseConfig::idp3(),
            NoiseConfig::zero(),
            always,
        ];
        // Widths below, at and around the eight-lane blocks; one row, one column, no columns.
        let sizes = [
            (320, 240),
            (17, 9),
            (9, 4),
            (8, 3),
            (1, 5),
            (5, 1),
            (23, 1),
            (0, 3),
        ];
        let mut flying = 0;
        for (ci, cfg) in configs.iter().enumerate() {
            for &(w, h) in &sizes {
                for (k, nan) in [(0u64, false), (1, true)] {
                    let f = frame(w, h, 11 * ci as u64 + k + w as u64, nan);
                    // Three materials known, the fourth reads as unknown.
                    let rho = [0.9, 0.2, 0.05];
                    for limit in [f32::INFINITY, 1.0] {
                        let got = apply_noise_within(&f, &rho, cfg, 5, 3, limit);
                        let want = apply_noise_within_reference(&f, &rho, cfg, 5, 3, limit);
                        let same = got
                            .iter()
                            .zip(&want)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "config {ci}, {w} x {h}, nan {nan}, limit {limit}");
                        if cfg.flying_prob == 1.0 {
                            // Depths strictly between two surfaces' levels: mixed returns.
                            flying += got
                                .iter()
                                .zip(&f.depth)
                                .filter(|(g, z)| **g > 0.0 && (**g - **z).abs() > 0.05)
                                .count();
                        }
                    }
                }
            }
        }
        assert!(
            flying > 1000,
            "the frames must exercise the flying pixels: {flying}"
        );
    }
}
