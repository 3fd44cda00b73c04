//! BEV input: each sweep is voxelized by reversed trilinear interpolation (every point spreads
//! weight over the 8 voxel centres around it, weights summing to 1 inside the grid); the height
//! bins become channels, and the sweeps are stacked along the channels, newest first:
//! channel `t * Z + z` holds height bin `z` of sweep `t`, and pixel `(row, col)` is the cell at
//! `y = y_min + (row + ½)·v`, `x = x_min + (col + ½)·v`.
//!
//! A stream keeps its input in a [`Bev`], which records the pieces of grid rows each fill
//! writes, so that the next fill zeroes only those: a Sim4D sweep's points reach 4.5 % of a
//! `default` grid's voxels, and 15 % of its rows' 32-float pieces. A `Bev` also leaves
//! [`PLANE_PAD`] floats between its planes, which the network reads as they lie.

use rayon::prelude::*;

use crate::config::ModelConfig;
use crate::interp::grid_coord;
#[cfg(target_arch = "x86_64")]
use crate::interp::grid_coord8;
#[cfg(target_arch = "x86_64")]
use crate::lanes::xyz8;
use crate::sweep::Pose;

/// Number of floats of the BEV input of `cfg`.
pub fn input_len(cfg: &ModelConfig) -> usize {
    cfg.input_channels() * cfg.grid_h() * cfg.grid_w()
}

/// [`axis_weights`] for a coordinate of a point inside the region (u ≥ −½), without branches:
/// the same indices and weights, except that an index outside `0..n` comes back clamped into
/// it with weight 0 (so adding it changes nothing).
#[inline(always)]
fn inside_weights(u: f32, n: usize) -> [(usize, f32); 2] {
    // u + 1 > 0, so truncation is the floor.
    let i0 = (u + 1.0) as i32 - 1;
    let f = u - i0 as f32;
    let last = n as i32 - 1;
    let w0 = if i0 >= 0 { 1.0 - f } else { 0.0 };
    let w1 = if i0 < last { f } else { 0.0 };
    [(i0.max(0) as usize, w0), ((i0 + 1).min(last) as usize, w1)]
}

/// Floats per piece of a grid row whose writing a fill records (a power of two: the vector
/// loop finds a cell's piece by a shift).
const PIECE: usize = 32;
const _: () = assert!(PIECE.is_power_of_two());

/// Pieces of [`PIECE`] floats per grid row of `w` cells (the last one may be shorter).
fn pieces_per_row(w: usize) -> usize {
    w.div_ceil(PIECE)
}

/// Number of row pieces of the BEV input of `cfg`.
fn pieces_len(cfg: &ModelConfig) -> usize {
    cfg.input_channels() * cfg.grid_h() * pieces_per_row(cfg.grid_w())
}

/// Floats a [`Bev`] leaves between one H × W plane and the next (one cache line): planes a
/// multiple of 4 KiB apart (`default`'s are 400 KiB, `paper`'s 4 MiB) made a point's adds into
/// its two height bins wait on each other, the load of the upper bin's pair held behind the
/// store to the lower one at the same address modulo 4 KiB. Fills of a Sim4D `rare` sequence's
/// frames took 3.11–3.26 ms against 3.68–3.72 with the planes back to back (medians of 90, four
/// alternating runs of each, a scratch bench).
pub const PLANE_PAD: usize = 16;

/// Where a splat writes one sweep: its Z planes of H × W, `plane` floats apart, and its row-piece
/// marks (Z×H×[`pieces_per_row`]). A splat that adds into cells x and x + 1 of a row marks the
/// piece holding x; zeroing a marked piece also zeroes the first cell after it, so that every
/// cell a fill wrote lies in a marked piece or just past one.
#[derive(Clone, Copy)]
struct Dst {
    out: *mut f32,
    marks: *mut u8,
    plane: usize,
}

/// Splat one sweep's points, moved into the newest sensor frame by `to_newest` (the top three
/// rows of the transform; `None` for none), into `dst`, writing and marking only grid rows
/// `rows` (so that tasks on disjoint row bands can share the block).
///
/// # Safety
/// `dst` must point to a sweep's block and its marks, which no other task writes in rows
/// `rows`.
unsafe fn splat_band(
    cfg: &ModelConfig,
    points: &[[f32; 3]],
    to_newest: Option<&[[f32; 4]; 3]>,
    dst: Dst,
    rows: std::ops::Range<usize>,
) {
    // (The vector loop adds pairs of neighbouring columns; a valid grid is at least 16 wide.)
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && cfg.grid_w() >= 2 {
        let whole = points.len() / 8 * 8;
        // SAFETY: the CPU has AVX2; the caller's promise is passed on. The points go in their
        // order: the blocks of 8, then the rest.
        unsafe {
            splat_band_avx2(cfg, &points[..whole], to_newest, dst, rows.clone());
            splat_band_scalar(cfg, &points[whole..], to_newest, dst, rows);
        }
        return;
    }
    // SAFETY: the caller's promise.
    unsafe { splat_band_scalar(cfg, points, to_newest, dst, rows) }
}

