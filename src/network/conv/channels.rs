//! A direct convolution whose vectors run over output channels (the layout of onnxruntime's
//! NCHWc kernels), for the 3×3 stride-2 layers.
//!
//! The direct kernel's vectors run over a row's output pixels in tiles of 16, so that a row of
//! 20 (the `default` preset's 64 → 96) ends on a tile of one vector, half of it padding, and a
//! row of 40 on a tile of one vector, whose 6 accumulators keep too few FMAs in flight. Here a
//! register tile is 16 output channels (two vectors of packed weights) × 6 output pixels, each
//! pixel's input broadcast from the zero-padded band of rows where its receptive field lies:
//! any stride, and any pixels, so that a tile runs across the ends of the output rows. Each task
//! pads its band of input rows into a buffer that stays in L2; the accumulators are transposed
//! to vectors of pixels and stored with the bias, residual and ReLU.
//!
//! It runs the layers whose output rows are not whole tiles of the direct kernel (interleaved
//! calls, one layer at a time): `default`'s 64 → 96 at 40² took 0.68–0.69 of the direct
//! kernel's time, its 32 → 64 at 80² 0.93–0.96 (which [`super::strided`] now runs, in 0.88–0.90
//! of the time here: it takes such layers from this kernel where their maps are large enough).
//! On rows of whole tiles the direct kernel was as fast or faster: `default`'s 24 → 32 at 160²
//! ran 1.12× and 24 → 24 at 320² 1.31× slower here, `paper`'s three at 0.99–1.01.
//!
//! AVX2 + FMA only; elsewhere the direct kernel runs these layers.

use std::cell::RefCell;

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::finish8;
use super::{Call, ConvShape, Epilogue, PackedConv, SyncPtr, LANES, NV};

/// Vectors of output channels per register tile.
const CV: usize = 2;
/// Output channels per group (a register tile's channels).
const GROUP: usize = CV * LANES;
/// Output pixels per register tile: 6 × 2 accumulators, 2 weight vectors and one broadcast
/// input fit the 16 AVX2 registers (4 pixels × 24 channels ran no faster; 3 × 32 spilled and
/// ran at half speed).
const PX: usize = 6;
/// The kernel size this module runs.
const K: usize = 3;

/// Eight floats on a 32-byte boundary, so that no weight load splits a cache line.
#[repr(C, align(32))]
#[derive(Clone, Copy, Debug, Default)]
struct V8([f32; LANES]);

/// A layer's weights in groups of 16 output channels, `[group][ci][ky][kx][16]` (channels past
/// cout are zero).
#[derive(Debug)]
pub(super) struct ChannelWeights {
    w: Vec<V8>,
}

/// Whether this module runs `shape` on this CPU.
pub(super) fn covers(shape: &ConvShape) -> bool {
    shape.kernel == K && shape.stride == 2 && super::winograd::avx2()
}

impl ChannelWeights {
    /// The weights of `packed`, from the direct kernel's blocks.
    pub(super) fn new(packed: &PackedConv) -> Self {
        let shape = packed.shape;
        let (cin, cout, taps) = (shape.cin, shape.cout, shape.taps());
        let groups = cout.div_ceil(GROUP);
        let mut w = vec![V8::default(); groups * cin * taps * CV];
        for &(c0, width) in &packed.blocks {
            let block = &packed.weights[c0 * cin * taps..][..width * cin * taps];
            for co in c0..(c0 + width).min(cout) {
                let (g, j) = (co / GROUP, co % GROUP);
                for ci in 0..cin {
                    for t in 0..taps {
                        let v = ((g * cin + ci) * taps + t) * CV + j / LANES;
                        w[v].0[j % LANES] = block[(ci * taps + t) * width + co - c0];
                    }
                }
            }
        }
        Self { w }
    }
}

/// A band of padded input rows of one image: `[ci][row][x]`, `pad` zeros left and right.
#[derive(Clone, Copy)]
struct Padded {
    wp: usize,
    plane: usize,
}

