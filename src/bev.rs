//! BEV input: each sweep is voxelized by reversed trilinear interpolation (every point spreads
//! weight over the 8 voxel centres around it, weights summing to 1 inside the grid); the height
//! bins become channels, and the sweeps are stacked along the channels, newest first:
//! channel `t * Z + z` holds height bin `z` of sweep `t`, and pixel `(row, col)` is the cell at
//! `y = y_min + (row + ½)·v`, `x = x_min + (col + ½)·v`.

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

/// Splat one sweep's points, moved into the newest sensor frame by `to_newest` (the top three
/// rows of the transform; `None` for none), into `out`, a Z×H×W block, writing only grid rows
/// `rows` (so that tasks on disjoint row bands can share the block).
///
/// # Safety
/// `out` must point to a Z×H×W block that no other task writes in rows `rows`.
unsafe fn splat_band(
    cfg: &ModelConfig,
    points: &[[f32; 3]],
    to_newest: Option<&[[f32; 4]; 3]>,
    out: *mut f32,
    rows: std::ops::Range<usize>,
) {
    // (The vector loop adds pairs of neighbouring columns; a valid grid is at least 16 wide.)
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && cfg.grid_w() >= 2 {
        let whole = points.len() / 8 * 8;
        // SAFETY: the CPU has AVX2; the caller's promise is passed on. The points go in their
        // order: the blocks of 8, then the rest.
        unsafe {
            splat_band_avx2(cfg, &points[..whole], to_newest, out, rows.clone());
            splat_band_scalar(cfg, &points[whole..], to_newest, out, rows);
        }
        return;
    }
    // SAFETY: the caller's promise.
    unsafe { splat_band_scalar(cfg, points, to_newest, out, rows) }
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
    out: *mut f32,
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
        // Pair p = (y, z) bits, the scalar loop's order of corners: index (zi·h + yi)·w + x0
        // and the weights (wz·wy)·wx of both x corners, side by side (lanes 0, 1, 4, 5 from
        // the first 8 floats, 2, 3, 6, 7 from the next).
        let mut index = [[0i32; 8]; 4];
        let mut weight = [[0f32; 16]; 4];
        let mut row_y = [[0i32; 8]; 2];
        for a in 0..2 {
            _mm256_storeu_si256(row_y[a].as_mut_ptr().cast(), yi[a]);
            for b in 0..2 {
                let row =
                    _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(zi[b], hh), yi[a]), ww);
                let wzy = _mm256_mul_ps(zw[b], yw[a]);
                let pair = a * 2 + b;
                _mm256_storeu_si256(index[pair].as_mut_ptr().cast(), _mm256_add_epi32(row, x0));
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
                // cells at once: two floats loaded, added and stored.
                unsafe {
                    let at = out.add(index[pair][k] as usize).cast::<__m128i>();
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
    out: *mut f32,
    rows: std::ops::Range<usize>,
) {
    let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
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
        for (yi, wy) in ys {
            if !all_rows && !rows.contains(&yi) {
                continue;
            }
            for (zi, wz) in zs {
                let row = (zi * h + yi) * w;
                let wzy = wz * wy;
                for (xi, wx) in xs {
                    // SAFETY: zi < z, yi < h, xi < w (inside_weights clamps indices), and row
                    // yi is in this task's band.
                    unsafe { *out.add(row + xi) += wzy * wx };
                }
            }
        }
    }
}

/// Fill `out` (length [`input_len`]) with the BEV input of up to T sweeps, each given with its
/// transform into the newest sensor frame, newest first. Missing sweeps leave zero channels.
///
/// Work is split over the pool's P threads without scanning a sweep twice where it can be
/// helped: thread j splats whole sweeps j, j + P, … of the first ⌊T/P⌋·P, and row band j (of P)
/// of each sweep left over, so that every thread gets the same number of points.
pub fn voxelize(cfg: &ModelConfig, sweeps: &[(&[[f32; 3]], Pose)], out: &mut [f32]) {
    let block = cfg.z_bins * cfg.grid_h() * cfg.grid_w();
    assert_eq!(
        out.len(),
        block * cfg.sweeps,
        "BEV buffer has the wrong size"
    );
    let t_count = sweeps.len().min(cfg.sweeps);
    // Blocks without a sweep are zeroed here; each other block is zeroed by the task that
    // splats into it, just before, while it stays in cache.
    out[t_count * block..]
        .par_chunks_mut(1 << 16)
        .for_each(|c| c.fill(0.0));
    let (h, w) = (cfg.grid_h(), cfg.grid_w());
    #[derive(Clone, Copy)]
    struct Block(*mut f32);
    // SAFETY: tasks write disjoint (sweep, row band) parts of the buffer.
    unsafe impl Send for Block {}
    unsafe impl Sync for Block {}
    impl Block {
        fn at(self, offset: usize) -> *mut f32 {
            // SAFETY: offsets are sweep blocks inside `out`.
            unsafe { self.0.add(offset) }
        }
    }
    let base = Block(out.as_mut_ptr());
    let threads = rayon::current_num_threads().clamp(1, h);
    let whole = t_count / threads * threads;
    let band = h.div_ceil(threads);
    let splat = |t: usize, rows: std::ops::Range<usize>| {
        let (points, to_newest) = sweeps[t];
        let dst = base.at(t * block);
        // SAFETY: block t, and only rows `rows` of it: whole sweeps go to one thread, and the
        // bands of a shared sweep are disjoint.
        unsafe {
            for z in 0..cfg.z_bins {
                let plane = dst.add((z * h + rows.start) * w);
                std::ptr::write_bytes(plane, 0, rows.len() * w);
            }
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
            let block = z * h * w;
            for to_newest in [None, Some(&moved)] {
                for rows in [0..h, 0..h / 2, h / 3..h] {
                    let mut got = vec![0.0f32; block];
                    let mut want = vec![0.0f32; block];
                    // SAFETY: one Z×H×W block each, written by this thread alone.
                    unsafe {
                        splat_band(&cfg, &pts, to_newest, got.as_mut_ptr(), rows.clone());
                        splat_band_scalar(&cfg, &pts, to_newest, want.as_mut_ptr(), rows.clone());
                    }
                    assert!(want.iter().sum::<f32>() > 100.0, "most points land");
                    let differ = got
                        .iter()
                        .zip(&want)
                        .filter(|(a, b)| a.to_bits() != b.to_bits())
                        .count();
                    assert_eq!(differ, 0, "{} rows {rows:?}", cfg.name);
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
}
