//! A Winograd-style minimal filtering algorithm for the 3×3 stride-2, padding-1 layers, by
//! splitting the input into its even and odd samples.
//!
//! In one dimension, two outputs of a stride-2 3-tap filter `g` read five padded inputs
//! d0 … d4: y0 = g0·d0 + g1·d1 + g2·d2 and y1 = g0·d2 + g1·d3 + g2·d4. The even inputs (d0, d2,
//! d4) meet the taps (g0, g2) as a stride-1 2-tap filter, which Winograd's F(2, 2) computes with
//! 3 products; the odd ones (d1, d3) meet g1 alone, 2 products; 5 in all instead of 6:
//!
//! ```text
//! Bᵀ d = [d0 − d2, d2, d4 − d2, d1, d3],   G g = [g0, g0 + g2, g2, g1, g1],
//! y = Aᵀ (G g ⊙ Bᵀ d),   Aᵀ = [[1, 1, 0, 1, 0], [0, 1, 1, 0, 1]].
//! ```
//!
//! Every coefficient is 0 or ±1: the transforms only add and subtract. In two dimensions each
//! 2 × 2 block of outputs ("tile") is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` over the 5 × 5 input patch
//! `d` under it: 25 products per input channel instead of 36. Summed over input channels, they
//! are 25 matrix products `M_ξ = U_ξ · V_ξ` (cout × cin by cin × tiles) on the register tiles
//! of [`super::winograd`], with its task layout: a task takes a row of tiles of one image (or a
//! few rows laid end to end, on small maps), or a piece of a row where a whole row's products
//! would outgrow L2 (the `paper` stem's 256 tiles a row go in four pieces). Its input channels
//! go in passes whose transformed input stays in L2, each pass adding its products to the last
//! one's; then the output transform, with the bias, residual add and ReLU fused.
//!
//! Each task lays out one input channel's rows at a time, zero-padded and split into the four
//! column phases modulo 4: the five columns of tile `tx` are then `P0[tx], P1[tx], P2[tx],
//! P3[tx], P0[tx + 1]`, so eight neighbouring tiles are five contiguous loads per row.
//!
//! The tiling is shared with [`super::winograd4`]'s F(4×4, 3×3) for the stride-1 layers, whose
//! tile also reads four padded columns and rows and shares two more with the next (the six
//! columns of tile `tx` are `P0[tx] … P3[tx], P0[tx + 1], P1[tx + 1]`): a [`Scheme`] says how
//! many points a tile has and how its input and output are transformed.
//!
//! AVX2 + FMA only; elsewhere the direct kernel runs these layers.

use std::cell::RefCell;

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::winograd::store_pairs;
use super::winograd::{
    padded_channels, point_weights, products, rows_per_task, stride, PointWeights,
};
use super::{plane_len, whole_vectors, Call, ConvShape, Epilogue, PackedConv, SyncPtr, LANES};

/// Transform points per tile (5 × 5).
pub(super) const POINTS: usize = 25;

/// Transformed weights `U_ξ = (G g Gᵀ)_ξ` of a [`Scheme`], laid out as [`point_weights`] says.
#[derive(Debug)]
pub(super) struct MinimalWeights {
    u: Vec<f32>,
}

/// A minimal filtering algorithm on this module's tiles: each tile's input is four laid-out
/// columns (of every phase) and four laid-out rows wide, and `shared` more of each that it
/// shares with the next tile; its `points` (n × n) products become `out` × `out` outputs.
#[derive(Clone, Copy)]
pub(super) struct Scheme {
    pub points: usize,
    pub out: usize,
    pub shared: usize,
    /// `V = Bᵀ d B` of one input channel's tile row (as [`input_transform`]).
    pub input: unsafe fn(*const f32, usize, usize, usize, *mut f32),
    /// `Y = Aᵀ M A` of one tile row with the epilogue (as [`output_transform`]).
    #[allow(clippy::type_complexity)]
    pub output: unsafe fn(*const f32, usize, usize, usize, usize, usize, usize, Epilogue),
}

/// This module's own scheme: 3×3 stride 2 on even and odd samples, 2 × 2 outputs a tile.
pub(super) const STRIDE_2: Scheme = Scheme {
    points: POINTS,
    out: 2,
    shared: 1,
    input: input_transform,
    output: output_transform,
};