/// Floats of one band of padded input rows (192 KiB: within L2 beside a group's weights).
const BAND_FLOATS: usize = 48 * 1024;

thread_local! {
    /// One band of padded input rows, per worker.
    static BAND: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Output rows per band for a call of `shape` on `n` images of h × w, or None where one output
/// row's input would not fit a band.
fn band_rows(shape: &ConvShape, n: usize, h: usize, w: usize) -> Option<usize> {
    let (ho, wo) = shape.out_hw(h, w).ok()?;
    if wo % (NV * LANES) == 0 {
        return None;
    }
    let (k, s, p) = (shape.kernel, shape.stride, shape.pad);
    let row = shape.cin * (w + 2 * p);
    let fits = (BAND_FLOATS / row).checked_sub(k)? / s + 1;
    // The band count that finishes soonest, when each round of tasks on the threads costs its
    // band's rows: 20 rows on two threads went as 6, 6, 6, 2 (one thread idle for a fifth of
    // the call) before they went as four of 5. Ties go to fewer bands.
    let threads = rayon::current_num_threads();
    let least = ho.div_ceil(fits.min(ho));
    let cost = |b: usize| (n * b).div_ceil(threads) * ho.div_ceil(b);
    let bands = (least..=(2 * least).min(ho))
        .min_by_key(|&b| cost(b))
        .expect("a range of one or more");
    Some(ho.div_ceil(bands))
}

/// Whether [`forward`] runs this call.
pub(super) fn runs(shape: &ConvShape, n: usize, h: usize, w: usize) -> bool {
    band_rows(shape, n, h, w).is_some()
}

/// One register tile: the output channels of one group × the PX pixels whose receptive fields
/// start at `bases` (each the top-left tap of channel 0 in the padded band), stored through the
/// epilogue: channel j's pixels at `e.out + j·e.stride`, `e.pixels` of them.
///
/// # Safety
/// Every base must address a band laid out as `pad` with `cin` channels and a whole K × K
/// receptive field inside it; `w` must hold the group's `cin · K² · CV` weight vectors; the
/// epilogue's pointers must cover its channels × pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)] // p indexes the bases and the accumulators together
unsafe fn tile(bases: [*const f32; PX], pad: Padded, cin: usize, w: *const V8, e: Epilogue) {
    use std::arch::x86_64::*;
    let mut a = [[_mm256_setzero_ps(); CV]; PX];
    let mut wp = w.cast::<f32>();
    let mut bases = bases;
    for _ in 0..cin {
        for ky in 0..K {
            for kx in 0..K {
                let off = ky * pad.wp + kx;
                let mut wv = [_mm256_setzero_ps(); CV];
                for (v, x) in wv.iter_mut().enumerate() {
                    *x = _mm256_load_ps(wp.add(v * LANES));
                }
                for p in 0..PX {
                    let b = _mm256_broadcast_ss(&*bases[p].add(off));
                    for v in 0..CV {
                        a[p][v] = _mm256_fmadd_ps(b, wv[v], a[p][v]);
                    }
                }
                wp = wp.add(GROUP);
            }
        }
        for b in bases.iter_mut() {
            *b = b.add(pad.plane);
        }
    }
    for v in 0..CV {
        store(
            [a[0][v], a[1][v], a[2][v], a[3][v], a[4][v], a[5][v]],
            &e,
            v * LANES,
        );
    }
}

/// The vectors of 8 channels (from `j0`) of the tile's PX pixels, transposed (two pixels of
/// zeros) to a vector of pixels per channel, stored through the epilogue after the bias.
///
/// # Safety
/// As [`tile`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)] // inlined, it kept the accumulators on the stack in the tile's loop
unsafe fn store(r: [std::arch::x86_64::__m256; PX], e: &Epilogue, j0: usize) {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_ps();
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, zero);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, zero);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, zero);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, zero);
    let c = [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ];
    for (l, y) in c.into_iter().enumerate() {
        let j = j0 + l;
        if j < e.channels {
            let y = _mm256_add_ps(y, _mm256_broadcast_ss(&*e.bias.add(j)));
            finish8(y, e, j * e.stride, e.pixels);
        }
    }
}

