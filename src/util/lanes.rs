//! Helpers for code written in `wide::f32x8` lanes (the renderer's shading, the egocentric cloud).

use wide::bytemuck::cast;
use wide::{f32x8, i32x8};

/// Below this magnitude, [`floor_i32`] is exact; beyond it the lanes clamp.
pub const FLOOR_RANGE: f32 = (1u32 << 30) as f32;

/// floor(x) as 32-bit integers for |x| < [`FLOOR_RANGE`] (clamped beyond). Lane-wise what
/// `x.floor() as i32` gives, without the saturating conversion that keeps code scalar.
#[inline(always)]
pub fn floor_i32(x: f32x8) -> i32x8 {
    let x = x
        .max(f32x8::splat(-FLOOR_RANGE))
        .min(f32x8::splat(FLOOR_RANGE));
    let t = x.fast_trunc_int();
    // Truncation rounded a negative non-integer up: step down (a true mask is -1 as an integer).
    let above: i32x8 = cast(f32x8::from_i32x8(t).simd_gt(x));
    t + above
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_matches_the_scalar_floor_and_clamps_beyond_its_range() {
        let xs = [
            0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999, -2.999, -3.0, 123456.7, -123456.7, 1e-30,
            -1e-30, 1e9, -1e9, 7.0e8,
        ];
        for chunk in xs.chunks(8) {
            let got = floor_i32(f32x8::new(std::array::from_fn(|i| chunk[i]))).to_array();
            for (x, g) in chunk.iter().zip(got) {
                let want = x.clamp(-FLOOR_RANGE, FLOOR_RANGE).floor() as i32;
                assert_eq!(g, want, "floor({x})");
            }
        }
        assert_eq!(floor_i32(f32x8::splat(-0.25)).to_array()[0], -1);
    }
}
