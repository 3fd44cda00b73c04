//! Channel-last layouts: a (C, h, w) map turned into (h, w, C), so that one pixel's channels
//! are contiguous for the samplers of [`crate::decode`]. The point and thing maps' 1×1
//! convolutions write their outputs so themselves (see
//! [`crate::network::conv::FusedConv::run_into_hwc`]), piece by piece while each piece is in
//! cache; other layers are turned after the call.

use rayon::prelude::*;

/// Pixels per task of [`to_hwc_into`], and per piece of the convolution that writes (h, w, C).
pub(crate) const HWC_PIXELS: usize = 64;

/// Turn a (C, h, w) map into (h, w, C) in `out`, of the map's size, in tasks of
/// [`HWC_PIXELS`] pixels on the pool (see [`piece`]). `paper`'s point map (512 channels of
/// 256², 134 MB) took 32 ms on this 2-core Zen against 240 value by value, `default`'s (128 of
/// 80²) 0.18 against 0.49 (a scratch bench, medians).
fn to_hwc_into(chw: &[f32], c: usize, hw: usize, out: &mut [f32]) {
    assert_eq!(
        chw.len(),
        c * hw,
        "a (C, h, w) map of {c} channels of {hw} pixels"
    );
    assert_eq!(out.len(), chw.len(), "an (h, w, C) map of the same size");
    if c == 0 {
        return;
    }
    out.par_chunks_mut(HWC_PIXELS * c)
        .enumerate()
        .for_each(|(task, dst)| piece(&chw[task * HWC_PIXELS..], hw, c, dst));
}

/// Each (C, h, w) image of `chw` turned into (h, w, C), into `out` (resized to the same size).
pub fn images_to_hwc(chw: &[f32], c: usize, hw: usize, out: &mut Vec<f32>) {
    out.resize(chw.len(), 0.0);
    let image = (c * hw).max(1);
    for (src, dst) in chw.chunks_exact(image).zip(out.chunks_exact_mut(image)) {
        to_hwc_into(src, c, hw, dst);
    }
}

/// The first `dst.len() / c` pixels of the `c` channel rows of `src`, which lie `stride` floats
/// apart, into `dst` as (pixels, c). Where the CPU has AVX2, 16 pixels × 8 channels at a time as
/// two 8 × 8 transposes in registers (each input cache line read whole), the channels and
/// pixels that make no whole tile value by value.
pub(crate) fn piece(src: &[f32], stride: usize, c: usize, dst: &mut [f32]) {
    let pixels = dst.len() / c;
    assert_eq!(dst.len(), pixels * c, "whole pixels of {c} channels");
    if pixels == 0 {
        return;
    }
    assert!(
        src.len() >= (c - 1) * stride + pixels,
        "{c} channel rows of {pixels} pixels, {stride} apart"
    );
    #[allow(unused_mut)]
    let (mut tiled_pixels, mut tiled_channels) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        (tiled_pixels, tiled_channels) = (pixels / 16 * 16, c / 8 * 8);
        for px in (0..tiled_pixels).step_by(16) {
            for c0 in (0..tiled_channels).step_by(8) {
                for half in [0, 8] {
                    // SAFETY: AVX2 is there; channels c0 .. c0 + 8 of pixels px + half .. + 8
                    // lie in src (asserted above), and their places in dst.
                    unsafe {
                        transpose8(
                            src.as_ptr().add(c0 * stride + px + half),
                            stride,
                            dst.as_mut_ptr().add((px + half) * c + c0),
                            c,
                        )
                    };
                }
            }
        }
    }
    for (px, d) in dst.chunks_exact_mut(c).enumerate() {
        let from = if px < tiled_pixels { tiled_channels } else { 0 };
        for (ch, d) in d.iter_mut().enumerate().skip(from) {
            *d = src[ch * stride + px];
        }
    }
}

/// `dst[k·dst_stride + j] = src[j·src_stride + k]` for j, k < 8.
///
/// # Safety
/// The CPU has AVX2; `src` holds 8 rows of 8 floats `src_stride` apart, `dst` 8 of
/// `dst_stride`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose8(src: *const f32, src_stride: usize, dst: *mut f32, dst_stride: usize) {
    use std::arch::x86_64::*;
    let r: [__m256; 8] = std::array::from_fn(|j| _mm256_loadu_ps(src.add(j * src_stride)));
    // Pairs of rows interleaved, then quads, then the 128-bit halves.
    let t: [__m256; 8] = std::array::from_fn(|i| {
        let (a, b) = (r[2 * (i / 2)], r[2 * (i / 2) + 1]);
        if i % 2 == 0 {
            _mm256_unpacklo_ps(a, b)
        } else {
            _mm256_unpackhi_ps(a, b)
        }
    });
    // t = [lo01, hi01, lo23, hi23, lo45, hi45, lo67, hi67].
    let quad = |a: __m256, b: __m256, high: bool| {
        if high {
            _mm256_shuffle_ps::<0xEE>(a, b)
        } else {
            _mm256_shuffle_ps::<0x44>(a, b)
        }
    };
    let s = [
        quad(t[0], t[2], false),
        quad(t[0], t[2], true),
        quad(t[1], t[3], false),
        quad(t[1], t[3], true),
        quad(t[4], t[6], false),
        quad(t[4], t[6], true),
        quad(t[5], t[7], false),
        quad(t[5], t[7], true),
    ];
    for k in 0..4 {
        _mm256_storeu_ps(
            dst.add(k * dst_stride),
            _mm256_permute2f128_ps::<0x20>(s[k], s[k + 4]),
        );
        _mm256_storeu_ps(
            dst.add((k + 4) * dst_stride),
            _mm256_permute2f128_ps::<0x31>(s[k], s[k + 4]),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn to_hwc_moves_every_value_to_its_pixel() {
        // The `default` point and thing maps' shapes (64 and 9 channels of 80 × 80), wider
        // ones, small and odd ones, one channel and no pixel; into one buffer reused from call
        // to call, which holds other values at first.
        let mut out = vec![7.0; 3];
        for (c, hw) in [
            (64, 6400),
            (9, 6400),
            (128, 6400),
            (17, 6400),
            (8, 8),
            (9, 300),
            (3, 5),
            (1, 260),
            (16, 0),
            // Tiles of 16 pixels and 8 channels with pixels and channels left over, in tasks
            // of 64 pixels (the last one short).
            (16, 100),
            (24, 70),
            (13, 200),
            (512, 150),
        ] {
            let chw: Vec<f32> = (0..c * hw).map(|i| i as f32).collect();
            out.resize(chw.len(), 7.0);
            to_hwc_into(&chw, c, hw, &mut out);
            let want: Vec<f32> = (0..hw)
                .flat_map(|p| (0..c).map(move |ch| (ch * hw + p) as f32))
                .collect();
            assert_eq!(out, want, "{c} channels, {hw} pixels");
        }
    }

    /// A piece of rows spaced wider than its pixels, as the convolution's buffer holds them.
    #[test]
    fn a_piece_reads_rows_spaced_apart() {
        for (c, pixels, stride) in [(64, 64, 64), (64, 40, 64), (17, 19, 30), (8, 16, 16)] {
            let src: Vec<f32> = (0..(c - 1) * stride + pixels).map(|i| i as f32).collect();
            let mut dst = vec![-1.0; pixels * c];
            piece(&src, stride, c, &mut dst);
            let want: Vec<f32> = (0..pixels)
                .flat_map(|p| (0..c).map(move |ch| (ch * stride + p) as f32))
                .collect();
            assert_eq!(dst, want, "{c} channels, {pixels} pixels, {stride} apart");
        }
    }
}
