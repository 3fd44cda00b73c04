//! The matrix products of the Winograd-style kernels ([`super::winograd4`]'s F(4×4, 3×3) and
//! [`super::strided`]'s stride-2 scheme), and what they share: summed over input channels, a
//! tile's transform points become independent matrix products `M_ξ = U_ξ · V_ξ` (cout × cin by
//! cin × tiles), which run on the register tiles of the direct kernel (6 or 4 output channels ×
//! 16 columns of tiles), in its blocks of output channels; the weights' layout for them, and
//! how many rows of tiles a task takes.
//!
//! (An F(2×2, 3×3) kernel ran the 3×3 stride-1 layers here before F(4×4, 3×3): 16 products for
//! 4 outputs against 36 for 16. On a Zen 3 CPU, in calls interleaved one by one, F(4×4) took
//! 0.74–0.81 of its time on `default`'s four 3×3 stride-1 shapes and 0.56–0.87 on `paper`'s.)
//!
//! AVX2 + FMA only; elsewhere the direct kernel runs these layers.

#[cfg(target_arch = "x86_64")]
use super::finish8;
use super::{whole_vectors, Epilogue, LANES, NJ, NJ_NARROW};

/// Whether this CPU has the AVX2 and FMA these kernels need.
pub(super) fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Output channels of `blocks` (the last block's padding included).
pub(super) fn padded_channels(blocks: &[(usize, usize)]) -> usize {
    blocks.last().map_or(0, |&(c0, width)| c0 + width)
}

/// Where `U_ξ`'s weight of output channel `co` and input channel `ci` lies, in weights laid out
/// `[ξ][block][cin][width]` over `blocks` (`coutp` channels in all): block (c0, width) of point
/// ξ is cin × width floats from (ξ · coutp + c0) · cin.
pub(super) fn point_weights(
    xi: usize,
    coutp: usize,
    cin: usize,
    blocks: &[(usize, usize)],
    co: usize,
    ci: usize,
) -> usize {
    let &(c0, width) = blocks
        .iter()
        .find(|&&(c0, width)| (c0..c0 + width).contains(&co))
        .expect("the blocks cover every output channel");
    (xi * coutp + c0) * cin + ci * width + co - c0
}

/// Rows of tiles per task, for `images` images of `th` rows of `tw` tiles each, on `threads`
/// threads, where a task's buffers take `column_bytes` per column and may take up to `budget`
/// bytes when it has more than one row: the count that finishes soonest when each round of tasks costs its product
/// columns (`R·tw`, padded to whole vectors). One row of 20 tiles took 24 columns, a sixth of
/// them padding, and a map of 10 rows of 10 tiles ran in five rounds of 16 columns each on two
/// threads; rows end to end waste only the last vector's padding, and fewer, larger tasks
/// share out evenly (two rounds of 56 columns on that map).
pub(super) fn rows_per_task(
    images: usize,
    th: usize,
    tw: usize,
    column_bytes: usize,
    budget: usize,
    threads: usize,
) -> usize {
    let columns = |r: usize| whole_vectors(r * tw);
    let cost = |r: usize| (images * th.div_ceil(r)).div_ceil(threads) * columns(r);
    (1..=th)
        .filter(|&r| r == 1 || column_bytes * stride(r, tw) <= budget)
        .min_by_key(|&r| (cost(r), r))
        .unwrap_or(1)
}

/// Floats per row of a task's buffers for `rows` rows of `tw` tiles laid end to end: the last
/// row starts at (rows − 1)·tw and is transformed in whole vectors.
pub(super) fn stride(rows: usize, tw: usize) -> usize {
    whole_vectors((rows - 1) * tw + whole_vectors(tw))
}

/// One transform point's weights `U_ξ`, laid out as [`point_weights`] says.
#[derive(Clone, Copy)]
pub(super) struct PointWeights<'a> {
    pub u: *const f32,
    /// The layer's input channels.
    pub cin: usize,
    pub blocks: &'a [(usize, usize)],
}

