//! The squared distance the association scores (eq. (1)) and DBSCAN (eq. (2)) both run on, in
//! 8-float blocks that compile to vector instructions; the minimum and maximum of floats that
//! are never NaN, and the box of many points by them; and a prefetch hint for gathers.

use rayon::prelude::*;

/// The larger of two floats that are not NaN, as one vector instruction (`f32::max` also
/// orders NaN, which costs a compare and a blend a lane).
#[inline(always)]
pub fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// The smaller of two floats that are not NaN, as [`max`].
#[inline(always)]
pub fn min(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

/// The lowest and highest of each of the D coordinates `at` gives the items (+∞ and −∞ where
/// there are none), `piece` items a task on the pool; a NaN coordinate counts for nothing. By
/// [`min`] and [`max`], each item's coordinate first: `f32::min`'s order of NaN took the
/// association's bounds of a Sim4D `rare` frame's 117k points 0.129 ms against 0.068.
pub fn bounds<T: Sync, const D: usize>(
    items: &[T],
    piece: usize,
    at: impl Fn(&T) -> [f32; D] + Sync,
) -> ([f32; D], [f32; D]) {
    let none = || ([f32::INFINITY; D], [f32::NEG_INFINITY; D]);
    items
        .par_chunks(piece.max(1))
        .map(|chunk| {
            let (mut lo, mut hi) = none();
            for p in chunk.iter().map(&at) {
                for a in 0..D {
                    lo[a] = min(p[a], lo[a]);
                    hi[a] = max(p[a], hi[a]);
                }
            }
            (lo, hi)
        })
        .reduce(none, |(l0, h0), (l1, h1)| {
            (
                std::array::from_fn(|a| min(l1[a], l0[a])),
                std::array::from_fn(|a| max(h1[a], h0[a])),
            )
        })
}

/// ‖a − b‖²: blocks of 8 accumulated lane by lane, the lanes summed as a tree (a short chain of
/// dependent adds), then the rest of a length that is not a multiple of 8. Two blocks (16
/// floats: DBSCAN's padded 3 + 8 dimensions, a 16-dimensional embedding) get a loop the
/// compiler unrolls, and so does one (an 8-dimensional embedding).
#[inline(always)]
pub fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    fn block(acc: &mut [f32; 8], x: &[f32], y: &[f32]) {
        for k in 0..8 {
            let d = x[k] - y[k];
            acc[k] += d * d;
        }
    }
    let mut acc = [0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (a8.remainder(), b8.remainder());
    if let (Ok(x), Ok(y)) = (<&[f32; 8]>::try_from(a), <&[f32; 8]>::try_from(b)) {
        block(&mut acc, x, y);
    } else if let (Ok(x), Ok(y)) = (<&[f32; 16]>::try_from(a), <&[f32; 16]>::try_from(b)) {
        block(&mut acc, &x[..8], &y[..8]);
        block(&mut acc, &x[8..], &y[8..]);
    } else {
        for (x, y) in a8.zip(b8) {
            block(&mut acc, x, y);
        }
    }
    let mut sum = tree_sum(&acc);
    for (x, y) in ar.iter().zip(br) {
        sum += (x - y) * (x - y);
    }
    sum
}

/// The 8 lanes of an accumulator summed as [`sq_dist`] sums them: a tree, a short chain of
/// dependent adds. The rounding of a sum is monotone in its terms, so lanes that are each at
/// most another accumulator's sum to at most its sum (DBSCAN's box gaps rely on it).
#[inline(always)]
pub fn tree_sum(acc: &[f32; 8]) -> f32 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// The x, y and z of 8 points, each in one register (for the AVX2 paths).
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn xyz8(points: &[[f32; 3]; 8]) -> [std::arch::x86_64::__m256; 3] {
    let mut axes = [[0f32; 8]; 3];
    for (k, q) in points.iter().enumerate() {
        for (axis, &v) in axes.iter_mut().zip(q) {
            axis[k] = v;
        }
    }
    axes.map(|a| std::arch::x86_64::_mm256_loadu_ps(a.as_ptr()))
}

/// [`sq_dist`]'s tree over each of 8 accumulators at once: lane j of the result is
/// ((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7)) of `acc[j]`, the same float as
/// [`sq_dist`] gives from that accumulator.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn tree_sums8(acc: &[std::arch::x86_64::__m256; 8]) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // Accumulators j and j + 4 side by side: adding their halves gives both (a0 + a4, …,
    // a3 + a7), j's in the low 128 bits and j + 4's in the high; two horizontal adds finish
    // four sums per 128-bit lane, in order.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn halves(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(
            _mm256_permute2f128_ps::<0x20>(a, b),
            _mm256_permute2f128_ps::<0x31>(a, b),
        )
    }
    let (b04, b15) = (halves(acc[0], acc[4]), halves(acc[1], acc[5]));
    let (b26, b37) = (halves(acc[2], acc[6]), halves(acc[3], acc[7]));
    _mm256_hadd_ps(_mm256_hadd_ps(b04, b15), _mm256_hadd_ps(b26, b37))
}