/// Whether this module runs `shape` on this CPU: 3×3 stride-2 layers with padding 1 and
/// enough channels that the products outweigh the transforms (which cost per input and per
/// output channel, the products per pair): cin·cout ≥ 16·(cin + cout). Against the direct
/// kernel, in calls interleaved one by one: `paper`'s 64 → 128 at 256² took 0.80–0.84 of its
/// time, 160 → 32 at 1024² 0.86–0.97, 32 → 64 at 512² 0.86–1.01, 128 → 256 at 128²
/// 0.94–1.01; `default`'s 24 → 32 at 160² (13.7 on the left of that rule) 0.91–1.00, its 24 →
/// 24 at 320² (12) 1.07–1.15.
pub(super) fn covers(shape: &ConvShape) -> bool {
    let (cin, cout) = (shape.cin, shape.cout);
    shape.kernel == 3
        && shape.stride == 2
        && shape.pad == 1
        && cin * cout >= 16 * (cin + cout)
        && super::winograd::avx2()
}

/// Tiles an image's output needs to run here rather than on [`super::channels`], where both
/// cover a call: between the two such layers of `default` that were measured, with one thread
/// and with two. Its 32 → 64 at 80² (400 tiles) took 0.88–0.90 of the channel kernel's time,
/// its 64 → 96 at 40² (100 tiles) 1.03–1.05.
pub(super) const OVER_CHANNELS_TILES: usize = 256;

/// Output tiles of one image of h × w.
pub(super) fn tiles(shape: &ConvShape, h: usize, w: usize) -> usize {
    shape
        .out_hw(h, w)
        .map_or(0, |(ho, wo)| ho.div_ceil(2) * wo.div_ceil(2))
}

/// `G g` of one 3-tap filter.
fn gt(g: [f32; 3]) -> [f32; 5] {
    [g[0], g[0] + g[2], g[2], g[1], g[1]]
}

impl MinimalWeights {
    /// The weights of `packed` (from the direct kernel's blocks) for [`STRIDE_2`].
    pub(super) fn new(packed: &PackedConv) -> Self {
        Self::transformed(packed, gt)
    }

    /// The weights of `packed` as `U = (G g) Gᵀ`, where `gt` is `G` times one 3-tap filter.
    pub(super) fn transformed<const N: usize>(
        packed: &PackedConv,
        gt: fn([f32; 3]) -> [f32; N],
    ) -> Self {
        let shape = packed.shape;
        let (cin, cout, blocks) = (shape.cin, shape.cout, &packed.blocks[..]);
        let coutp = padded_channels(blocks);
        let mut u = vec![0.0; N * N * coutp * cin];
        for &(c0, width) in blocks {
            let block = &packed.weights[c0 * cin * 9..][..width * cin * 9];
            for co in c0..(c0 + width).min(cout) {
                for ci in 0..cin {
                    let g = |t: usize| block[(ci * 9 + t) * width + co - c0];
                    // G g (N × 3), column by column, then (G g) Gᵀ row by row.
                    let cols: Vec<[f32; N]> =
                        (0..3).map(|c| gt([g(c), g(3 + c), g(6 + c)])).collect();
                    for i in 0..N {
                        let row = gt([cols[0][i], cols[1][i], cols[2][i]]);
                        for (j, v) in row.into_iter().enumerate() {
                            u[point_weights(i * N + j, coutp, cin, blocks, co, ci)] = v;
                        }
                    }
                }
            }
        }
        Self { u }
    }
}

/// One task's buffers, reused from task to task on a worker.
struct Buffers {
    /// The transformed input of a pass over input channels.
    v: Vec<f32>,
    /// The products.
    m: Vec<f32>,
    /// One input channel's laid-out rows.
    lay: Vec<f32>,
    /// One input row with its padding (see [`lay_out`]).
    row: Vec<f32>,
}

thread_local! {
    static BUFFERS: RefCell<Buffers> = const {
        RefCell::new(Buffers {
            v: Vec::new(),
            m: Vec::new(),
            lay: Vec::new(),
            row: Vec::new(),
        })
    };
}

/// Bytes of one task's products (25 × cout × its columns) up to which it takes whole rows of
/// tiles (more than one up to [`ROWS_BYTES`]); past it, a row goes in pieces.
const PRODUCT_BYTES: usize = 256 * 1024;