/// `M_ξ (+)= U_ξ[:, channels] · V_ξ`: (coutp × the input channels `channels`) by (those
/// channels × columns), on 6 × 16 and 4 × 16 register tiles; rows of V (one per channel of
/// `channels`, the first at `v`) and of M are `stride` floats apart. With `accumulate`, the
/// products are added to what M holds.
///
/// # Safety
/// `u` holds the point's coutp × cin weights, `v` channels.len() × stride floats, `m` coutp ×
/// stride; columns is a multiple of 8, at most stride; channels lie within cin.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn products(
    u: PointWeights,
    channels: std::ops::Range<usize>,
    v: *const f32,
    columns: usize,
    stride: usize,
    m: *mut f32,
    accumulate: bool,
) {
    type Tile = unsafe fn(*const f32, *const f32, usize, usize, *mut f32, bool);
    let count = channels.len();
    let mut t0 = 0;
    while t0 < columns {
        let vectors = if columns - t0 >= 2 * LANES { 2 } else { 1 };
        for &(c0, width) in u.blocks {
            let tile: Tile = match (vectors, width == NJ) {
                (2, true) => product_tile::<2, NJ>,
                (2, false) => product_tile::<2, NJ_NARROW>,
                (_, true) => product_tile::<1, NJ>,
                (_, false) => product_tile::<1, NJ_NARROW>,
            };
            let wu = u.u.add(c0 * u.cin + channels.start * width);
            tile(
                wu,
                v.add(t0),
                count,
                stride,
                m.add(c0 * stride + t0),
                accumulate,
            );
        }
        t0 += vectors * LANES;
    }
}

/// One J × (V·8) tile of `M_ξ`.
///
/// # Safety
/// As [`products`], for the tile's J rows and V·8 columns; `u` holds cin × J weights.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)]
unsafe fn product_tile<const V: usize, const J: usize>(
    u: *const f32,
    v: *const f32,
    cin: usize,
    tp: usize,
    m: *mut f32,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); V]; J];
    if accumulate {
        for j in 0..J {
            for i in 0..V {
                acc[j][i] = _mm256_loadu_ps(m.add(j * tp + i * LANES));
            }
        }
    }
    for ci in 0..cin {
        let mut x = [_mm256_setzero_ps(); V];
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = _mm256_loadu_ps(v.add(ci * tp + i * LANES));
        }
        let wp = u.add(ci * J);
        for (j, aj) in acc.iter_mut().enumerate() {
            let wv = _mm256_broadcast_ss(&*wp.add(j));
            for i in 0..V {
                aj[i] = _mm256_fmadd_ps(wv, x[i], aj[i]);
            }
        }
    }
    for j in 0..J {
        for i in 0..V {
            _mm256_storeu_ps(m.add(j * tp + i * LANES), acc[j][i]);
        }
    }
}

/// Eight tiles' two output columns, `left` (column 2k of tile k) and `right` (2k + 1),
/// interleaved to 16 consecutive pixels and stored through the epilogue from `at`: the first
/// `valid` of them (≥ 1).
///
/// # Safety
/// The epilogue's pointers must hold `valid` floats from `at`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn store_pairs(
    left: std::arch::x86_64::__m256,
    right: std::arch::x86_64::__m256,
    e: &Epilogue,
    at: usize,
    valid: usize,
) {
    use std::arch::x86_64::*;
    let lo = _mm256_unpacklo_ps(left, right);
    let hi = _mm256_unpackhi_ps(left, right);
    let halves = [
        _mm256_permute2f128_ps(lo, hi, 0x20),
        _mm256_permute2f128_ps(lo, hi, 0x31),
    ];
    store_run(&halves, e, at, valid);
}

/// Vectors of consecutive pixels stored through the epilogue from `at`: the first `valid` (≥ 1)
/// of their 8·len pixels.
///
/// # Safety
/// The epilogue's pointers must hold `valid` floats from `at`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn store_run(
    vectors: &[std::arch::x86_64::__m256],
    e: &Epilogue,
    at: usize,
    valid: usize,
) {
    for (k, &v) in vectors.iter().enumerate() {
        let first = k * LANES;
        if first >= valid {
            break;
        }
        finish8(v, e, at + first, (valid - first).min(LANES));
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn products(
    _: PointWeights,
    _: std::ops::Range<usize>,
    _: *const f32,
    _: usize,
    _: usize,
    _: *mut f32,
    _: bool,
) {
    unreachable!("covers() is false off x86_64")
}
