//! The squared distance the association scores (eq. (1)) and DBSCAN (eq. (2)) both run on, in
//! 8-float blocks that compile to vector instructions.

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
    let mut sum = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ar.iter().zip(br) {
        sum += (x - y) * (x - y);
    }
    sum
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