/// Bytes of one task's products up to which it takes more than one row of tiles, where
/// [`rows_per_task`] says so: L2. `default`'s 32 → 64 at 80² (20 tiles a row, 24 columns with
/// the last vector's padding) ran 0.86× the time with two rows a task (40 columns, 307 KiB) as
/// with the one that PRODUCT_BYTES allowed.
const ROWS_BYTES: usize = 512 * 1024;

/// Input channels ahead of the one being laid out whose rows are asked for (see [`prefetch`]).
const PREFETCH: usize = 2;

/// Bytes of the transformed input of one pass over input channels (25 × channels × columns):
/// the passes' products add up in the task's M, and each pass's V stays near L2 beside them
/// (the `paper` stem ran 0.90–0.94× the time with passes of 320 KiB as of 160, in five pairs).
const INPUT_BYTES: usize = 320 * 1024;

/// How a call's tiles are shared out: `rows` rows of tiles per task, or pieces of `columns`
/// tiles of one row (`pieces` of them a row); and `pass` input channels a pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Tasks {
    pub rows: usize,
    pub columns: usize,
    pub pieces: usize,
    pub pass: usize,
}

/// The tasks for `images` images of `th` rows of `tw` tiles of `points` products, with `cin`
/// input and `coutp` (padded) output channels, on `threads` threads.
pub(super) fn tasks(
    images: usize,
    (th, tw): (usize, usize),
    points: usize,
    cin: usize,
    coutp: usize,
    threads: usize,
) -> Tasks {
    let bytes = |channels: usize| points * channels * std::mem::size_of::<f32>();
    // At least a register tile's 16 columns: 128 → 256 at 128² ran 0.85× the time with 16
    // columns a task as with the 8 that PRODUCT_BYTES alone allows (each weight loaded for
    // one vector of products instead of two).
    let most = (PRODUCT_BYTES / bytes(coutp) / LANES * LANES).max(2 * LANES);
    let (rows, columns, pieces) = if whole_vectors(tw) <= most {
        let rows = rows_per_task(images, th, tw, bytes(coutp), ROWS_BYTES, threads);
        (rows, tw, 1)
    } else {
        let columns = whole_vectors(tw.div_ceil(tw.div_ceil(most)));
        (1, columns, tw.div_ceil(columns))
    };
    let passes = (bytes(cin) * stride(rows, columns)).div_ceil(INPUT_BYTES);
    Tasks {
        rows,
        columns,
        pieces,
        pass: cin.div_ceil(passes),
    }
}

