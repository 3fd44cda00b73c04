//! Winograd F(4×4, 3×3) (Lavin & Gray 2016) for the 3×3, stride-1, padding-1 layers: each 4 × 4
//! block of outputs ("tile") is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` over the 6 × 6 input patch `d`
//! under it, 36 products per input channel instead of the 144 of a direct convolution (and
//! the 64 of [`super::winograd`]'s F(2×2, 3×3) on the same outputs), with
//!
//! ```text
//! Bᵀ = [[4, 0, −5, 0, 1, 0], [0, −4, −4, 1, 1, 0], [0, 4, −4, −1, 1, 0],
//!       [0, −2, −1, 2, 1, 0], [0, 2, −1, −2, 1, 0], [0, 4, 0, −5, 0, 1]],
//! G  = [[¼, 0, 0], [−⅙, −⅙, −⅙], [−⅙, ⅙, −⅙], [1/24, 1/12, ⅙], [1/24, −1/12, ⅙], [0, 0, 1]],
//! Aᵀ = [[1, 1, 1, 1, 1, 0], [0, 1, −1, 2, −2, 0], [0, 1, 1, 4, 4, 0], [0, 1, −1, 8, −8, 1]].
//! ```
//!
//! A tile's input is four padded columns wide, as the stride-2 tile of [`super::strided`] is,
//! so it runs on that module's tiling: the same tasks, passes, column phases modulo 4 (the six
//! columns of tile `tx` are `P0[tx], P1[tx], P2[tx], P3[tx], P0[tx + 1], P1[tx + 1]`) and
//! register tiles for the 36 matrix products; only the transforms are its own.
//!
//! AVX2 + FMA only; elsewhere the direct kernel runs these layers.

use super::strided::Scheme;
// Off x86_64 `covers` is false, and the scheme holds the stride-2 kernel's stubs.
#[cfg(not(target_arch = "x86_64"))]
use super::strided::{input_transform, output_transform};
use super::ConvShape;
#[cfg(target_arch = "x86_64")]
use super::{winograd::store_run, Epilogue, LANES};

/// Whether this module runs `shape` on this CPU.
pub(super) fn covers(shape: &ConvShape) -> bool {
    shape.kernel == 3 && shape.stride == 1 && shape.pad == 1 && super::winograd::avx2()
}

/// F(4×4, 3×3) on [`super::strided`]'s tiles.
pub(super) const F4X4: Scheme = Scheme {
    points: 36,
    out: 4,
    shared: 2,
    input: input_transform,
    output: output_transform,
};

/// `G g` of one 3-tap filter.
pub(super) fn gt(g: [f32; 3]) -> [f32; 6] {
    let [g0, g1, g2] = g;
    [
        g0 / 4.0,
        -(g0 + g1 + g2) / 6.0,
        -(g0 - g1 + g2) / 6.0,
        g0 / 24.0 + g1 / 12.0 + g2 / 6.0,
        g0 / 24.0 - g1 / 12.0 + g2 / 6.0,
        g2,
    ]
}

/// `Bᵀ d` of six vectors of tiles' values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn bt(d: [std::arch::x86_64::__m256; 6]) -> [std::arch::x86_64::__m256; 6] {
    use std::arch::x86_64::*;
    let (two, four, five) = (
        _mm256_set1_ps(2.0),
        _mm256_set1_ps(4.0),
        _mm256_set1_ps(5.0),
    );
    let [d0, d1, d2, d3, d4, d5] = d;
    let a = _mm256_fnmadd_ps(four, d2, d4); // d4 − 4 d2
    let b = _mm256_fnmadd_ps(four, d1, d3); // d3 − 4 d1
    let c = _mm256_sub_ps(d4, d2);
    let e = _mm256_sub_ps(d3, d1);
    [
        _mm256_fmadd_ps(four, d0, _mm256_fnmadd_ps(five, d2, d4)),
        _mm256_add_ps(a, b),
        _mm256_sub_ps(a, b),
        _mm256_fmadd_ps(two, e, c),
        _mm256_fnmadd_ps(two, e, c),
        _mm256_fmadd_ps(four, d1, _mm256_fnmadd_ps(five, d3, d5)),
    ]
}

/// `Aᵀ m` of six vectors of tiles' products.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn at(m: [std::arch::x86_64::__m256; 6]) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    let [m0, m1, m2, m3, m4, m5] = m;
    let (p, q) = (_mm256_add_ps(m1, m2), _mm256_sub_ps(m1, m2));
    let (r, s) = (_mm256_add_ps(m3, m4), _mm256_sub_ps(m3, m4));
    [
        _mm256_add_ps(_mm256_add_ps(m0, p), r),
        _mm256_fmadd_ps(_mm256_set1_ps(2.0), s, q),
        _mm256_fmadd_ps(_mm256_set1_ps(4.0), r, p),
        _mm256_add_ps(_mm256_fmadd_ps(_mm256_set1_ps(8.0), s, q), m5),
    ]
}