/// Never called: [`covers`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile(_: [*const f32; PX], _: Padded, _: usize, _: *const V8, _: Epilogue) {
    unreachable!("the channel kernel runs on x86-64 only")
}

/// `out = relu?(conv(x) + bias + residual?)` for the call's batch, NCHW, into `dst` (a call
/// that [`runs`] says this module runs).
pub(super) fn forward(
    shape: &ConvShape,
    weights: &ChannelWeights,
    bias: &[f32],
    call: Call,
    dst: SyncPtr,
) {
    let Call {
        x,
        n,
        h,
        w,
        residual,
        relu,
        plane,
        hwc,
    } = call;
    debug_assert_eq!(plane, h * w, "planes closed up by the caller");
    debug_assert!(!hwc, "(C, h, w) output only");
    let (cin, cout, s, p) = (shape.cin, shape.cout, shape.stride, shape.pad);
    let (ho, wo) = shape.out_hw(h, w).expect("checked by the caller");
    let band = band_rows(shape, n, h, w).expect("checked by the caller");
    let bands = ho.div_ceil(band);
    let wp = w + 2 * p;
    let groups = cout.div_ceil(GROUP);
    let per_group = cin * K * K * CV;
    let pixels = ho * wo;
    (0..n * bands).into_par_iter().for_each(|t| {
        let (img, y0) = (t / bands, t % bands * band);
        let y1 = (y0 + band).min(ho);
        // Padded input rows y0·s .. (y1 − 1)·s + K.
        let rows = (y1 - 1 - y0) * s + K;
        let pad = Padded {
            wp,
            plane: rows * wp,
        };
        BAND.with(|b| {
            let buf = &mut *b.borrow_mut();
            buf.resize(cin * pad.plane, 0.0);
            let image = &x[img * cin * h * w..][..cin * h * w];
            for (d, src) in buf
                .chunks_exact_mut(pad.plane)
                .zip(image.chunks_exact(h * w))
            {
                for (r, row) in d.chunks_exact_mut(wp).enumerate() {
                    let Some(iy) = (y0 * s + r).checked_sub(p).filter(|&iy| iy < h) else {
                        row.fill(0.0);
                        continue;
                    };
                    row[..p].fill(0.0);
                    row[p..p + w].copy_from_slice(&src[iy * w..][..w]);
                    row[p + w..].fill(0.0);
                }
            }
            let (i0, i1) = (y0 * wo, y1 * wo);
            let res = residual.map_or(std::ptr::null(), <[f32]>::as_ptr);
            for g in 0..groups {
                let co0 = g * GROUP;
                for t0 in (i0..i1).step_by(PX) {
                    let count = PX.min(i1 - t0);
                    // Pixels past the band repeat its last one, whose results are not stored.
                    let bases = std::array::from_fn(|q| {
                        let i = t0 + q.min(count - 1);
                        let (y, x) = (i / wo - y0, i % wo);
                        buf[(y * s) * wp + x * s..].as_ptr()
                    });
                    let at = (img * cout + co0) * pixels + t0;
                    // SAFETY: every output pixel's K × K field lies inside the band, whose
                    // `cin` planes are `pad.plane` apart; the group's weights are `per_group`
                    // vectors from its first; channels co0.. of pixels t0 .. t0 + count of
                    // image img (and of the residual, of the output's shape) are the tile's,
                    // written by this task alone; the bias holds every channel's.
                    unsafe {
                        let e = Epilogue {
                            out: dst.get().add(at),
                            residual: if res.is_null() { res } else { res.add(at) },
                            bias: bias.as_ptr().add(co0),
                            stride: pixels,
                            channels: cout - co0,
                            pixels: count,
                            relu,
                        };
                        tile(bases, pad, cin, weights.w.as_ptr().add(g * per_group), e);
                    }
                }
            }
        });
    });
}