/// `out = relu?(conv(x) + bias + residual?)` for `n` images (cin, h, w), by `scheme`, which
/// covers the layer (for [`STRIDE_2`]: `covers(shape)` holds).
pub(super) fn forward(
    packed: &PackedConv,
    scheme: Scheme,
    weights: &MinimalWeights,
    call: Call,
    dst: SyncPtr,
) {
    let Call {
        n,
        h,
        w,
        residual,
        relu,
        ..
    } = call;
    let shape = packed.shape;
    let (cin, cout) = (shape.cin, shape.cout);
    let (ho, wo) = shape.out_hw(h, w).expect("checked by the caller");
    let points = scheme.points;
    let (th, tw) = (ho.div_ceil(scheme.out), wo.div_ceil(scheme.out));
    let blocks = &packed.blocks;
    let coutp = padded_channels(blocks);
    let plan = tasks(
        n,
        (th, tw),
        points,
        cin,
        coutp,
        rayon::current_num_threads(),
    );
    // Columns of a task's buffers: its rows of tiles end to end, each transformed in whole
    // vectors (whose padding the next row overwrites), and the last row's padding.
    let stride = stride(plan.rows, plan.columns);
    let per_image = th.div_ceil(plan.rows) * plan.pieces;
    // Laid-out columns per phase: tile tx's last column is phase 0 of tile tx + 1.
    let cp = whole_vectors(plan.columns) + 1;
    (0..n * per_image).into_par_iter().for_each(|unit| {
        let (img, rest) = (unit / per_image, unit % per_image);
        let (ty0, tx0) = (
            rest / plan.pieces * plan.rows,
            rest % plan.pieces * plan.columns,
        );
        let mine = plan.rows.min(th - ty0);
        let width = plan.columns.min(tw - tx0);
        let columns = whole_vectors(mine * width);
        BUFFERS.with(|b| {
            let Buffers { v, m, lay, row } = &mut *b.borrow_mut();
            // The points' blocks of V and of M, each an odd number of cache lines long (a
            // multiple of 4 KiB apart, the output transform's 25 loads of a tile shared one L1
            // set: 64 → 128 at 256² ran 1.2× faster apart).
            let m_stride = plane_len(coutp * stride);
            v.resize(points * plane_len(plan.pass * stride), 0.0);
            m.resize(points * m_stride, 0.0);
            lay.resize((4 * mine + scheme.shared) * 4 * cp, 0.0);
            for c0 in (0..cin).step_by(plan.pass) {
                let pass = c0..(c0 + plan.pass).min(cin);
                let xi_stride = plane_len(pass.len() * stride);
                for ci in pass.clone() {
                    let plane = |c: usize| call.channel(cin, img, c);
                    if ci + PREFETCH < cin {
                        prefetch(
                            plane(ci + PREFETCH),
                            h,
                            w,
                            4 * ty0..4 * (ty0 + mine) + scheme.shared,
                            tx0,
                            cp,
                        );
                    }
                    lay_out(plane(ci), (h, w), 4 * ty0, tx0, cp, lay, row);
                    // In order: each row overwrites the padding of the one before.
                    for r in 0..mine {
                        // SAFETY: lay holds rows 4r .. 4r + 3 + shared of 4 phases of cp
                        // columns, cp ≥ whole_vectors(width) + 1; v holds points × pass ×
                        // stride floats, and row r's columns r·width .. r·width +
                        // whole_vectors(width) ≤ stride.
                        unsafe {
                            (scheme.input)(
                                lay.as_ptr().add(4 * r * 4 * cp),
                                cp,
                                whole_vectors(width),
                                xi_stride,
                                v.as_mut_ptr().add((ci - c0) * stride + r * width),
                            );
                        }
                    }
                }
                for xi in 0..points {
                    let u = PointWeights {
                        // SAFETY: point ξ's coutp × cin weights.
                        u: unsafe { weights.u.as_ptr().add(xi * coutp * cin) },
                        cin,
                        blocks,
                    };
                    // SAFETY: v holds the pass's points × pass × stride floats, m points ×
                    // coutp × stride; columns ≤ stride is a multiple of 8. The first pass
                    // stores, the others add.
                    unsafe {
                        products(
                            u,
                            pass.clone(),
                            v.as_ptr().add(xi * xi_stride),
                            columns,
                            stride,
                            m.as_mut_ptr().add(xi * m_stride),
                            c0 > 0,
                        );
                    }
                }
            }
            // SAFETY: image img's output (and residual) planes; this task writes only
            // output rows out·ty0 .. out·(ty0 + mine), columns out·tx0 .. out·(tx0 + width).
            let e =
                unsafe { Epilogue::image(dst, residual, img, (cout, ho, wo), &packed.bias, relu) };
            for r in 0..mine {
                // SAFETY: row r's products are columns r·width .. of every ξ's block of m,
                // whole vectors of them within stride; the epilogue covers the image.
                unsafe {
                    (scheme.output)(
                        m.as_ptr().add(r * width),
                        m_stride,
                        stride,
                        tx0,
                        width,
                        ty0 + r,
                        ho,
                        e,
                    );
                }
            }
        });
    });
}

