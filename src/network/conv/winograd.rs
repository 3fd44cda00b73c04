//! Winograd F(2×2, 3×3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks",
//! 2016) for the 3×3, stride-1, padding-1 layers, which carry most of the network's FLOPs.
//!
//! Each 2 × 2 block of outputs ("tile") is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`, where `d` is the 4 × 4
//! input patch under it and `g` the 3 × 3 kernel: 16 products per input channel instead of 36.
//! Summed over input channels, the 16 products become 16 independent matrix products
//! `M_ξ = U_ξ · V_ξ` (cout × cin by cin × tiles), which run on the register tiles of the direct
//! kernel (6 or 4 output channels × 16 pixels), in its blocks of output channels. One task transforms a row of tiles of one image (or a few, laid end
//! to end, on small maps), multiplies and transforms back, so that its buffers stay within reach
//! of L2; bias, residual add and ReLU are fused into the output transform.
//!
//! The input is laid out by the stride-2 preparation of the direct kernel (zero-padded rows,
//! even and odd columns apart): the four columns of tile `tx` are then `E[tx], O[tx], E[tx+1],
//! O[tx+1]`, so eight neighbouring tiles are four contiguous loads per row.
//!
//! AVX2 + FMA only; elsewhere the direct kernel runs these layers.

use std::cell::RefCell;

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::finish8;
use super::{
    plane_len, prepare, whole_vectors, Call, ConvShape, Epilogue, PackedConv, Prep, SyncPtr, LANES,
    NJ, NJ_NARROW,
};

/// Transformed weights `U_ξ = (G g Gᵀ)_ξ`, laid out `[ξ][block][cin][width]` over the direct
/// kernel's blocks of output channels (6 and 4 wide, the last zero-padded), the layout of the
/// register tile's broadcasts: see [`point_weights`].
#[derive(Debug)]
pub(super) struct WinogradWeights {
    u: Vec<f32>,
}

/// Whether this module runs `shape` on this CPU.
pub(super) fn covers(shape: &ConvShape) -> bool {
    shape.kernel == 3 && shape.stride == 1 && shape.pad == 1 && avx2()
}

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