/// [`splat_band`] for a whole number of blocks of 8 points: the transform, the region test
/// and every corner's index and weight for 8 points at a time in AVX2 registers, then the adds
/// point by point in order, the two x corners of a row as one add of two floats (a Sim4D
/// sweep's 125k points three times: 3.33–3.59 ms a call against 3.46–3.71 with one add a
/// corner, medians of 200 calls in seven alternating runs). The same
/// operations in the same order as [`splat_band_scalar`] (no FMA), so the same sums to the
/// last bit.
///
/// # Safety
/// As [`splat_band`], on a CPU with AVX2, with `points.len()` a multiple of 8 and a grid at
/// least 2 cells wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn splat_band_avx2(
    cfg: &ModelConfig,
    points: &[[f32; 3]],
    to_newest: Option<&[[f32; 4]; 3]>,
    dst: Dst,
    rows: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
    let (v, vz) = (cfg.voxel_size, cfg.z_step());
    let all_rows = rows == (0..h);
    let roi = &cfg.roi;
    let set = |x: f32| _mm256_set1_ps(x);
    // `grid_coord` and `inside_weights` in 8 lanes: the corner indices (clamped) and weights.
    let axis = |p: __m256, origin: f32, cell: f32, n: usize| {
        let u = grid_coord8(p, origin, cell);
        // u + 1 > 0 inside the region, so truncation is the floor.
        let i0 = _mm256_sub_epi32(
            _mm256_cvttps_epi32(_mm256_add_ps(u, set(1.0))),
            _mm256_set1_epi32(1),
        );
        let f = _mm256_sub_ps(u, _mm256_cvtepi32_ps(i0));
        let last = _mm256_set1_epi32(n as i32 - 1);
        let zero = _mm256_setzero_ps();
        // i0 ≥ 0 ⇔ i0 > −1; i0 < last ⇔ last > i0.
        let ok0 = _mm256_castsi256_ps(_mm256_cmpgt_epi32(i0, _mm256_set1_epi32(-1)));
        let ok1 = _mm256_castsi256_ps(_mm256_cmpgt_epi32(last, i0));
        let w0 = _mm256_blendv_ps(zero, _mm256_sub_ps(set(1.0), f), ok0);
        let w1 = _mm256_blendv_ps(zero, f, ok1);
        let idx0 = _mm256_max_epi32(i0, _mm256_setzero_si256());
        let idx1 = _mm256_min_epi32(_mm256_add_epi32(i0, _mm256_set1_epi32(1)), last);
        ([idx0, idx1], [w0, w1])
    };
    let transform = |m: &[f32; 4], x: __m256, y: __m256, zz: __m256| {
        _mm256_add_ps(
            _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(set(m[0]), x), _mm256_mul_ps(set(m[1]), y)),
                _mm256_mul_ps(set(m[2]), zz),
            ),
            set(m[3]),
        )
    };
    let in_range = |p: __m256, r: [f32; 2]| {
        _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_GE_OQ>(p, set(r[0])),
            _mm256_cmp_ps::<_CMP_LT_OQ>(p, set(r[1])),
        )
    };
    let (hh, ww) = (_mm256_set1_epi32(h as i32), _mm256_set1_epi32(w as i32));
    let plane = _mm256_set1_epi32(dst.plane as i32);
    let per_row = _mm256_set1_epi32(pieces_per_row(w) as i32);
    // The scalar loop's early band test: a point reaches rows ⌊u⌋ and ⌊u⌋ + 1 only.
    let band = [rows.start as f32 - 1.0, rows.end as f32];
    for block in points.chunks_exact(8) {
        let [qx, qy, qz] = xyz8(block.try_into().expect("a block of 8"));
        let py = to_newest.map_or(qy, |m| transform(&m[1], qx, qy, qz));
        // A block with no point near this task's band (half the blocks of a sweep shared by
        // two tasks, the points coming in scan order) is passed over before the rest of its
        // transform; the exact test per corner row follows.
        if !all_rows && _mm256_movemask_ps(in_range(grid_coord8(py, roi.y[0], v), band)) == 0 {
            continue;
        }
        let (px, pz) = match to_newest {
            Some(m) => (transform(&m[0], qx, qy, qz), transform(&m[2], qx, qy, qz)),
            None => (qx, qz),
        };
        let inside = _mm256_and_ps(
            _mm256_and_ps(in_range(px, roi.x), in_range(py, roi.y)),
            in_range(pz, roi.z),
        );
        let mask = _mm256_movemask_ps(inside);
        if mask == 0 {
            continue;
        }
        let (xi, xw) = axis(px, roi.x[0], v, w);
        let (yi, yw) = axis(py, roi.y[0], v, h);
        let (zi, zw) = axis(pz, roi.z[0], vz, z);
        // The two x corners as one pair of neighbouring cells from `x0`: where a point's x
        // corners are clamped onto one cell (its first or last column), the pair is the
        // column and its neighbour inside the row, the weights swapped so that the clamped
        // corner's weight (0) goes to the neighbour; adding it changes nothing.
        let edge = _mm256_castsi256_ps(_mm256_cmpeq_epi32(xi[0], xi[1]));
        let x0 = _mm256_min_epi32(xi[0], _mm256_set1_epi32(w as i32 - 2));
        let xw = [
            _mm256_blendv_ps(xw[0], xw[1], edge),
            _mm256_blendv_ps(xw[1], xw[0], edge),
        ];
        // Pair p = (y, z) bits, the scalar loop's order of corners: index zi·plane + yi·w + x0
        // and the weights (wz·wy)·wx of both x corners, side by side (lanes 0, 1, 4, 5 from
        // the first 8 floats, 2, 3, 6, 7 from the next).
        let mut index = [[0i32; 8]; 4];
        let mut piece = [[0i32; 8]; 4];
        let mut weight = [[0f32; 16]; 4];
        let mut row_y = [[0i32; 8]; 2];
        for a in 0..2 {
            _mm256_storeu_si256(row_y[a].as_mut_ptr().cast(), yi[a]);
            for b in 0..2 {
                let zy = _mm256_add_epi32(_mm256_mullo_epi32(zi[b], hh), yi[a]);
                let row = _mm256_add_epi32(
                    _mm256_mullo_epi32(zi[b], plane),
                    _mm256_mullo_epi32(yi[a], ww),
                );
                let wzy = _mm256_mul_ps(zw[b], yw[a]);
                let pair = a * 2 + b;
                _mm256_storeu_si256(index[pair].as_mut_ptr().cast(), _mm256_add_epi32(row, x0));
                let at = _mm256_add_epi32(
                    _mm256_mullo_epi32(zy, per_row),
                    _mm256_srli_epi32::<{ PIECE.trailing_zeros() as i32 }>(x0),
                );
                _mm256_storeu_si256(piece[pair].as_mut_ptr().cast(), at);
                let (w0, w1) = (_mm256_mul_ps(wzy, xw[0]), _mm256_mul_ps(wzy, xw[1]));
                _mm256_storeu_ps(weight[pair].as_mut_ptr(), _mm256_unpacklo_ps(w0, w1));
                _mm256_storeu_ps(weight[pair].as_mut_ptr().add(8), _mm256_unpackhi_ps(w0, w1));
            }
        }
        const LANE_PAIR: [usize; 8] = [0, 2, 8, 10, 4, 6, 12, 14];
        for k in (0..8).filter(|k| mask & (1 << k) != 0) {
            for pair in 0..4 {
                if !all_rows && !rows.contains(&(row_y[pair / 2][k] as usize)) {
                    continue;
                }
                // SAFETY: every index is clamped into the block (zi < z, yi < h, x0 ≤ w − 2,
                // so x0 + 1 < w in the same row), and its row is in this task's band. Both
                // cells at once: two floats loaded, added and stored; x0's piece marked.
                unsafe {
                    *dst.marks.add(piece[pair][k] as usize) = 1;
                    let at = dst.out.add(index[pair][k] as usize).cast::<__m128i>();
                    let add = _mm_loadl_epi64(weight[pair].as_ptr().add(LANE_PAIR[k]).cast());
                    let sum =
                        _mm_add_ps(_mm_castsi128_ps(_mm_loadl_epi64(at)), _mm_castsi128_ps(add));
                    _mm_storel_epi64(at, _mm_castps_si128(sum));
                }
            }
        }
    }
}