/// Padded rows `row0 .. row0 + rows` of one input channel `src` (h × w) into `lay` (`rows`
/// rows of 4 phases of `cp` columns, cp − 1 a multiple of 8): column j of phase q holds padded
/// column 4·(tx0 + j) + q, input column 4·(tx0 + j) + q − 1, zero outside the input, for j <
/// cp − 1, and of the last column only phases 0 and 1 (the fifth and sixth columns of the tile
/// before it; the other phases' are left as they were). Each row is first copied into `padded`
/// with its zeros around it, so that every eight tiles' columns are one 4 × 8 transpose (the
/// columns past a row's ends had gone one value at a time: on `default`'s 80² map, 17 of a
/// phase's 25).
fn lay_out(
    src: &[f32],
    (h, w): (usize, usize),
    row0: usize,
    tx0: usize,
    cp: usize,
    lay: &mut [f32],
    padded: &mut Vec<f32>,
) {
    let tp = cp - 1;
    debug_assert_eq!(tp % LANES, 0);
    // Padded columns c0 .. c0 + 4·tp + 2; input column ix lands at ix + 1 − c0.
    let len = 4 * tp + 2;
    padded.resize(len, 0.0);
    let c0 = 4 * tx0;
    let first = c0.saturating_sub(1); // first input column in reach
    let last = (c0 + len - 1).min(w); // one past the last
    let at = first + 1 - c0; // where input column `first` lands
    let inside = last.saturating_sub(first);
    #[cfg(target_arch = "x86_64")]
    let avx2 = super::winograd::avx2();
    for (r, out) in lay.chunks_exact_mut(4 * cp).enumerate() {
        let Some(iy) = (row0 + r).checked_sub(1).filter(|&iy| iy < h) else {
            out.fill(0.0);
            continue;
        };
        padded[..at].fill(0.0);
        if inside > 0 {
            padded[at..at + inside].copy_from_slice(&src[iy * w + first..][..inside]);
        }
        padded[at + inside..].fill(0.0);
        let (p0, rest) = out.split_at_mut(cp);
        let (p1, rest) = rest.split_at_mut(cp);
        let (p2, p3) = rest.split_at_mut(cp);
        p0[tp] = padded[4 * tp];
        p1[tp] = padded[4 * tp + 1];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: padded holds 4·tp floats and more, each phase tp, a multiple of 8.
            unsafe { deinterleave_row(padded.as_ptr(), [p0, p1, p2, p3], tp) };
            continue;
        }
        for k in 0..tp {
            for (q, p) in [&mut *p0, &mut *p1, &mut *p2, &mut *p3]
                .into_iter()
                .enumerate()
            {
                p[k] = padded[4 * k + q];
            }
        }
    }
}

/// `out[q][k] = src[4k + q]` for k < tp, q < 4, eight tiles' columns at a time.
///
/// # Safety
/// `src` holds 4·tp floats, each `out[q]` tp; tp is a multiple of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn deinterleave_row(src: *const f32, out: [&mut [f32]; 4], tp: usize) {
    let [p0, p1, p2, p3] = out;
    for j in (0..tp).step_by(LANES) {
        deinterleave4(
            src.add(4 * j),
            [
                p0.as_mut_ptr().add(j),
                p1.as_mut_ptr().add(j),
                p2.as_mut_ptr().add(j),
                p3.as_mut_ptr().add(j),
            ],
        );
    }
}

/// Ask for the padded rows `rows` of one input channel `src` (h × w), the columns a task lays
/// out (tiles tx0 .., `cp` of them), to be brought in ([`crate::lanes::prefetch`]). A task's
/// rows of one channel are short pieces of rows far apart (the stem's: 5 of 1 KiB, 4 MiB
/// apart), which the hardware prefetchers do not follow from channel to channel: `paper`'s stem
/// ran 1.05×, its 64 → 128 1.08× faster with the channel two ahead asked for (into L2 then;
/// into L1, as now, the stem, its 64 → 128 and `default`'s 32 → 64 ran level with that).
fn prefetch(src: &[f32], h: usize, w: usize, rows: std::ops::Range<usize>, tx0: usize, cp: usize) {
    let columns = (4 * tx0).saturating_sub(1).min(w)..(4 * (tx0 + cp)).min(w);
    for r in rows {
        if let Some(iy) = r.checked_sub(1).filter(|&iy| iy < h) {
            crate::lanes::prefetch(&src[iy * w + columns.start..iy * w + columns.end]);
        }
    }
}

/// `out[q][k] = src[4k + q]` for k < 8, q < 4.
///
/// # Safety
/// `src` holds 32 floats; each `out[q]` has room for 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn deinterleave4(src: *const f32, out: [*mut f32; 4]) {
    use std::arch::x86_64::*;
    let v = |i: usize| _mm256_loadu_ps(src.add(i * LANES));
    let (v0, v1, v2, v3) = (v(0), v(1), v(2), v(3));
    // Within each 128-bit half, a 4 × 4 transpose: tiles (0, 2, 4, 6 | 1, 3, 5, 7).
    let t0 = _mm256_unpacklo_ps(v0, v1);
    let t1 = _mm256_unpackhi_ps(v0, v1);
    let t2 = _mm256_unpacklo_ps(v2, v3);
    let t3 = _mm256_unpackhi_ps(v2, v3);
    let q = [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ];
    // Back to tiles 0 .. 7.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    for (o, q) in out.into_iter().zip(q) {
        _mm256_storeu_ps(o, _mm256_permutevar8x32_ps(q, order));
    }
}