/// `V[ξ][tx] = (Bᵀ d B)_ξ` of one input channel for the tiles of one tile row, eight at a
/// time (`tp` of them, whole vectors); `V[ξ]` is `xi_stride` floats after `V[ξ − 1]`.
///
/// # Safety
/// `lay` addresses the first of six laid-out rows of 4 phases of `cp` ≥ tp + 1 columns; `v`
/// holds 35 × xi_stride + tp floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)] // t indexes the six rows' transforms together
unsafe fn input_transform(lay: *const f32, cp: usize, tp: usize, xi_stride: usize, v: *mut f32) {
    use std::arch::x86_64::*;
    for tv in (0..tp).step_by(LANES) {
        // Row transform: a[i] = d_i B, row i's six columns P0..P3 of tx, P0 and P1 of tx + 1.
        let mut a = [[_mm256_setzero_ps(); 6]; 6];
        for (i, ai) in a.iter_mut().enumerate() {
            let r = lay.add(i * 4 * cp + tv);
            *ai = bt([
                _mm256_loadu_ps(r),
                _mm256_loadu_ps(r.add(cp)),
                _mm256_loadu_ps(r.add(2 * cp)),
                _mm256_loadu_ps(r.add(3 * cp)),
                _mm256_loadu_ps(r.add(1)),
                _mm256_loadu_ps(r.add(cp + 1)),
            ]);
        }
        // Column transform: Bᵀ a, point ξ = 6s + t.
        for t in 0..6 {
            let col = bt(std::array::from_fn(|i| a[i][t]));
            for (s, c) in col.into_iter().enumerate() {
                _mm256_storeu_ps(v.add((s * 6 + t) * xi_stride + tv), c);
            }
        }
    }
}

/// `Y = Aᵀ M A` per tile of tile row `ty`, columns `tx0 .. tx0 + width`, then bias, residual
/// and ReLU; writes output rows 4·ty .. 4·ty + 3 (those that exist) of every channel, at
/// columns 4·tx0 .. 4·(tx0 + width) within the output's width.
///
/// # Safety
/// `m` holds 36 blocks of `xi_stride` floats, each (coutp × tp) with tp ≥ width rounded up to
/// whole vectors (the row's tiles start at `m`); the epilogue addresses one image's output (and
/// residual) planes of `e.stride` = ho·wo floats each, `e.pixels` = wo wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // a indexes s's columns
unsafe fn output_transform(
    m: *const f32,
    xi_stride: usize,
    tp: usize,
    tx0: usize,
    width: usize,
    ty: usize,
    ho: usize,
    e: Epilogue,
) {
    use std::arch::x86_64::*;
    let wo = e.pixels;
    let rows = (ho - 4 * ty).min(4);
    for co in 0..e.channels {
        let bias = _mm256_broadcast_ss(&*e.bias.add(co));
        for tv in (0..width).step_by(LANES) {
            let load = |xi: usize| _mm256_loadu_ps(m.add(xi * xi_stride + co * tp + tv));
            // Aᵀ M, column by column: s[t][a].
            let s: [[__m256; 4]; 6] =
                std::array::from_fn(|t| at(std::array::from_fn(|k| load(k * 6 + t))));
            let x0 = 4 * (tx0 + tv);
            let valid = (wo - x0).min(4 * (width - tv)).min(4 * LANES);
            for a in 0..rows {
                // (Aᵀ M) A: tile k's outputs are columns 4k .. 4k + 3.
                let y = at(std::array::from_fn(|t| s[t][a]));
                let y = y.map(|q| _mm256_add_ps(q, bias));
                store_quads(y, &e, co * e.stride + (4 * ty + a) * wo + x0, valid);
            }
        }
    }
}

/// Eight tiles' four output columns (`q[b]`: column 4k + b of tile k) interleaved to 32
/// consecutive pixels and stored through the epilogue from `at`: the first `valid` (≥ 1).
///
/// # Safety
/// The epilogue's pointers must hold `valid` floats from `at`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store_quads(q: [std::arch::x86_64::__m256; 4], e: &Epilogue, at: usize, valid: usize) {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(q[0], q[1]);
    let t1 = _mm256_unpackhi_ps(q[0], q[1]);
    let t2 = _mm256_unpacklo_ps(q[2], q[3]);
    let t3 = _mm256_unpackhi_ps(q[2], q[3]);
    // Tiles (0 | 4), (1 | 5), (2 | 6), (3 | 7), four columns each.
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let out = [
        _mm256_permute2f128_ps(u0, u1, 0x20),
        _mm256_permute2f128_ps(u2, u3, 0x20),
        _mm256_permute2f128_ps(u0, u1, 0x31),
        _mm256_permute2f128_ps(u2, u3, 0x31),
    ];
    store_run(&out, e, at, valid);
}