/// [`splat_band`] point by point.
///
/// # Safety
/// As [`splat_band`].
unsafe fn splat_band_scalar(
    cfg: &ModelConfig,
    points: &[[f32; 3]],
    to_newest: Option<&[[f32; 4]; 3]>,
    dst: Dst,
    rows: std::ops::Range<usize>,
) {
    let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
    let per_row = pieces_per_row(w);
    let (v, vz) = (cfg.voxel_size, cfg.z_step());
    let all_rows = rows == (0..h);
    let row_of = |m: &[f32; 4], q: &[f32; 3]| m[0] * q[0] + m[1] * q[1] + m[2] * q[2] + m[3];
    for q in points {
        let y = to_newest.map_or(q[1], |m| row_of(&m[1], q));
        // A point reaches rows ⌊u⌋ and ⌊u⌋ + 1 only: one outside the band is passed over
        // before the rest of its transform (the exact test per row follows).
        if !all_rows {
            let u = grid_coord(y, cfg.roi.y[0], v);
            if !(u >= rows.start as f32 - 1.0 && u < rows.end as f32) {
                continue;
            }
        }
        let p = to_newest.map_or(*q, |m| [row_of(&m[0], q), y, row_of(&m[2], q)]);
        if !cfg.roi.contains(p) {
            continue;
        }
        let ys = inside_weights(grid_coord(p[1], cfg.roi.y[0], v), h);
        if !all_rows && !ys.iter().any(|&(yi, wy)| wy != 0.0 && rows.contains(&yi)) {
            continue;
        }
        let xs = inside_weights(grid_coord(p[0], cfg.roi.x[0], v), w);
        let zs = inside_weights(grid_coord(p[2], cfg.roi.z[0], vz), z);
        // Both x corners are the first one's cell or the next (see `inside_weights`); the
        // piece marked is the vector loop's, that of the pair it adds (at most w − 2).
        let piece = xs[0].0.min(w.saturating_sub(2)) / PIECE;
        for (yi, wy) in ys {
            if !all_rows && !rows.contains(&yi) {
                continue;
            }
            for (zi, wz) in zs {
                let row = zi * dst.plane + yi * w;
                let wzy = wz * wy;
                // SAFETY: zi < z, yi < h, xi < w (inside_weights clamps indices), and row
                // yi is in this task's band.
                unsafe {
                    *dst.marks.add((zi * h + yi) * per_row + piece) = 1;
                    for (xi, wx) in xs {
                        *dst.out.add(row + xi) += wzy * wx;
                    }
                }
            }
        }
    }
}