/// `V[ξ][tx] = (Bᵀ d B)_ξ` of one input channel for the tiles of one tile row, eight at a
/// time (`tp` of them, whole vectors), with Bᵀ d = [d0 − d2, d2, d4 − d2, d1, d3]; `V[ξ]` is
/// `xi_stride` floats after `V[ξ − 1]`.
///
/// # Safety
/// `lay` addresses the first of five laid-out rows of 4 phases of `cp` ≥ tp + 1 columns; `v`
/// holds 24 × xi_stride + tp floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_transform(lay: *const f32, cp: usize, tp: usize, xi_stride: usize, v: *mut f32) {
    use std::arch::x86_64::*;
    let row = |i: usize| lay.add(i * 4 * cp);
    for tv in (0..tp).step_by(LANES) {
        // d(i, c): column c of the five of each tile, in row i.
        let d = |i: usize, c: usize| {
            let r = row(i);
            if c < 4 {
                _mm256_loadu_ps(r.add(c * cp + tv))
            } else {
                _mm256_loadu_ps(r.add(tv + 1))
            }
        };
        for t in 0..5 {
            // Row transform of column t: a(i) = (d_i Bᵀ)_t.
            let a = |i: usize| match t {
                0 => _mm256_sub_ps(d(i, 0), d(i, 2)),
                1 => d(i, 2),
                2 => _mm256_sub_ps(d(i, 4), d(i, 2)),
                3 => d(i, 1),
                _ => d(i, 3),
            };
            let (a0, a1, a2, a3, a4) = (a(0), a(1), a(2), a(3), a(4));
            // Column transform: Bᵀ a.
            let col = [_mm256_sub_ps(a0, a2), a2, _mm256_sub_ps(a4, a2), a1, a3];
            for (s, c) in col.into_iter().enumerate() {
                _mm256_storeu_ps(v.add((s * 5 + t) * xi_stride + tv), c);
            }
        }
    }
}

/// `Y = Aᵀ M A` per tile of tile row `ty`, columns `tx0 .. tx0 + width`, then bias, residual
/// and ReLU; writes output rows 2·ty and 2·ty + 1 (the second only if it exists) of every
/// channel, at columns 2·tx0 .. 2·(tx0 + width) within the output's width.
///
/// # Safety
/// `m` holds 25 blocks of `xi_stride` floats, each (coutp × tp) with tp ≥ width rounded up to
/// whole vectors (the row's tiles start at `m`); the epilogue addresses one image's output (and
/// residual) planes of `e.stride` = ho·wo floats each, `e.pixels` = wo wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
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
    for co in 0..e.channels {
        let bias = _mm256_broadcast_ss(&*e.bias.add(co));
        for tv in (0..width).step_by(LANES) {
            let at = |xi: usize| _mm256_loadu_ps(m.add(xi * xi_stride + co * tp + tv));
            // Aᵀ M: two rows of five.
            let s: [[__m256; 5]; 2] = [
                std::array::from_fn(|j| _mm256_add_ps(_mm256_add_ps(at(j), at(5 + j)), at(15 + j))),
                std::array::from_fn(|j| {
                    _mm256_add_ps(_mm256_add_ps(at(5 + j), at(10 + j)), at(20 + j))
                }),
            ];
            // (Aᵀ M) A: two columns per row; tile k's outputs are columns 2k and 2k + 1.
            let x0 = 2 * (tx0 + tv);
            let valid = (wo - x0).min(2 * (width - tv)).min(2 * LANES);
            for (a, sa) in s.iter().enumerate() {
                let y = 2 * ty + a;
                if y >= ho {
                    break;
                }
                let left = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(sa[0], sa[1]), sa[3]), bias);
                let right = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(sa[1], sa[2]), sa[4]), bias);
                store_pairs(left, right, &e, co * e.stride + y * wo + x0, valid);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn input_transform(_: *const f32, _: usize, _: usize, _: usize, _: *mut f32) {
    unreachable!("covers() is false off x86_64")
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn output_transform(
    _: *const f32,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: Epilogue,
) {
    unreachable!("covers() is false off x86_64")
}