/// Rows a gather asks for ahead of the one it copies (see [`prefetch`]).
pub const PREFETCH_AHEAD: usize = 8;

/// Ask for the cache lines of `row` to be brought in, ahead of a gather that reads it. The rows
/// that a sorted list of indices picks with gaps between them (the unknown points among the
/// region's) come from memory, and the hardware prefetchers do not follow them: the unknown
/// points' features, each gather asking for the row [`PREFETCH_AHEAD`] after its own, took
/// 0.59–0.74 ms against 0.85–0.97 (medians of 45 frames in three runs, both ways in one process,
/// frame by frame in turn). DBSCAN's gathers in cell order, from rows already in cache, were
/// level with it.
#[inline(always)]
pub fn prefetch<T>(row: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let start = row.as_ptr() as usize;
        let end = start + std::mem::size_of_val(row);
        let mut line = start & !63;
        while line < end {
            // SAFETY: a prefetch reads nothing and never faults.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(line as *const i8) };
            line += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = row;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn tree_sums8_is_sq_dist_to_the_last_bit() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        // Lengths 8 and 16, values over several orders of magnitude, where a different order
        // of adds changes the last bits.
        for dim in [8, 16] {
            let v = |i: usize, s: f32| (i as f32 * s).sin() * 10f32.powi((i % 7) as i32 - 3);
            let a: Vec<f32> = (0..8 * dim).map(|i| v(i, 0.37)).collect();
            let b: Vec<f32> = (0..8 * dim).map(|i| v(i, 0.91)).collect();
            let want: Vec<f32> = (0..8)
                .map(|j| sq_dist(&a[j * dim..][..dim], &b[j * dim..][..dim]))
                .collect();
            let mut got = [0f32; 8];
            // SAFETY: AVX2 is there.
            unsafe {
                use std::arch::x86_64::*;
                let acc: [__m256; 8] = std::array::from_fn(|j| {
                    let mut acc = _mm256_setzero_ps();
                    for blk in 0..dim / 8 {
                        let at = j * dim + blk * 8;
                        let d = _mm256_sub_ps(
                            _mm256_loadu_ps(a[at..].as_ptr()),
                            _mm256_loadu_ps(b[at..].as_ptr()),
                        );
                        acc = _mm256_add_ps(acc, _mm256_mul_ps(d, d));
                    }
                    acc
                });
                _mm256_storeu_ps(got.as_mut_ptr(), tree_sums8(&acc));
            }
            for j in 0..8 {
                assert_eq!(got[j].to_bits(), want[j].to_bits(), "dim {dim}, sum {j}");
            }
        }
    }

    #[test]
    fn sq_dist_is_the_plain_sum_at_every_length() {
        for n in [0, 1, 3, 8, 11, 16, 19, 32] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.91).cos()).collect();
            let want: f32 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
            assert!(
                (sq_dist(&a, &b) - want).abs() <= 1e-5 * want.max(1.0),
                "length {n}"
            );
        }
    }

    #[test]
    fn bounds_pass_over_nan_and_split_into_pieces() {
        // 10k points in pieces of 100, a NaN coordinate in the first and in the last piece.
        let mut points: Vec<[f32; 2]> = (0..10_000)
            .map(|i| [(i as f32 * 0.37).sin() * 5.0, (i as f32 * 0.91).cos() * 3.0])
            .collect();
        points[3][0] = f32::NAN;
        points[9_998][1] = f32::NAN;
        let want = |a: usize, pick: fn(f32, f32) -> f32, start: f32| {
            points
                .iter()
                .map(|p| p[a])
                .filter(|v| !v.is_nan())
                .fold(start, pick)
        };
        let (lo, hi) = bounds(&points, 100, |p| *p);
        for a in 0..2 {
            assert_eq!(lo[a], want(a, f32::min, f32::INFINITY), "axis {a}");
            assert_eq!(hi[a], want(a, f32::max, f32::NEG_INFINITY), "axis {a}");
        }
        // A NaN between a piece's extremes and the points after them.
        let three = vec![[-1.0, 9.0], [f32::NAN; 2], [5.0, 0.0]];
        assert_eq!(bounds(&three, 3, |p| *p), ([-1.0, 0.0], [5.0, 9.0]));
        // None at all: an empty box.
        let none: Vec<[f32; 2]> = vec![[f32::NAN; 2]; 3];
        assert_eq!(
            bounds(&none, 1, |p| *p),
            ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2])
        );
        assert_eq!(
            bounds(&[] as &[[f32; 1]], 1, |p| *p),
            ([f32::INFINITY], [f32::NEG_INFINITY])
        );
    }
}