/// Fill `out` (length [`input_len`]) with the BEV input of up to T sweeps, each given with its
/// transform into the newest sensor frame, newest first. Missing sweeps leave zero channels.
/// (A stream's frames are filled faster by a [`Bev`], which zeroes only what its last fill
/// wrote.)
pub fn voxelize(cfg: &ModelConfig, sweeps: &[(&[[f32; 3]], Pose)], out: &mut [f32]) {
    assert_eq!(out.len(), input_len(cfg), "BEV buffer has the wrong size");
    // Every piece marked: the whole buffer is zeroed first, whatever it held.
    let plane = cfg.grid_h() * cfg.grid_w();
    fill(cfg, sweeps, out, &mut vec![1; pieces_len(cfg)], plane);
}

/// A stream's BEV input, kept from frame to frame with the row pieces its last fill wrote
/// (see `Dst` in `src/bev.rs`), so that a fill zeroes those only instead of the whole input
/// (9.8 MB for `default`). On a Sim4D `rare` sequence's frames, both ways in one process frame by frame in
/// turn, medians of 45 frames in three runs: 3.52–3.53 ms against 4.09–4.12 with every piece
/// zeroed.
#[derive(Debug, Default)]
pub struct Bev {
    input: Vec<f32>,
    /// Per row piece of the input: whether the last fill may have written there.
    written: Vec<u8>,
    /// The grid of the last fill (T, Z, H, W): another starts from zeros.
    grid: [usize; 4],
}

impl Bev {
    /// Fill the input with the BEV input of up to T sweeps, as [`voxelize`] does, its planes
    /// [`Self::plane`] floats apart.
    pub fn fill(&mut self, cfg: &ModelConfig, sweeps: &[(&[[f32; 3]], Pose)]) {
        let grid = [cfg.sweeps, cfg.z_bins, cfg.grid_h(), cfg.grid_w()];
        if self.grid != grid {
            self.grid = grid;
            self.input.clear();
            self.input.resize(cfg.input_channels() * self.plane(), 0.0);
            self.written.clear();
            self.written.resize(pieces_len(cfg), 0);
        }
        let plane = self.plane();
        fill(cfg, sweeps, &mut self.input, &mut self.written, plane);
    }

    /// The input of the last fill: T·Z planes of H × W, each [`Self::plane`] floats after the
    /// one before (the floats between them are zeros); empty before the first fill.
    pub fn input(&self) -> &[f32] {
        &self.input
    }

    /// Floats from one plane of [`Self::input`] to the next: H·W + [`PLANE_PAD`].
    pub fn plane(&self) -> usize {
        let [_, _, h, w] = self.grid;
        h * w + PLANE_PAD
    }

    /// The input of the last fill with its planes closed up, as [`voxelize`] writes it.
    pub fn compact(&self) -> Vec<f32> {
        let [_, _, h, w] = self.grid;
        let mut out = Vec::new();
        crate::network::conv::close_up_planes(&self.input, self.plane(), h * w, &mut out);
        out
    }
}

