//! Linear interpolation weights on a grid whose cell centres sit at integer coordinates.
//! The voxelizer scatters with them (reversed trilinear interpolation), the decoder gathers with
//! them (trilinear point embeddings, bilinear thing prototypes): one definition for both.

/// The two grid indices around continuous coordinate `u` on an axis of `n` cells, with their
/// weights `(1 − f, f)`. Indices outside `0..n` get weight 0 (index clamped, so always valid).
#[inline]
pub fn axis_weights(u: f32, n: usize) -> [(usize, f32); 2] {
    let i0 = floor(u as f64);
    let f = u - i0 as f32;
    let cell = |i: i64, w: f32| {
        if i >= 0 && (i as usize) < n {
            (i as usize, w)
        } else {
            (0, 0.0)
        }
    };
    [cell(i0, 1.0 - f), cell(i0 + 1, f)]
}

/// ⌊u⌋ without a libm call (baseline x86-64 has no rounding instruction): truncate, then step
/// down for negative non-integers. The same value as `u.floor() as i64`: saturating far outside
/// the i64 range, 0 for NaN. (An f32 converts to f64 exactly.)
#[inline]
pub fn floor(u: f64) -> i64 {
    let t = u as i64;
    t.saturating_sub(i64::from((t as f64) > u))
}

/// Like [`axis_weights`] after clamping `u` to the centres `[0, n − 1]`: the weights always sum
/// to 1 (edge values are extended), which is what sampling a feature map needs.
#[inline]
pub fn axis_weights_clamped(u: f32, n: usize) -> [(usize, f32); 2] {
    let u = u.clamp(0.0, (n - 1) as f32);
    // u ≥ 0, so truncation is the floor (through i32: one instruction, and u ≤ n − 1 fits).
    // At u = n − 1 the second weight is 0, and its index stays in range, so no corner needs a
    // branch.
    let i0 = u as i32 as usize;
    let f = u - i0 as f32;
    [(i0, 1.0 - f), ((i0 + 1).min(n - 1), f)]
}

/// Continuous grid coordinate of a metric value `x` on an axis starting at `origin` with cells of
/// `cell` metres: cell centres are at integer coordinates. It multiplies by `1 / cell`, which a
/// loop over points computes once (for a power-of-two cell, exactly the quotient).
#[inline]
pub fn grid_coord(x: f32, origin: f32, cell: f32) -> f32 {
    (x - origin) * (1.0 / cell) - 0.5
}

/// [`grid_coord`] in 8 lanes (the same operations, so the same floats), for the AVX2 paths.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn grid_coord8(
    x: std::arch::x86_64::__m256,
    origin: f32,
    cell: f32,
) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let d = _mm256_sub_ps(x, _mm256_set1_ps(origin));
    _mm256_sub_ps(
        _mm256_mul_ps(d, _mm256_set1_ps(1.0 / cell)),
        _mm256_set1_ps(0.5),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_split_between_neighbours() {
        let [(i0, w0), (i1, w1)] = axis_weights(2.25, 10);
        assert_eq!((i0, i1), (2, 3));
        assert!((w0 - 0.75).abs() < 1e-6 && (w1 - 0.25).abs() < 1e-6);
        // Left of the first centre, only the first cell receives weight.
        let [(_, w0), (i1, w1)] = axis_weights(-0.25, 10);
        assert_eq!((w0, i1), (0.0, 0));
        assert!((w1 - 0.75).abs() < 1e-6);
        let [(i0, w0), (_, w1)] = axis_weights_clamped(12.0, 10);
        assert_eq!((i0, w0, w1), (9, 1.0, 0.0));
        assert!((grid_coord(0.375, 0.0, 0.25) - 1.0).abs() < 1e-6);
        for u in [
            -2.5f32,
            -2.0,
            -0.25,
            -0.0,
            0.0,
            0.75,
            3.0,
            1e7,
            -1e7,
            1e30,
            -1e30,
            f32::NAN,
        ] {
            assert_eq!(floor(u as f64), u.floor() as i64, "{u}");
        }
        for u in [
            -2.5e300,
            -9.3e18,
            -0.5,
            0.5,
            9.3e18,
            2.5e300,
            f64::NEG_INFINITY,
        ] {
            assert_eq!(floor(u), u.floor() as i64, "{u}");
        }
    }
}