impl WinogradWeights {
    /// `weight`: (cout, cin, 3, 3) row-major; `blocks`: the layer's blocks of output channels.
    pub(super) fn new(shape: &ConvShape, weight: &[f32], blocks: &[(usize, usize)]) -> Self {
        let (cin, cout) = (shape.cin, shape.cout);
        let coutp = padded_channels(blocks);
        let mut u = vec![0.0; 16 * coutp * cin];
        // G = [[1, 0, 0], [½, ½, ½], [½, −½, ½], [0, 0, 1]].
        let gt = |g: [f32; 3]| {
            [
                g[0],
                0.5 * (g[0] + g[1] + g[2]),
                0.5 * (g[0] - g[1] + g[2]),
                g[2],
            ]
        };
        #[allow(clippy::needless_range_loop)] // i indexes the three columns together
        for co in 0..cout {
            for ci in 0..cin {
                let g = &weight[(co * cin + ci) * 9..][..9];
                // G g (4 × 3), column by column, then (G g) Gᵀ row by row.
                let cols: Vec<[f32; 4]> = (0..3).map(|c| gt([g[c], g[3 + c], g[6 + c]])).collect();
                for i in 0..4 {
                    let row = gt([cols[0][i], cols[1][i], cols[2][i]]);
                    for (j, v) in row.into_iter().enumerate() {
                        u[point_weights(i * 4 + j, coutp, cin, blocks, co, ci)] = v;
                    }
                }
            }
        }
        Self { u }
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

thread_local! {
    /// One task's transformed input and products, reused from task to task on a worker.
    static TILES: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// Bytes of one task's transformed input and products (16 × (cin + cout) × its [`stride`]) up
/// to which it may take more than one row of tiles. Twice L2 (512 KiB here): 96 → 96 at 20² ran
/// 0.27 ms with five rows a task (688 KiB), 0.29 with three (384 KiB) and 0.32 with one.
pub(super) const TASK_BYTES: usize = 1024 * 1024;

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

/// `out = relu?(conv(x) + bias + residual?)` for `n` images (cin, h, w); `covers(shape)` holds.
pub(super) fn forward(
    packed: &PackedConv,
    wino: &WinogradWeights,
    call: Call,
    dst: SyncPtr,
    scratch: &mut Vec<f32>,
) {
    let Call {
        x,
        n,
        h,
        w,
        residual,
        relu,
        plane,
    } = call;
    debug_assert_eq!(plane, h * w, "planes closed up by the caller");
    let shape = packed.shape;
    let (cin, cout) = (shape.cin, shape.cout);
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    // Tiles per row, padded to whole vectors; the prepared phases carry one more column.
    let tp = whole_vectors(tw);
    let wq = tp + 1;
    let rows = 2 * th + 2;
    let plane = plane_len(rows * wq);
    let prep = Prep {
        wq,
        plane,
        image: cin * 2 * plane,
        row_step: 2,
        direct: false,
    };
    let layout = ConvShape { stride: 2, ..shape };
    scratch.resize(n * prep.image, 0.0);
    for (img, dst) in scratch.chunks_mut(prep.image).enumerate() {
        prepare(
            &layout,
            &x[img * cin * h * w..][..cin * h * w],
            h,
            w,
            prep,
            dst,
        );
    }
    let src: &[f32] = scratch;
    let blocks = &packed.blocks;
    let coutp = padded_channels(blocks);
    // A task's rows of tiles lie end to end in its buffers: row r's tiles at columns r·tw ..,
    // each row transformed in whole vectors, whose padding the next row overwrites. `stride`
    // columns hold the last row's padding too.
    let column_bytes = 16 * (cin + coutp) * std::mem::size_of::<f32>();
    let threads = rayon::current_num_threads();
    let task_rows = rows_per_task(n, th, tw, column_bytes, TASK_BYTES, threads);
    let stride = stride(task_rows, tw);
    let tasks = th.div_ceil(task_rows);
    (0..n * tasks).into_par_iter().for_each(|unit| {
        let (img, ty0) = (unit / tasks, unit % tasks * task_rows);
        let mine = task_rows.min(th - ty0);
        let columns = whole_vectors(mine * tw);
        TILES.with(|t| {
            let (v, m) = &mut *t.borrow_mut();
            // The 16 points' blocks of V and of M, each an odd number of cache lines long: a
            // multiple of 4 KiB apart, the output transform's 16 loads of a tile shared one L1
            // set (64 → 64 at 256² ran 1.12× faster apart, 128 → 128 at 128² 1.07×).
            let (vx, mx) = (plane_len(cin * stride), plane_len(coutp * stride));
            v.resize(16 * vx, 0.0);
            m.resize(16 * mx, 0.0);
            // SAFETY: image img's output (and residual) planes; this task writes only rows
            // 2·ty0 .. 2·(ty0 + mine) of them.
            let e =
                unsafe { Epilogue::image(dst, residual, img, (cout, h, w), &packed.bias, relu) };
            // SAFETY: the prepared image has rows 2·ty .. 2·ty + 3 of every tile row ty < th,
            // with wq = tp + 1 columns per phase; row r's transform writes columns
            // r·tw .. r·tw + tp ≤ stride of v, and its output transform reads as many of m;
            // v and m hold 16 blocks of vx ≥ cin × stride and of mx ≥ coutp × stride floats
            // (columns ≤ stride);
            // wino.u holds 16 × coutp × cin.
            unsafe {
                // In order: each row overwrites the padding of the one before.
                for r in 0..mine {
                    let base = src.as_ptr().add(img * prep.image + 2 * (ty0 + r) * wq);
                    input_transform(base, prep, cin, tp, stride, vx, v.as_mut_ptr().add(r * tw));
                }
                for xi in 0..16 {
                    let weights = PointWeights {
                        u: wino.u.as_ptr().add(xi * coutp * cin),
                        cin,
                        blocks,
                    };
                    let m = m.as_mut_ptr().add(xi * mx);
                    products(
                        weights,
                        0..cin,
                        v.as_ptr().add(xi * vx),
                        columns,
                        stride,
                        m,
                        false,
                    );
                }
                for r in 0..mine {
                    let m = m.as_ptr().add(r * tw);
                    output_transform(m, mx, stride, tw, ty0 + r, h, e);
                }
            }
        });
    });
}

/// `V[ξ][ci][tx] = (Bᵀ d B)_ξ` for the tiles of one tile row, eight at a time (tp of them,
/// the last vector's past the row's end), with
/// Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]]; `V[ξ][ci]` is a row of
/// `stride` floats, `V[ξ]` `vx` floats after `V[ξ − 1]`.
///
/// # Safety
/// `base` addresses the first of four prepared rows of channel 0 (as `prep`); `v` holds
/// 15 × vx + (cin − 1) × stride + tp floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)] // j indexes the four rows' columns together
unsafe fn input_transform(
    base: *const f32,
    prep: Prep,
    cin: usize,
    tp: usize,
    stride: usize,
    vx: usize,
    v: *mut f32,
) {
    use std::arch::x86_64::*;
    for ci in 0..cin {
        let even = base.add(ci * 2 * prep.plane);
        let odd = even.add(prep.plane);
        for tv in (0..tp).step_by(LANES) {
            // Row transform: a[r] = d[r] B for each of the four rows.
            let mut a = [[_mm256_setzero_ps(); 4]; 4];
            for (r, ar) in a.iter_mut().enumerate() {
                let e0 = _mm256_loadu_ps(even.add(r * prep.wq + tv));
                let o0 = _mm256_loadu_ps(odd.add(r * prep.wq + tv));
                let e1 = _mm256_loadu_ps(even.add(r * prep.wq + tv + 1));
                let o1 = _mm256_loadu_ps(odd.add(r * prep.wq + tv + 1));
                *ar = [
                    _mm256_sub_ps(e0, e1),
                    _mm256_add_ps(o0, e1),
                    _mm256_sub_ps(e1, o0),
                    _mm256_sub_ps(o0, o1),
                ];
            }
            // Column transform: Bᵀ a.
            for j in 0..4 {
                let col = [
                    _mm256_sub_ps(a[0][j], a[2][j]),
                    _mm256_add_ps(a[1][j], a[2][j]),
                    _mm256_sub_ps(a[2][j], a[1][j]),
                    _mm256_sub_ps(a[1][j], a[3][j]),
                ];
                for (i, c) in col.into_iter().enumerate() {
                    _mm256_storeu_ps(v.add((i * 4 + j) * vx + ci * stride + tv), c);
                }
            }
        }
    }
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

/// `Y = Aᵀ M A` per tile, with Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]], then bias, residual and
/// ReLU; writes output rows 2·ty and 2·ty + 1 (the second only if it exists) of every channel.
///
/// # Safety
/// `m` holds 16 blocks of `xi_stride` floats, each (coutp × tp), tp ≥ tw rounded up to whole
/// vectors (the row's tiles start at `m`, those of later rows may follow); the epilogue
/// addresses one image's output (and residual) planes of `e.stride` = h·w floats each,
/// `e.pixels` = w wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)]
unsafe fn output_transform(
    m: *const f32,
    xi_stride: usize,
    tp: usize,
    tw: usize,
    ty: usize,
    h: usize,
    e: Epilogue,
) {
    use std::arch::x86_64::*;
    let w = e.pixels;
    let zero = _mm256_setzero_ps();
    for co in 0..e.channels {
        let bias = _mm256_broadcast_ss(&*e.bias.add(co));
        for tv in (0..tw).step_by(LANES) {
            let at = |xi: usize| _mm256_loadu_ps(m.add(xi * xi_stride + co * tp + tv));
            // Aᵀ M: two rows of four.
            let mut s = [[zero; 4]; 2];
            for j in 0..4 {
                let (m0, m1, m2, m3) = (at(j), at(4 + j), at(8 + j), at(12 + j));
                s[0][j] = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
                s[1][j] = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
            }
            // (Aᵀ M) A: two columns per row; tile k's outputs are columns 2k and 2k + 1.
            let x0 = 2 * tv;
            let valid = (w - x0).min(2 * LANES);
            for (a, sa) in s.iter().enumerate() {
                let y = 2 * ty + a;
                if y >= h {
                    break;
                }
                let left = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(sa[0], sa[1]), sa[2]), bias);
                let right = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(sa[1], sa[2]), sa[3]), bias);
                store_pairs(left, right, &e, co * e.stride + y * w + x0, valid);
            }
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
    for (k, out) in halves.into_iter().enumerate() {
        let first = k * LANES;
        if first >= valid {
            break;
        }
        finish8(out, e, at + first, (valid - first).min(LANES));
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn input_transform(
    _: *const f32,
    _: Prep,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: *mut f32,
) {
    unreachable!("covers() is false off x86_64")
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

#[cfg(not(target_arch = "x86_64"))]
unsafe fn output_transform(
    _: *const f32,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: Epilogue,
) {
    unreachable!("covers() is false off x86_64")
}