/// Zero every row piece of the sweep block `dst` marked in its marks (and the cell after each,
/// inside its row), clearing the marks, in grid rows `rows` of each height bin.
///
/// # Safety
/// As [`splat_band`]: `dst` is a sweep's block and marks, which no other task touches in rows
/// `rows`.
unsafe fn zero_marked(cfg: &ModelConfig, dst: Dst, rows: std::ops::Range<usize>) {
    let (h, w) = (cfg.grid_h(), cfg.grid_w());
    let per_row = pieces_per_row(w);
    for (zi, y) in (0..cfg.z_bins).flat_map(|zi| rows.clone().map(move |y| (zi, y))) {
        let zy = zi * h + y;
        // SAFETY: row y of plane zi of the block and of its marks, this task's alone.
        let (row, marks) = unsafe {
            (
                std::slice::from_raw_parts_mut(dst.out.add(zi * dst.plane + y * w), w),
                std::slice::from_raw_parts_mut(dst.marks.add(zy * per_row), per_row),
            )
        };
        let mut k = 0;
        while k < per_row {
            if marks[k] == 0 {
                k += 1;
                continue;
            }
            // A run of marked pieces, zeroed as one.
            let first = k;
            while k < per_row && marks[k] != 0 {
                marks[k] = 0;
                k += 1;
            }
            row[first * PIECE..(k * PIECE + 1).min(w)].fill(0.0);
        }
    }
}

/// [`voxelize`] into `out`, its planes `plane` (≥ H·W) floats apart, where only the row pieces
/// marked in `marks` (and the cell after each) may be non-zero; on return `marks` holds the
/// pieces this fill wrote.
///
/// Work is split over the pool's P threads without scanning a sweep twice where it can be
/// helped: thread j splats whole sweeps j, j + P, … of the first ⌊T/P⌋·P, and row band j (of P)
/// of each sweep left over, so that every thread gets the same number of points. Each task
/// zeroes what it is about to splat into, while it stays in cache.
fn fill(
    cfg: &ModelConfig,
    sweeps: &[(&[[f32; 3]], Pose)],
    out: &mut [f32],
    marks: &mut [u8],
    plane: usize,
) {
    let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
    assert!(
        plane >= h * w,
        "BEV planes of {plane} floats cannot hold {h} × {w}"
    );
    let block = z * plane;
    let block_marks = z * h * pieces_per_row(w);
    assert_eq!(
        out.len(),
        block * cfg.sweeps,
        "BEV buffer has the wrong size"
    );
    assert_eq!(
        marks.len(),
        block_marks * cfg.sweeps,
        "BEV marks have the wrong size"
    );
    let t_count = sweeps.len().min(cfg.sweeps);
    #[derive(Clone, Copy)]
    struct Base(Dst);
    // SAFETY: tasks write disjoint (sweep, row band) parts of the buffer and of its marks.
    unsafe impl Send for Base {}
    unsafe impl Sync for Base {}
    impl Base {
        /// Sweep t's block and marks.
        fn at(self, t: usize, block: usize, block_marks: usize) -> Dst {
            // SAFETY: t < T, so both offsets are inside the buffers.
            unsafe {
                Dst {
                    out: self.0.out.add(t * block),
                    marks: self.0.marks.add(t * block_marks),
                    plane: self.0.plane,
                }
            }
        }
    }
    let base = Base(Dst {
        out: out.as_mut_ptr(),
        marks: marks.as_mut_ptr(),
        plane,
    });
    // Blocks without a sweep are zeroed here (clean, unless the history was shorter than at
    // the last fill, as after a reset).
    for t in t_count..cfg.sweeps {
        // SAFETY: block t, on this thread alone.
        unsafe { zero_marked(cfg, base.at(t, block, block_marks), 0..h) };
    }
    let threads = rayon::current_num_threads().clamp(1, h);
    let whole = t_count / threads * threads;
    let band = h.div_ceil(threads);
    let splat = |t: usize, rows: std::ops::Range<usize>| {
        let (points, to_newest) = sweeps[t];
        let dst = base.at(t, block, block_marks);
        // SAFETY: block t, and only rows `rows` of it: whole sweeps go to one thread, and the
        // bands of a shared sweep are disjoint.
        unsafe {
            zero_marked(cfg, dst, rows.clone());
            if to_newest == Pose::IDENTITY {
                splat_band(cfg, points, None, dst, rows);
            } else {
                let m: [[f32; 4]; 3] = std::array::from_fn(|i| to_newest.m[i].map(|v| v as f32));
                splat_band(cfg, points, Some(&m), dst, rows);
            }
        }
    };
    (0..threads).into_par_iter().for_each(|j| {
        for t in (j..whole).step_by(threads) {
            splat(t, 0..h);
        }
        let rows = (j * band).min(h)..((j + 1) * band).min(h);
        for t in whole..t_count {
            splat(t, rows.clone());
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interp::axis_weights;

    fn grid(cfg: &ModelConfig, pts: &[[f32; 3]]) -> Vec<f32> {
        let mut out = vec![0.0; input_len(cfg)];
        voxelize(cfg, &[(pts, Pose::IDENTITY)], &mut out);
        out
    }

    #[test]
    fn one_point_spreads_its_trilinear_weights() {
        let cfg = ModelConfig::tiny(); // 0.5 m cells from -16, z bins of 1 m from -2.5
        let (h, w) = (cfg.grid_h(), cfg.grid_w());
        // x = -16 + 0.5·(3 + 0.5) + 0.5·0.25 → u = 3.25; y → v = 5.5; z → w = 1.0 exactly.
        let p = [-16.0 + 0.5 * 3.75, -16.0 + 0.5 * 6.0, -2.5 + 1.5];
        let g = grid(&cfg, &[p]);
        let at = |z: usize, r: usize, c: usize| g[(z * h + r) * w + c];
        let expect = [
            ((1, 5, 3), 0.75 * 0.5),
            ((1, 5, 4), 0.25 * 0.5),
            ((1, 6, 3), 0.75 * 0.5),
            ((1, 6, 4), 0.25 * 0.5),
        ];
        for ((z, r, c), want) in expect {
            assert!((at(z, r, c) - want).abs() < 1e-6, "cell {z},{r},{c}");
        }
        let total: f32 = g.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
    }

    #[test]
    fn a_point_one_voxel_over_moves_the_bev_by_one_cell() {
        let cfg = ModelConfig::tiny();
        let (h, w) = (cfg.grid_h(), cfg.grid_w());
        let p = [1.13, -2.71, -0.9];
        let a = grid(&cfg, &[p]);
        let b = grid(&cfg, &[[p[0] + cfg.voxel_size, p[1], p[2]]]);
        for z in 0..cfg.z_bins {
            for r in 0..h {
                for c in 1..w {
                    let i = (z * h + r) * w;
                    assert!((b[i + c] - a[i + c - 1]).abs() < 1e-6);
                }
            }
        }
        let c = grid(&cfg, &[[p[0], p[1] + cfg.voxel_size, p[2]]]);
        for z in 0..cfg.z_bins {
            for r in 1..h {
                for col in 0..w {
                    let i = |r: usize| (z * h + r) * w + col;
                    assert!((c[i(r)] - a[i(r - 1)]).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn parallel_splat_matches_a_plain_loop_with_moved_sweeps() {
        let mut cfg = ModelConfig::tiny();
        cfg.sweeps = 3;
        let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut cloud = |n: usize| -> Vec<[f32; 3]> {
            (0..n)
                .map(|_| {
                    [
                        rng.range(-17.0, 17.0),
                        rng.range(-17.0, 17.0),
                        rng.range(-3.0, 2.0),
                    ]
                    .map(|v| v as f32)
                })
                .collect()
        };
        let clouds = [cloud(3000), cloud(3000), cloud(3000)];
        let pose = |yaw: f64, x: f64, y: f64| {
            let (s, c) = yaw.sin_cos();
            Pose::from_row_major(&[
                c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.1, 0.0, 0.0, 0.0, 1.0,
            ])
            .unwrap()
        };
        let poses = [Pose::IDENTITY, pose(0.3, 1.5, -0.7), pose(-0.2, -2.0, 0.4)];
        let mut want = vec![0.0f32; input_len(&cfg)];
        for (t, (pts, pose)) in clouds.iter().zip(poses).enumerate() {
            for p in pts
                .iter()
                .map(|p| pose.apply(*p))
                .filter(|p| cfg.roi.contains(*p))
            {
                let xs = axis_weights(grid_coord(p[0], cfg.roi.x[0], cfg.voxel_size), w);
                let ys = axis_weights(grid_coord(p[1], cfg.roi.y[0], cfg.voxel_size), h);
                let zs = axis_weights(grid_coord(p[2], cfg.roi.z[0], cfg.z_step()), z);
                for (zi, wz) in zs {
                    for (yi, wy) in ys {
                        for (xi, wx) in xs {
                            want[((t * z + zi) * h + yi) * w + xi] += wz * wy * wx;
                        }
                    }
                }
            }
        }
        assert!(
            want.iter().sum::<f32>() > 3000.0,
            "most points land in the grid"
        );
        // 1, 2 and 4 threads: whole sweeps only, whole sweeps and one shared in bands, and all
        // three shared in bands; with 2 sweeps of 3, the third block stays zero.
        for threads in [1, 2, 4] {
            for count in [3, 2] {
                let frames: Vec<(&[[f32; 3]], Pose)> = clouds[..count]
                    .iter()
                    .zip(poses)
                    .map(|(c, p)| (&c[..], p))
                    .collect();
                let mut got = vec![1.0; input_len(&cfg)];
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
                    .install(|| voxelize(&cfg, &frames, &mut got));
                let block = z * h * w;
                let worst = got
                    .iter()
                    .zip(&want)
                    .enumerate()
                    .map(|(i, (g, w))| {
                        if i < count * block {
                            (g - w).abs()
                        } else {
                            g.abs()
                        }
                    })
                    .fold(0.0, f32::max);
                assert!(worst < 1e-4, "{threads} threads, {count} sweeps: {worst}");
            }
        }
    }

    #[test]
    fn vector_splat_adds_the_same_floats_as_the_scalar_loop() {
        // On a CPU without AVX2 both sides are the scalar loop, and this only checks it against
        // itself.
        for cfg in [ModelConfig::tiny(), ModelConfig::paper()] {
            let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
            let roi = cfg.roi;
            let mut rng = crate::rng::SplitMix64::new(11);
            let span = |r: [f32; 2], t: f64| r[0] + (r[1] - r[0]) * t as f32;
            // Random points a little beyond the region on every side, points on cell centres
            // and edges, on the region's bounds (the upper ones outside), and non-finite ones;
            // 1,003 of them, so that the last 3 go point by point.
            let mut pts: Vec<[f32; 3]> = (0..960)
                .map(|_| {
                    let t = |rng: &mut crate::rng::SplitMix64| rng.range(-0.05, 1.05);
                    [
                        span(roi.x, t(&mut rng)),
                        span(roi.y, t(&mut rng)),
                        span(roi.z, t(&mut rng)),
                    ]
                })
                .collect();
            for i in 0..40 {
                let c = i as f32 * 0.5 * cfg.voxel_size;
                pts.push([roi.x[0] + c, roi.y[0] + c, roi.z[0] + c * 0.1]);
            }
            pts.extend([
                [roi.x[0], roi.y[0], roi.z[0]],
                [roi.x[1], 0.0, 0.0],
                [0.0, roi.y[1], 0.0],
                [0.0, 0.0, roi.z[1]],
                [f32::NAN, 0.0, 0.0],
                [0.0, f32::INFINITY, 0.0],
                [1.0, 2.0, f32::NEG_INFINITY],
            ]);
            pts.truncate(1003);
            let (s, c) = 0.3f32.sin_cos();
            let moved = [[c, -s, 0.0, 1.5], [s, c, 0.0, -0.7], [0.0, 0.0, 1.0, 0.1]];
            // Planes spaced apart as a `Bev` lays them out: the padding stays untouched.
            let plane = h * w + PLANE_PAD;
            let block = z * plane;
            let block_marks = z * h * pieces_per_row(w);
            for to_newest in [None, Some(&moved)] {
                for rows in [0..h, 0..h / 2, h / 3..h] {
                    let (mut got, mut got_marks) = (vec![0.0f32; block], vec![0u8; block_marks]);
                    let (mut want, mut want_marks) = (vec![0.0f32; block], vec![0u8; block_marks]);
                    let dst = |out: &mut Vec<f32>, marks: &mut Vec<u8>| Dst {
                        out: out.as_mut_ptr(),
                        marks: marks.as_mut_ptr(),
                        plane,
                    };
                    // SAFETY: one Z×H×W block and its marks each, written by this thread alone.
                    unsafe {
                        let (g, w) = (
                            dst(&mut got, &mut got_marks),
                            dst(&mut want, &mut want_marks),
                        );
                        splat_band(&cfg, &pts, to_newest, g, rows.clone());
                        splat_band_scalar(&cfg, &pts, to_newest, w, rows.clone());
                    }
                    assert!(want.iter().sum::<f32>() > 100.0, "most points land");
                    let differ = got
                        .iter()
                        .zip(&want)
                        .filter(|(a, b)| a.to_bits() != b.to_bits())
                        .count();
                    assert_eq!(differ, 0, "{} rows {rows:?}", cfg.name);
                    assert_eq!(got_marks, want_marks, "{} rows {rows:?}: marks", cfg.name);
                    assert!(
                        got.chunks_exact(plane)
                            .all(|p| p[h * w..].iter().all(|&v| v == 0.0)),
                        "{} rows {rows:?}: a splat wrote between planes",
                        cfg.name
                    );
                }
            }
        }
    }

    #[test]
    fn sweeps_fill_their_own_channels_and_outside_points_are_skipped() {
        let cfg = ModelConfig::tiny();
        let block = cfg.z_bins * cfg.grid_h() * cfg.grid_w();
        let mut out = vec![1.0; input_len(&cfg)];
        let near = [[0.1, 0.2, -1.0]];
        let far = [[100.0, 0.0, 0.0]];
        voxelize(
            &cfg,
            &[(&far[..], Pose::IDENTITY), (&near[..], Pose::IDENTITY)],
            &mut out,
        );
        let s0: f32 = out[..block].iter().sum();
        let s1: f32 = out[block..2 * block].iter().sum();
        assert_eq!(s0, 0.0);
        assert!((s1 - 1.0).abs() < 1e-5);
    }

    #[test]
    fn a_stream_s_fills_zero_what_the_last_wrote_and_match_a_fresh_buffer() {
        // A stream's frames with 3, 1, 3, 2 and 3 sweeps, moving clouds (some points outside
        // the region, some on its edges), on 1, 2 and 4 threads: each fill is the fresh
        // voxelization of its sweeps, to the bit, and a cell it leaves zero is 0.0.
        let mut cfg = ModelConfig::tiny();
        cfg.sweeps = 3;
        let roi = cfg.roi;
        let mut rng = crate::rng::SplitMix64::new(29);
        let span = |r: [f32; 2], t: f64| r[0] + (r[1] - r[0]) * t as f32;
        let mut cloud = |n: usize, c: f64| -> Vec<[f32; 3]> {
            let mut pts: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    // Points in a clump around c of the region across, at any height (some
                    // below or above it).
                    let t = |rng: &mut crate::rng::SplitMix64| {
                        (c + rng.range(-0.2, 0.2)).clamp(-0.05, 1.05)
                    };
                    [
                        span(roi.x, t(&mut rng)),
                        span(roi.y, t(&mut rng)),
                        span(roi.z, rng.range(-0.05, 1.05)),
                    ]
                })
                .collect();
            pts.extend([
                [roi.x[0], roi.y[0], roi.z[0]],
                [roi.x[1] - 1e-3, roi.y[1] - 1e-3, 0.0],
                [roi.x[0] + 0.5 * cfg.voxel_size, 0.0, 0.0],
            ]);
            pts
        };
        let clouds: Vec<Vec<[f32; 3]>> = [0.2, 0.5, 0.8, 0.35, 0.65]
            .iter()
            .map(|&c| cloud(2001, c))
            .collect();
        let pose = |yaw: f64, x: f64| {
            let (s, c) = yaw.sin_cos();
            Pose::from_row_major(&[
                c, -s, 0.0, x, s, c, 0.0, -x, 0.0, 0.0, 1.0, 0.1, 0.0, 0.0, 0.0, 1.0,
            ])
            .unwrap()
        };
        let frames: [&[usize]; 5] = [&[0, 1, 2], &[3], &[4, 0, 1], &[2, 3], &[1, 4, 0]];
        for threads in [1, 2, 4] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut bev = Bev::default();
            for (f, which) in frames.iter().enumerate() {
                let sweeps: Vec<(&[[f32; 3]], Pose)> = which
                    .iter()
                    .enumerate()
                    .map(|(t, &c)| {
                        let p = if t == 0 {
                            Pose::IDENTITY
                        } else {
                            pose(0.1 * (f + t) as f64, 0.5 * t as f64)
                        };
                        (&clouds[c][..], p)
                    })
                    .collect();
                pool.install(|| bev.fill(&cfg, &sweeps));
                let mut want = vec![f32::NAN; input_len(&cfg)];
                voxelize(&cfg, &sweeps, &mut want);
                assert!(want.iter().sum::<f32>() > 1000.0 * which.len() as f32);
                let differ = bev
                    .compact()
                    .iter()
                    .zip(&want)
                    .filter(|(a, b)| a.to_bits() != b.to_bits())
                    .count();
                assert_eq!(differ, 0, "{threads} threads, frame {f}");
                // The planes lie PLANE_PAD apart, with zeros between them.
                let hw = cfg.grid_h() * cfg.grid_w();
                assert_eq!(bev.plane(), hw + PLANE_PAD);
                assert_eq!(bev.input().len(), cfg.input_channels() * bev.plane());
                assert!(bev
                    .input()
                    .chunks_exact(bev.plane())
                    .all(|p| p[hw..].iter().all(|&v| v == 0.0)));
            }
            // Another grid (two sweeps) starts from zeros.
            let mut two = cfg.clone();
            two.sweeps = 2;
            let sweeps = [(&clouds[0][..], Pose::IDENTITY)];
            pool.install(|| bev.fill(&two, &sweeps));
            let mut want = vec![f32::NAN; input_len(&two)];
            voxelize(&two, &sweeps, &mut want);
            assert_eq!(bev.compact().len(), want.len());
            assert!(bev
                .compact()
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
}
