//! Exact DBSCAN (Ester et al. 1996) with scikit-learn's conventions: a point is core when at
//! least `min_points` points, itself included, lie within `eps` (distance ≤ eps); clusters are
//! the connected components of core points plus the border points within eps of a core point;
//! the rest is noise (−1). Cluster labels are numbered in order of their lowest-index core point,
//! and a border point reachable from several clusters joins the lowest-numbered one — exactly
//! what scikit-learn's DBSCAN outputs on the same data.
//!
//! Neighbour search: the points are sorted into a grid of cells of side eps / 2 over three of
//! their coordinates (those with the widest spread: for eq. (2)'s features usually the metric
//! ones), so that every neighbour of a point lies in the 5 × 5 × 5 cells around its own, and
//! those cells' points sit in 25 contiguous runs of the sorted copy (58 % of the points that
//! 3 × 3 × 3 cells of side eps hold). The full-dimension distance then decides; the sorted copy
//! pads each point with zeros to whole 8-float blocks, so a distance is a few vector
//! operations. Work runs per cell on rayon: core flags (each count stops at `min_points`),
//! core–core unions on a lock-free union-find (the distance is tested first, so only neighbours
//! touch it), border points. Unions go inside each cell first (a search over its cores that
//! takes each out of the list once reached), then across pairs of cells, and a pair is skipped
//! when the boxes around the two cells' cores (in all dimensions) lie more than eps apart, or
//! when each cell's cores are one component and the two are the same one: on eq. (2)'s
//! features, where objects side by side differ in their embeddings, that halves the time of the
//! union step. A [`Dbscan`] keeps its buffers from call to call.
//!
//! [`Dbscan::run_with_borders`] also takes points that may only be border points (the ground
//! removal's, see [`crate::ground::Floor`]): they are not sorted into the grid, count in no
//! neighbourhood and are never core; each looks up the sorted cells around its own and takes
//! the label a border point would.
//!
//! (The first version ran one kiddo radius query per point and stored every neighbourhood; on
//! 11-dimensional features a k-d tree splits each axis about once, and the grid was several times
//! faster on the same data when 85d802b replaced it.)

use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, Ordering::Relaxed};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::interp::floor;
#[cfg(target_arch = "x86_64")]
use crate::lanes::tree_sums8;
// max and min need no NaN order: the features are checked finite.
use crate::lanes::{max, min, sq_dist, tree_sum};

/// Largest feature dimension [`dbscan`] accepts (3 + an embedding of up to 29).
pub const MAX_DIM: usize = 32;

/// Label of a noise point.
pub const NOISE: i32 = -1;

/// A cell without core points.
const NO_CORE: u32 = u32::MAX;

/// Floats per point in the sorted copy: the dimension padded with zeros to whole 8-lane
/// blocks, so that a distance is a few full-width vector operations.
fn padded(dim: usize) -> usize {
    dim.div_ceil(8) * 8
}

/// Squared distance between two boxes (lo, hi) of padded points: 0 where they overlap, and
/// never more than the distance of any point of one to any point of the other.
fn box_gap2(a: (&[f32], &[f32]), b: (&[f32], &[f32])) -> f32 {
    // (The boxes of one sort are all as wide: box_gap2_16 checks the other three.)
    #[cfg(target_arch = "x86_64")]
    if a.0.len() == 16 && std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is there; each side is 16 floats (asserted there).
        return unsafe { box_gap2_16(a, b) };
    }
    box_gap2_lanes(a, b)
}

/// [`box_gap2`] one lane at a time, for any whole number of 8-float blocks.
fn box_gap2_lanes(a: (&[f32], &[f32]), b: (&[f32], &[f32])) -> f32 {
    let mut acc = [0f32; 8];
    for (((alo, ahi), blo), bhi) in
        a.0.chunks_exact(8)
            .zip(a.1.chunks_exact(8))
            .zip(b.0.chunks_exact(8))
            .zip(b.1.chunks_exact(8))
    {
        for k in 0..8 {
            let g = max(max(blo[k] - ahi[k], alo[k] - bhi[k]), 0.0);
            acc[k] += g * g;
        }
    }
    // sq_dist's order of adds: each lane's gap is at most that of any two points of the boxes,
    // so the sum is at most their distance, to the last bit.
    tree_sum(&acc)
}

/// [`box_gap2`] of 16-float boxes in AVX2 registers: the same floats (`_mm256_max_ps` is
/// [`max`], the squares of both halves added per lane, then [`tree_sum`]). Eq. (2)'s boxes
/// are 3 + 8 floats padded to 16; lane by lane, the union and border steps' box gaps took
/// 0.76 ms of the two threads' time a bench frame (perf's samples).
///
/// # Safety
/// The CPU has AVX2; each slice holds 16 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn box_gap2_16(a: (&[f32], &[f32]), b: (&[f32], &[f32])) -> f32 {
    use std::arch::x86_64::*;
    assert!([a.0, a.1, b.0, b.1].iter().all(|s| s.len() == 16));
    let mut g = [_mm256_setzero_ps(); 2];
    for (k, g) in g.iter_mut().enumerate() {
        let at = |s: &[f32]| s.as_ptr().add(8 * k);
        let above = _mm256_sub_ps(_mm256_loadu_ps(at(b.0)), _mm256_loadu_ps(at(a.1)));
        let below = _mm256_sub_ps(_mm256_loadu_ps(at(a.0)), _mm256_loadu_ps(at(b.1)));
        *g = _mm256_max_ps(_mm256_max_ps(above, below), _mm256_setzero_ps());
    }
    let [g0, g1] = g;
    let mut acc = [0f32; 8];
    _mm256_storeu_ps(
        acc.as_mut_ptr(),
        _mm256_add_ps(_mm256_mul_ps(g0, g0), _mm256_mul_ps(g1, g1)),
    );
    tree_sum(&acc)
}

/// DBSCAN of `features` (`n × dim`, row-major). Returns one label per point: 0, 1, … or −1.
pub fn dbscan(features: &[f32], dim: usize, eps: f32, min_points: usize) -> Result<Vec<i32>> {
    let mut d = Dbscan::default();
    d.run(features, dim, eps, min_points)?;
    Ok(std::mem::take(&mut d.labels))
}

/// DBSCAN with its working memory kept between calls (one per [`crate::Session`]).
#[derive(Debug, Default)]
pub struct Dbscan {
    /// (cell, original index) of every point, where the cells do not pack into a u64 (then
    /// sorted); untouched where they do.
    coords: Vec<([i64; 3], u32)>,
    /// (packed cell, original index): what is sorted when the cells pack into a u64, and the
    /// radix sort's second buffer.
    keys: Vec<(u64, u32)>,
    keys_tmp: Vec<(u64, u32)>,
    /// Per sorted position: the point's original index.
    index: Vec<u32>,
    /// The features in sorted order.
    sorted: Vec<f32>,
    /// The non-empty cells in sorted order, as packed keys or as coordinates.
    cells: Cells,
    /// Per non-empty cell: its first sorted position; one extra entry closes the last one.
    cell_start: Vec<u32>,
    /// Per cell: where its neighbours are.
    runs: Vec<Runs>,
    /// The grid the points were sorted into.
    grid: Grid,
    /// Where border-only points may find a core (see [`NearCores`]).
    near_cores: NearCores,
    /// The border-only points near a core's column, with their cells, in cell order; and the
    /// radix sort's buffers that put them in that order.
    border_cells: [Vec<([i64; 3], u32)>; 2],
    border_keys: [Vec<(u64, u32)>; 2],
    /// Where packed cells' columns fit a dense table (see [`ColumnTable`]), its buffers.
    columns: ColumnTable,
    /// Per cell: its first core's sorted position (or [`NO_CORE`]), and whether all its cores
    /// are one component.
    cell_state: Vec<(u32, bool)>,
    /// Per cell: the box (lo then hi, padded) around its cores' features.
    cell_boxes: Vec<f32>,
    /// Per cell: the lowest cluster label of its cores (`i32::MAX` without cores).
    cell_labels: Vec<i32>,
    /// Per root: the lowest original index of its component, then its label; and the
    /// (lowest index, root) pairs in label order.
    first: Vec<AtomicU32>,
    roots: Vec<(u32, u32)>,
    core: Vec<AtomicBool>,
    parent: Vec<AtomicU32>,
    /// Per sorted position: the cluster label.
    sorted_labels: Vec<AtomicI32>,
    /// Per point, in the caller's order.
    labels: Vec<i32>,
}

impl Dbscan {
    /// Cluster `features` (`n × dim`); the labels, in the input order, are valid until the next
    /// call.
    pub fn run(
        &mut self,
        features: &[f32],
        dim: usize,
        eps: f32,
        min_points: usize,
    ) -> Result<&[i32]> {
        self.run_with_borders(features, &[], dim, eps, min_points)
            .map(|l| &*l)
    }

    /// Cluster `features` (`n × dim`) as [`Self::run`] does, then give each of the points
    /// `border_only` (`m × dim`) the label a border point would get: the lowest-numbered
    /// cluster with a core point within eps, or noise. Those points never count in a
    /// neighbourhood and are never core, so they cannot join two clusters. Returns n + m
    /// labels: `features`' in their order, then `border_only`'s (theirs to change, as the noise
    /// attach does; valid until the next call).
    pub fn run_with_borders(
        &mut self,
        features: &[f32],
        border_only: &[f32],
        dim: usize,
        eps: f32,
        min_points: usize,
    ) -> Result<&mut [i32]> {
        check(features, dim, eps, min_points)?;
        check(border_only, dim, eps, min_points).map_err(|e| match e {
            Error::InvalidArgument(m) => Error::InvalidArgument(format!("border-only points: {m}")),
            e => e,
        })?;
        let (n, m) = (features.len() / dim, border_only.len() / dim);
        if n + m >= u32::MAX as usize {
            return Err(Error::InvalidArgument("more than 2^32 − 2 points".into()));
        }
        self.labels.clear();
        if n == 0 {
            self.labels.resize(m, NOISE);
            return Ok(&mut self.labels);
        }
        self.sort(features, dim, eps);
        self.find_runs();
        self.mark_cores(dim, eps * eps, min_points);
        self.union_cores(dim, eps * eps);
        self.number_clusters();
        self.label_cells();
        self.attach_borders(dim, eps * eps);
        self.labels.resize(n + m, NOISE);
        for (pos, &i) in self.index.iter().enumerate() {
            self.labels[i as usize] = self.sorted_labels[pos].load(Relaxed);
        }
        self.attach_border_only(border_only, dim, eps * eps);
        Ok(&mut self.labels)
    }

    /// Bucket the points into cells of side eps / REACH over three of their coordinates.
    fn sort(&mut self, features: &[f32], dim: usize, eps: f32) {
        // A hair wider than eps, in f64: two points within eps never land two cells apart,
        // whatever the rounding of their coordinates and of the side's reciprocal.
        let per_side = REACH as f64 / (eps as f64 * (1.0 + 1e-6));
        let axes = grid_axes(features, dim);
        let grid = Grid::over(&axes, per_side);
        // The lowest and highest cell on each axis: those of the lowest and highest coordinate,
        // as a cell never decreases with its coordinate. So the cells are worked out once, for
        // the keys: the sort of 17k points in clumps took 0.65–0.67 ms against 0.79–1.03 with
        // every point's cell kept for its bounds (the best of 300 calls, two runs each).
        let none = || ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        let (lo, hi) = features
            .par_chunks(dim * 4096)
            .map(|chunk| {
                let (mut lo, mut hi) = none();
                for p in chunk.chunks_exact(dim) {
                    for a in 0..3 {
                        lo[a] = min(lo[a], p[grid.axes[a]]);
                        hi[a] = max(hi[a], p[grid.axes[a]]);
                    }
                }
                (lo, hi)
            })
            .reduce(none, |(lo, hi), (l, h)| {
                (
                    std::array::from_fn(|a| min(lo[a], l[a])),
                    std::array::from_fn(|a| max(hi[a], h[a])),
                )
            });
        let (lo, hi) = (grid.cell_at(lo), grid.cell_at(hi));
        self.grid = Grid {
            lo,
            top: std::array::from_fn(|a| {
                hi[a].saturating_sub(lo[a]).saturating_add(2 * REACH as i64)
            }),
            ..grid
        };
        // Each axis's field holds c − lo + REACH, in 0 ..= span + 2·REACH: a neighbour's cell,
        // up to REACH away, stays inside its field, so its key is this key plus an offset.
        let bits = [0, 1, 2].map(|a| {
            hi[a]
                .checked_sub(lo[a])
                .and_then(|s| s.checked_add(2 * REACH as i64))
                .map_or(u64::BITS, |s| u64::BITS - (s as u64).leading_zeros())
        });
        self.index.clear();
        self.cell_start.clear();
        let n = features.len() / dim;
        if bits.iter().sum::<u32>() <= 63 {
            // The packed keys' order is the cells' lexicographic order, and the (key, index)
            // pairs sort by radix (the 32-byte (cell, index) sort is for the rest).
            let shifts = [bits[1] + bits[2], bits[2], 0];
            let grid = self.grid;
            self.keys.clear();
            self.keys.par_extend(
                (features.par_chunks_exact(dim).enumerate())
                    .map(|(i, p)| (grid.key(&grid.cell(p), shifts), i as u32)),
            );
            radix_sort(&mut self.keys, &mut self.keys_tmp, bits.iter().sum());
            self.index.par_extend(self.keys.par_iter().map(|&(_, i)| i));
            let mut cells = match std::mem::take(&mut self.cells) {
                Cells::Packed { keys, .. } => keys,
                Cells::Wide(_) => Vec::new(),
            };
            distinct(
                self.keys.iter().map(|k| k.0),
                &mut cells,
                &mut self.cell_start,
            );
            self.cells = Cells::Packed {
                keys: cells,
                shifts,
            };
        } else {
            let grid = self.grid;
            self.coords.clear();
            self.coords.par_extend(
                (features.par_chunks_exact(dim).enumerate()).map(|(i, p)| (grid.cell(p), i as u32)),
            );
            self.coords.par_sort_unstable();
            self.index
                .par_extend(self.coords.par_iter().map(|&(_, i)| i));
            let mut cells = match std::mem::take(&mut self.cells) {
                Cells::Wide(cells) => cells,
                Cells::Packed { .. } => Vec::new(),
            };
            distinct(
                self.coords.iter().map(|c| c.0),
                &mut cells,
                &mut self.cell_start,
            );
            self.cells = Cells::Wide(cells);
        }
        self.cell_start.push(n as u32);
        let stride = padded(dim);
        self.sorted.resize(n * stride, 0.0);
        self.sorted
            .par_chunks_mut(stride * 256)
            .zip(self.index.par_chunks(256))
            .for_each(|(dst, index)| {
                for (d, &i) in dst.chunks_exact_mut(stride).zip(index) {
                    d[..dim].copy_from_slice(&features[i as usize * dim..][..dim]);
                    d[dim..].fill(0.0);
                }
            });
        resize_with(&mut self.core, n, || AtomicBool::new(false));
        resize_with(&mut self.parent, n, || AtomicU32::new(0));
        resize_with(&mut self.sorted_labels, n, || AtomicI32::new(NOISE));
    }

    /// For every cell, the (at most (2·REACH + 1)²) runs of sorted cells that hold every point
    /// of the (2·REACH + 1)³ cells around it.
    fn find_runs(&mut self) {
        // Each cell's runs are written from scratch below, so the last frame's are not cleared.
        resize_with(&mut self.runs, self.cell_start.len() - 1, Runs::default);
        match &self.cells {
            Cells::Packed { keys, shifts } => {
                let shifts = *shifts;
                if self.columns.build(keys, shifts) {
                    self.columns.find_runs(keys, shifts, &mut self.runs);
                    return;
                }
                // Inside the fields (see `sort`), moving by d is adding d's fields, modulo
                // 2^64 for negative ones.
                find_runs(keys, &mut self.runs, |&key, d| {
                    (0..3).fold(key, |k, a| k.wrapping_add((d[a] as u64) << shifts[a]))
                });
            }
            Cells::Wide(cells) => find_runs(cells, &mut self.runs, |c, d| {
                std::array::from_fn(|a| c[a].saturating_add(d[a]))
            }),
        }
    }

    /// The sorted positions of the points of a run of cells `[a, b)`.
    fn span(&self, (a, b): (u32, u32)) -> std::ops::Range<usize> {
        self.cell_start[a as usize] as usize..self.cell_start[b as usize] as usize
    }

    /// The sorted positions of cell `ci`'s points.
    fn points_of(&self, ci: usize) -> std::ops::Range<usize> {
        self.span((ci as u32, ci as u32 + 1))
    }

    /// Sorted positions of cell `ci`'s points, and its neighbour runs of cells.
    fn cell(&self, ci: usize) -> (std::ops::Range<usize>, &[(u32, u32)]) {
        let r = &self.runs[ci];
        (self.points_of(ci), &r.runs[..r.len as usize])
    }

    fn point(&self, dim: usize, pos: usize) -> &[f32] {
        let stride = padded(dim);
        &self.sorted[pos * stride..(pos + 1) * stride]
    }

    /// Whether [`Self::near8`] tests eight distances at once: for points of 16 floats (eq. (2)'s
    /// 3 + 8, padded) where the CPU has AVX2. Elsewhere (as on 3D points, where most points
    /// of a neighbour cell lie within eps) the union and border steps test a point's cheap
    /// conditions before its distance, one point at a time.
    #[inline]
    fn in_lanes(&self, dim: usize) -> bool {
        #[cfg(target_arch = "x86_64")]
        return padded(dim) == 16 && std::arch::is_x86_feature_detected!("avx2");
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = dim;
            false
        }
    }

    /// Which of the points at sorted positions `j..end`, up to 8 of them, lie within eps of `p`
    /// (padded), as bits from j's; and how many were looked at. Eight at a time where
    /// [`Self::in_lanes`], fewer as eight with the rest masked off (cells hold 12 points on
    /// average: their last few went one at a time).
    #[inline]
    fn near8(&self, p: &[f32], dim: usize, j: usize, end: usize, eps2: f32) -> (u32, usize) {
        let len = (end - j).min(8);
        #[cfg(target_arch = "x86_64")]
        if self.in_lanes(dim) && (j + 8) * 16 <= self.sorted.len() {
            // SAFETY: AVX2 is there; p and the 8 points from j on are 16-float rows of the
            // sorted copy.
            let near = unsafe { near_16x8(p, &self.sorted[j * 16..(j + 8) * 16], eps2) };
            return (near & ((1 << len) - 1), len);
        }
        let mut near = 0;
        for k in 0..len {
            near |= u32::from(sq_dist(p, self.point(dim, j + k)) <= eps2) << k;
        }
        (near, len)
    }

    /// Call `visit` with each sorted position in `points` whose point lies within eps of `p`
    /// (padded), in order, the distances eight at a time ([`Self::near8`]), until it returns
    /// true; returns whether it did.
    #[inline]
    fn each_near(
        &self,
        p: &[f32],
        dim: usize,
        points: std::ops::Range<usize>,
        eps2: f32,
        mut visit: impl FnMut(usize) -> bool,
    ) -> bool {
        let mut start = points.start;
        while start < points.end {
            let (mut near, len) = self.near8(p, dim, start, points.end, eps2);
            while near != 0 {
                let j = start + near.trailing_zeros() as usize;
                near &= near - 1;
                if visit(j) {
                    return true;
                }
            }
            start += len;
        }
        false
    }

    fn mark_cores(&self, dim: usize, eps2: f32, min_points: usize) {
        // Blocks of 8 neighbours 16 floats each (up to 16 dimensions: eq. (2)'s 3 + 8) are
        // counted 8 at a time in AVX2 registers where the CPU has it.
        #[cfg(target_arch = "x86_64")]
        let eight = self.in_lanes(dim);
        (0..self.runs.len()).into_par_iter().for_each(|ci| {
            let (points, runs) = self.cell(ci);
            for i in points {
                let p = self.point(dim, i);
                // Counted without a branch per neighbour, and checked every 8 (a few more
                // distances than needed, against a mispredicted branch at each).
                let mut count = 0;
                'search: for &run in runs {
                    let std::ops::Range {
                        start: mut j,
                        end: hi,
                    } = self.span(run);
                    while j < hi {
                        let end = (j + 8).min(hi);
                        #[cfg(target_arch = "x86_64")]
                        if eight && end - j == 8 {
                            // SAFETY: AVX2 is there; p and the 8 points from j on are
                            // 16-float rows of the sorted copy.
                            count +=
                                unsafe { near_16x8(p, &self.sorted[j * 16..(j + 8) * 16], eps2) }
                                    .count_ones() as usize;
                            if count >= min_points {
                                break 'search;
                            }
                            j = end;
                            continue;
                        }
                        for q in j..end {
                            count += usize::from(sq_dist(p, self.point(dim, q)) <= eps2);
                        }
                        if count >= min_points {
                            break 'search;
                        }
                        j = end;
                    }
                }
                self.core[i].store(count >= min_points, Relaxed);
                self.parent[i].store(i as u32, Relaxed);
            }
        });
    }

    fn find(&self, mut i: u32) -> u32 {
        loop {
            let p = self.parent[i as usize].load(Relaxed);
            if p == i {
                return i;
            }
            let gp = self.parent[p as usize].load(Relaxed);
            if gp != p {
                // Path halving; losing the race only skips a shortcut.
                let _ = self.parent[i as usize].compare_exchange_weak(p, gp, Relaxed, Relaxed);
            }
            i = p;
        }
    }

    /// Link the components of `a` and `b` (the larger root under the smaller).
    fn union(&self, a: u32, b: u32) {
        loop {
            let (ra, rb) = (self.find(a), self.find(b));
            if ra == rb {
                return;
            }
            let (hi, lo) = (ra.max(rb), ra.min(rb));
            if self.parent[hi as usize]
                .compare_exchange(hi, lo, Relaxed, Relaxed)
                .is_ok()
            {
                return;
            }
        }
    }

    /// Core–core unions in two passes. First inside each cell; that tells which cells have all
    /// their cores in one component ("whole"), and the box around each cell's cores in every
    /// feature dimension. Then across each pair of neighbouring cells, once (the later cell from
    /// the earlier one): nothing when their boxes lie more than eps apart, or when both are whole
    /// and already in one component; only the first edge when both are whole. Components only
    /// ever merge, so a skipped pair never held an edge that mattered.
    fn union_cores(&mut self, dim: usize, eps2: f32) {
        let cells = self.runs.len();
        let stride = padded(dim);
        let mut state = std::mem::take(&mut self.cell_state);
        let mut boxes = std::mem::take(&mut self.cell_boxes);
        boxes.resize(cells * 2 * stride, 0.0);
        boxes
            .par_chunks_mut(2 * stride)
            .enumerate()
            .map_init(
                || (Vec::new(), Vec::new()),
                |(pending, stack): &mut (Vec<usize>, Vec<usize>), (ci, bx)| {
                    let (points, _) = self.cell(ci);
                    let (lo, hi) = bx.split_at_mut(stride);
                    lo.fill(f32::INFINITY);
                    hi.fill(f32::NEG_INFINITY);
                    pending.clear();
                    pending.extend(points.clone().filter(|&i| self.core[i].load(Relaxed)));
                    let rep = pending.first().map_or(NO_CORE, |&i| i as u32);
                    for &i in pending.iter() {
                        let p = self.point(dim, i);
                        for k in 0..stride {
                            lo[k] = min(lo[k], p[k]);
                            hi[k] = max(hi[k], p[k]);
                        }
                    }
                    // The cell's components by search: every core reached leaves `pending`,
                    // so a cell that is one component is about one pass over its cores. Only
                    // this task touches them here, so each hangs straight under its seed.
                    let mut components = 0;
                    while let Some(seed) = pending.pop() {
                        components += 1;
                        stack.push(seed);
                        while let Some(q) = stack.pop() {
                            let pq = self.point(dim, q);
                            let mut k = 0;
                            while k < pending.len() {
                                let j = pending[k];
                                if sq_dist(pq, self.point(dim, j)) <= eps2 {
                                    self.parent[j].store(seed as u32, Relaxed);
                                    stack.push(j);
                                    pending.swap_remove(k);
                                } else {
                                    k += 1;
                                }
                            }
                        }
                    }
                    (rep, components == 1)
                },
            )
            .collect_into_vec(&mut state);
        let cell_box = |c: usize| boxes[c * 2 * stride..(c + 1) * 2 * stride].split_at(stride);
        (0..cells).into_par_iter().for_each(|ci| {
            let (rep_i, whole_i) = state[ci];
            if rep_i == NO_CORE {
                return;
            }
            let box_i = cell_box(ci);
            let (points, runs) = self.cell(ci);
            for &(a, b) in runs {
                // Later cells only: each pair of cells once, and the own cell is done.
                let first = (a as usize).max(ci + 1);
                let later = state.get(first..b as usize).unwrap_or(&[]);
                for (cj, &(rep_j, whole_j)) in (first..).zip(later) {
                    let both = whole_i && whole_j;
                    if rep_j != NO_CORE
                        && box_gap2(box_i, cell_box(cj)) <= eps2
                        && !(both && self.find(rep_i) == self.find(rep_j))
                    {
                        let others = self.points_of(cj);
                        self.link_cells(dim, eps2, points.clone(), others, cell_box(cj), both);
                    }
                }
            }
        });
        self.cell_state = state;
        self.cell_boxes = boxes;
    }

    /// Union the cores of positions `a` with those of `b` (whose cores lie in `b_box`) that lie
    /// within eps; with `whole` (each side's cores already one component), the first edge is
    /// enough.
    fn link_cells(
        &self,
        dim: usize,
        eps2: f32,
        a: std::ops::Range<usize>,
        b: std::ops::Range<usize>,
        b_box: (&[f32], &[f32]),
        mut whole: bool,
    ) {
        if !whole {
            // Unions elsewhere may have made each side one component by now (a look that
            // is out of date only says no): then both in the same one need nothing, and two
            // need one edge. Finds cost far less than the side-by-side distances.
            match (self.one_component(a.clone()), self.one_component(b.clone())) {
                (Some(ra), Some(rb)) if ra == rb => return,
                (Some(_), Some(_)) => whole = true,
                _ => {}
            }
        }
        for i in a.filter(|&i| self.core[i].load(Relaxed)) {
            let p = self.point(dim, i);
            if box_gap2((p, p), b_box) <= eps2 && self.link(dim, eps2, i, b.clone(), whole) {
                return;
            }
        }
    }

    /// The root of the cores at positions `points` when a look finds them all under one (they
    /// stay connected whatever other threads link), else None.
    fn one_component(&self, points: std::ops::Range<usize>) -> Option<u32> {
        let mut root = None;
        for i in points.filter(|&i| self.core[i].load(Relaxed)) {
            let r = self.find(i as u32);
            if root.is_some_and(|x| x != r) {
                return None;
            }
            root = Some(r);
        }
        root
    }

    /// Union core `i` with the cores of positions `b` within eps. With `first`, stop at the
    /// first union and say so.
    fn link(
        &self,
        dim: usize,
        eps2: f32,
        i: usize,
        b: std::ops::Range<usize>,
        first: bool,
    ) -> bool {
        let p = self.point(dim, i);
        // A root seen for i: neighbours already under it need no distance. (It may stop being a
        // root as other threads link; then the test only fails to skip.)
        let mut root = self.find(i as u32);
        // A core neighbour not seen under the root: hung under it, or its component joined
        // (and with `first`, true: stop there).
        let skip = |j: usize, root: u32| {
            !self.core[j].load(Relaxed) || self.parent[j].load(Relaxed) == root
        };
        let join = |j: usize, root: &mut u32| {
            if self.find(j as u32) == *root {
                // Hang j straight under the root (an ancestor of j is always a valid parent),
                // so the next look at it is one load.
                self.parent[j].store(*root, Relaxed);
                return false;
            }
            self.union(i as u32, j as u32);
            *root = self.find(i as u32);
            first
        };
        if !self.in_lanes(dim) {
            for j in b {
                if !skip(j, root) && sq_dist(p, self.point(dim, j)) <= eps2 && join(j, &mut root) {
                    return true;
                }
            }
            return false;
        }
        // The distances first, eight at a time: on eq. (2)'s features 98 % of the points of a
        // neighbour cell lie farther than eps.
        self.each_near(p, dim, b, eps2, |j| !skip(j, root) && join(j, &mut root))
    }

    /// Label the core points: components numbered by their lowest original index.
    fn number_clusters(&mut self) {
        let n = self.index.len();
        // first[root] = the lowest original index among the component's cores.
        let mut first = std::mem::take(&mut self.first);
        resize_with(&mut first, n, || AtomicU32::new(u32::MAX));
        let mut roots = std::mem::take(&mut self.roots);
        let this = &*self;
        (0..n).into_par_iter().for_each(|pos| {
            first[pos].store(u32::MAX, Relaxed);
        });
        (0..n).into_par_iter().for_each(|pos| {
            this.sorted_labels[pos].store(NOISE, Relaxed);
            if this.core[pos].load(Relaxed) {
                let r = this.find(pos as u32) as usize;
                // A look first: the minimum of a large component is soon lower than most
                // indices, and skipping their writes keeps its cache line from bouncing
                // between the threads.
                let i = this.index[pos];
                if first[r].load(Relaxed) > i {
                    first[r].fetch_min(i, Relaxed);
                }
            }
        });
        roots.clear();
        roots.extend((0..n).filter_map(|r| {
            let f = first[r].load(Relaxed);
            (f != u32::MAX).then_some((f, r as u32))
        }));
        roots.sort_unstable();
        // Reuse `first` as root → label.
        for (label, &(_, r)) in roots.iter().enumerate() {
            first[r as usize].store(label as u32, Relaxed);
        }
        (0..n).into_par_iter().for_each(|pos| {
            if this.core[pos].load(Relaxed) {
                let r = this.find(pos as u32) as usize;
                this.sorted_labels[pos].store(first[r].load(Relaxed) as i32, Relaxed);
            }
        });
        self.first = first;
        self.roots = roots;
    }

    /// Each cell's lowest cluster label among its cores (`i32::MAX` without cores).
    fn label_cells(&mut self) {
        let mut labels = std::mem::take(&mut self.cell_labels);
        let this = &*self;
        (0..this.runs.len())
            .into_par_iter()
            .map(|c| match this.cell_state[c] {
                (NO_CORE, _) => i32::MAX,
                // All its cores in one component: its first core's label.
                (first, true) => this.sorted_labels[first as usize].load(Relaxed),
                _ => this
                    .points_of(c)
                    .filter(|&j| this.core[j].load(Relaxed))
                    .map(|j| this.sorted_labels[j].load(Relaxed))
                    .min()
                    .unwrap_or(i32::MAX),
            })
            .collect_into_vec(&mut labels);
        self.cell_labels = labels;
    }

    /// A border point joins the lowest-numbered cluster among its core neighbours.
    fn attach_borders(&self, dim: usize, eps2: f32) {
        (0..self.runs.len()).into_par_iter().for_each(|ci| {
            let (points, runs) = self.cell(ci);
            for i in points.filter(|&i| !self.core[i].load(Relaxed)) {
                let cells = runs.iter().flat_map(|&(a, b)| a as usize..b as usize);
                let best = self.lowest_label(self.point(dim, i), dim, eps2, cells);
                if best != NOISE {
                    self.sorted_labels[i].store(best, Relaxed);
                }
            }
        });
    }

    /// The label of each border-only point (see [`Self::run_with_borders`]) into `labels`
    /// after the others'. The points near a core's column are taken cell by cell, so that the
    /// points of one cell share one look-up of the cells with cores around it (in the order
    /// given, the bench frames' 3.3–3.7k such points changed cell 2.4–2.6k times, and the step
    /// took 1.87–1.92 ms at the median of 31 frames against 1.73–1.81, both run on each frame
    /// in turn, with the same labels).
    fn attach_border_only(&mut self, points: &[f32], dim: usize, eps2: f32) {
        if points.is_empty() {
            return;
        }
        let n = self.index.len();
        let mut labels = std::mem::take(&mut self.labels);
        let mut near = std::mem::take(&mut self.near_cores);
        let [mut by_cell, mut unsorted] = std::mem::take(&mut self.border_cells);
        let [mut keys, mut keys_tmp] = std::mem::take(&mut self.border_keys);
        near.build(self);
        let (this, stride, near_ref) = (&*self, padded(dim), &near);
        labels[n..].fill(NOISE);
        by_cell.clear();
        by_cell.par_extend(
            (points.par_chunks_exact(dim).enumerate()).filter_map(|(i, q)| {
                let cell = this.grid.cell(q);
                near_ref.is_near(cell).then_some((cell, i as u32))
            }),
        );
        match (&this.cells, near.is_built()) {
            // In cell order by radix on their packed keys (which every cell near a core's
            // column has: see `NearCores::is_near`), stable, so ties stay in index order: on
            // a Sim4D frame's 5.5k, 0.09 ms against 0.32 for the comparison sort (the means of
            // 22 frames each way, both in one process, frame by frame in turn).
            (Cells::Packed { shifts, .. }, true) => {
                keys.clear();
                keys.extend(
                    (by_cell.iter().enumerate())
                        .map(|(k, (c, _))| (this.grid.key(c, *shifts), k as u32)),
                );
                let top = keys.iter().map(|k| k.0).max().unwrap_or(0);
                radix_sort(&mut keys, &mut keys_tmp, u64::BITS - top.leading_zeros());
                std::mem::swap(&mut by_cell, &mut unsorted);
                by_cell.clear();
                by_cell.extend(keys.iter().map(|&(_, k)| unsorted[k as usize]));
            }
            _ => by_cell.par_sort_unstable(),
        }
        let found: Vec<i32> = by_cell
            .par_chunks(256)
            .flat_map_iter(|chunk| {
                let (mut p, mut runs) = ([0f32; MAX_DIM], Runs::default());
                let (mut last, mut with_cores) = (None, Vec::new());
                chunk.iter().map(move |&(cell, i)| {
                    if last != Some(cell) {
                        last = Some(cell);
                        // A cell of the sorted ones has its runs already (half of a Sim4D
                        // frame's 1,350 cells of border-only points do).
                        let around = match this.sorted_cell(&cell) {
                            Some(ci) => &this.runs[ci],
                            None => {
                                this.runs_around(cell, &mut runs);
                                &runs
                            }
                        };
                        with_cores.clear();
                        with_cores.extend(
                            around.runs[..around.len as usize]
                                .iter()
                                .flat_map(|&(a, b)| a as usize..b as usize)
                                .filter(|&c| this.cell_state[c].0 != NO_CORE),
                        );
                    }
                    p[..dim].copy_from_slice(&points[i as usize * dim..][..dim]);
                    this.lowest_label(&p[..stride], dim, eps2, with_cores.iter().copied())
                })
            })
            .collect();
        for (&(_, i), l) in by_cell.iter().zip(found) {
            labels[n + i as usize] = l;
        }
        self.labels = labels;
        self.near_cores = near;
        self.border_cells = [by_cell, unsorted];
        self.border_keys = [keys, keys_tmp];
    }

    /// The lowest cluster label among the core points within eps of `p` (padded) in `cells`,
    /// or noise. Cells passed over: those without cores, those whose cores' labels are all at
    /// least the best found so far, and those whose cores' box (see [`Self::union_cores`])
    /// lies more than eps from `p`.
    fn lowest_label(
        &self,
        p: &[f32],
        dim: usize,
        eps2: f32,
        cells: impl Iterator<Item = usize>,
    ) -> i32 {
        let stride = padded(dim);
        let mut best = i32::MAX;
        for c in cells {
            if self.cell_labels[c] >= best {
                continue;
            }
            let bx = self.cell_boxes[c * 2 * stride..(c + 1) * 2 * stride].split_at(stride);
            if box_gap2((p, p), bx) > eps2 {
                continue;
            }
            if !self.in_lanes(dim) {
                for j in self.points_of(c) {
                    if self.core[j].load(Relaxed) {
                        let l = self.sorted_labels[j].load(Relaxed);
                        if l < best && sq_dist(p, self.point(dim, j)) <= eps2 {
                            best = l;
                        }
                    }
                }
                continue;
            }
            self.each_near(p, dim, self.points_of(c), eps2, |j| {
                if self.core[j].load(Relaxed) {
                    best = best.min(self.sorted_labels[j].load(Relaxed));
                }
                false
            });
        }
        if best == i32::MAX {
            NOISE
        } else {
            best
        }
    }

    /// The index of cell `c` among the sorted cells, if it is one.
    fn sorted_cell(&self, c: &[i64; 3]) -> Option<usize> {
        match &self.cells {
            Cells::Packed { keys, shifts } => {
                let g = &self.grid;
                let f: [i64; 3] = std::array::from_fn(|a| {
                    c[a].saturating_sub(g.lo[a]).saturating_add(REACH as i64)
                });
                if (0..3).any(|a| f[a] < 0 || f[a] > g.top[a]) {
                    return None;
                }
                keys.binary_search(&g.key(c, *shifts)).ok()
            }
            Cells::Wide(cells) => cells.binary_search(c).ok(),
        }
    }

    /// The runs of sorted cells within REACH of cell `c` on every grid axis (of any cell,
    /// sorted or not), into `out`.
    fn runs_around(&self, c: [i64; 3], out: &mut Runs) {
        out.len = 0;
        let r = REACH as i64;
        let mut push = |a: usize, b: usize| {
            if a < b {
                out.runs[out.len as usize] = (a as u32, b as u32);
                out.len += 1;
            }
        };
        match &self.cells {
            Cells::Packed { keys, shifts } => {
                // The cell's fields (see `sort`); outside 0 ..= top on an axis, no sorted cell
                // lies within REACH of it.
                let g = &self.grid;
                let f: [i64; 3] =
                    std::array::from_fn(|a| c[a].saturating_sub(g.lo[a]).saturating_add(r));
                if (0..3).any(|a| f[a] < 0 || f[a] > g.top[a]) {
                    return;
                }
                let (z0, z1) = ((f[2] - r).max(0), (f[2] + r).min(g.top[2]));
                let pack = |x: i64, y: i64, z: i64| {
                    (x as u64) << shifts[0] | (y as u64) << shifts[1] | z as u64
                };
                for (dx, dy) in column_offsets() {
                    let (x, y) = (f[0] + dx, f[1] + dy);
                    if x < 0 || y < 0 || x > g.top[0] || y > g.top[1] {
                        continue;
                    }
                    match self.columns.column(x as usize, y as usize) {
                        Some(cells) => {
                            let (mut a, mut b) = (cells.start, cells.start);
                            for &key in &keys[cells] {
                                let zk = fields(key, *shifts)[2] as i64;
                                a += usize::from(zk < z0);
                                b += usize::from(zk <= z1);
                            }
                            push(a, b);
                        }
                        None if self.columns.is_built() => {}
                        None => push(
                            keys.partition_point(|&k| k < pack(x, y, z0)),
                            keys.partition_point(|&k| k <= pack(x, y, z1)),
                        ),
                    }
                }
            }
            Cells::Wide(cells) => {
                for (dx, dy) in column_offsets() {
                    let (x, y) = (c[0].saturating_add(dx), c[1].saturating_add(dy));
                    let (lo, hi) = (
                        [x, y, c[2].saturating_sub(r)],
                        [x, y, c[2].saturating_add(r)],
                    );
                    push(
                        cells.partition_point(|k| *k < lo),
                        cells.partition_point(|k| *k <= hi),
                    );
                }
            }
        }
    }
}

/// The columns of packed cells (their first two fields) that lie within REACH of a column
/// with a core point, as a map over both fields: a border-only point outside them has no core
/// within eps, and needs no look-up of its neighbour cells.
#[derive(Debug, Default)]
struct NearCores {
    /// Per x field, per y field; empty where no map was made (any point may be near).
    map: Vec<bool>,
    y_len: usize,
    /// The fields' lowest cells (the grid's lowest less REACH), and the highest z field.
    lo: [i64; 3],
    z_top: i64,
}

impl NearCores {
    fn build(&mut self, d: &Dbscan) {
        self.map.clear();
        let Cells::Packed { keys, shifts } = &d.cells else {
            return;
        };
        let (x_len, y_len) = (d.grid.top[0] as usize + 1, d.grid.top[1] as usize + 1);
        if x_len.saturating_mul(y_len) > MAX_COLUMN_TABLE {
            return;
        }
        self.map.resize(x_len * y_len, false);
        self.y_len = y_len;
        self.lo = d.grid.lo.map(|lo| lo - REACH as i64);
        self.z_top = d.grid.top[2];
        for (&key, &(rep, _)) in keys.iter().zip(&d.cell_state) {
            if rep == NO_CORE {
                continue;
            }
            let [x, y, _] = fields(key, *shifts);
            for xx in x - REACH..=x + REACH {
                self.map[xx * y_len + y - REACH..=xx * y_len + y + REACH].fill(true);
            }
        }
    }

    /// Whether a map was made: then every cell [`Self::is_near`] passes has its three fields
    /// in range, and so a packed key.
    fn is_built(&self) -> bool {
        !self.map.is_empty()
    }

    /// Whether cell `c` may have a core within REACH cells.
    #[inline]
    fn is_near(&self, c: [i64; 3]) -> bool {
        if self.map.is_empty() {
            return true;
        }
        let [x, y, z] = std::array::from_fn(|a| c[a].wrapping_sub(self.lo[a]));
        (0..(self.map.len() / self.y_len) as i64).contains(&x)
            && (0..self.y_len as i64).contains(&y)
            && (0..=self.z_top).contains(&z)
            && self.map[x as usize * self.y_len + y as usize]
    }
}

/// The grid of a sort: its axes, its cells' side, and (for packed keys) where each axis's field
/// starts and ends.
#[derive(Clone, Copy, Debug, Default)]
struct Grid {
    /// The feature coordinates of the grid axes (0 for one past the feature dimension).
    axes: [usize; 3],
    /// Per grid axis, cells per unit of its coordinate (0 for one past the dimension).
    scale: [f64; 3],
    /// The lowest cell coordinate of the sorted points, per axis.
    lo: [i64; 3],
    /// The highest field value of a cell within REACH of a sorted one, per axis: its span
    /// plus 2·REACH.
    top: [i64; 3],
}

impl Grid {
    /// A grid over `axes` (up to three) of `per_side` cells per unit, its bounds unset.
    fn over(axes: &[usize], per_side: f64) -> Self {
        Self {
            axes: std::array::from_fn(|a| axes.get(a).copied().unwrap_or(0)),
            scale: std::array::from_fn(|a| if a < axes.len() { per_side } else { 0.0 }),
            ..Self::default()
        }
    }

    /// The packed key of cell `c` (see `Dbscan::sort`), whose fields must be in range.
    #[inline]
    fn key(&self, c: &[i64; 3], shifts: [u32; 3]) -> u64 {
        (0..3).fold(0u64, |key, a| {
            key | ((c[a] - self.lo[a] + REACH as i64) as u64) << shifts[a]
        })
    }

    /// The cell of a point (its coordinates on the grid axes, 0 on the missing ones, whose
    /// scale is 0: the features are finite). Three independent products, without a branch:
    /// a Sim4D `rare` frame's 16k border-only points took 0.45 ms on one thread against 1.05
    /// with a division per axis, in a call that was not inlined.
    #[inline]
    fn cell(&self, p: &[f32]) -> [i64; 3] {
        self.cell_at(std::array::from_fn(|a| p[self.axes[a]]))
    }

    /// The cell at coordinates `x` on the grid axes (any value on a missing one).
    #[inline]
    fn cell_at(&self, x: [f32; 3]) -> [i64; 3] {
        std::array::from_fn(|a| floor(x[a] as f64 * self.scale[a]))
    }
}

/// Which of the 8 points `q` (16 floats each) lie within `eps2` (squared) of `p` (16 floats),
/// as bits 0–7: the distances of [`sq_dist`] (each the same float: both halves' squares per
/// lane, added, then the lanes summed as its tree, here 8 points at once), compared in one
/// register.
///
/// # Safety
/// The CPU has AVX2; `p` holds 16 floats and `q` 128.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn near_16x8(p: &[f32], q: &[f32], eps2: f32) -> u32 {
    use std::arch::x86_64::*;
    assert!(p.len() == 16 && q.len() == 128);
    let (p0, p1) = (
        _mm256_loadu_ps(p.as_ptr()),
        _mm256_loadu_ps(p.as_ptr().add(8)),
    );
    // Per point, lane k: (p_k − q_k)² + (p_{k+8} − q_{k+8})², as sq_dist's accumulator.
    let mut acc = [_mm256_setzero_ps(); 8];
    for (j, a) in acc.iter_mut().enumerate() {
        let r = q.as_ptr().add(16 * j);
        let d0 = _mm256_sub_ps(p0, _mm256_loadu_ps(r));
        let d1 = _mm256_sub_ps(p1, _mm256_loadu_ps(r.add(8)));
        *a = _mm256_add_ps(_mm256_mul_ps(d0, d0), _mm256_mul_ps(d1, d1));
    }
    let d = tree_sums8(&acc);
    let within = _mm256_cmp_ps::<_CMP_LE_OQ>(d, _mm256_set1_ps(eps2));
    _mm256_movemask_ps(within) as u32
}

/// The non-empty cells of a [`Dbscan`] grid, in sorted order.
#[derive(Debug)]
enum Cells {
    /// Each cell packed into one u64 (the usual case): its three fields, each `c − lo + REACH`
    /// of its axis, at these shifts.
    Packed { keys: Vec<u64>, shifts: [u32; 3] },
    /// Coordinates, where the three axes' spans need more than 63 bits together.
    Wide(Vec<[i64; 3]>),
}

impl Default for Cells {
    fn default() -> Self {
        Self::Packed {
            keys: Vec::new(),
            shifts: [0; 3],
        }
    }
}

/// The distinct keys of `sorted`, in order, into `cells`, and the position of each one's first
/// occurrence onto `start`.
fn distinct<K: Copy + PartialEq>(
    sorted: impl Iterator<Item = K>,
    cells: &mut Vec<K>,
    start: &mut Vec<u32>,
) {
    cells.clear();
    for (pos, key) in sorted.enumerate() {
        if cells.last() != Some(&key) {
            cells.push(key);
            start.push(pos as u32);
        }
    }
}

/// The neighbour runs of every cell of `cells` (sorted keys, `moved(key, d)` the key of the
/// cell d away) into `out`. Cells with the same first two coordinates are contiguous in sorted
/// order, and each column offset maps the sorted cells to increasing keys, so one forward sweep
/// per offset finds all bounds (after one binary search per chunk).
fn find_runs<K: Copy + Ord + Send + Sync>(
    cells: &[K],
    out: &mut [Runs],
    moved: impl Fn(&K, [i64; 3]) -> K + Sync,
) {
    let r = REACH as i64;
    out.par_chunks_mut(RUNS_CHUNK)
        .zip(cells.par_chunks(RUNS_CHUNK))
        .for_each(|(out, chunk)| {
            for o in out.iter_mut() {
                o.len = 0;
            }
            for (dx, dy) in column_offsets() {
                let lo0 = moved(&chunk[0], [dx, dy, -r]);
                let mut a = cells.partition_point(|k| *k < lo0);
                let mut b = a;
                for (o, c) in out.iter_mut().zip(chunk) {
                    let (lo, hi) = (moved(c, [dx, dy, -r]), moved(c, [dx, dy, r]));
                    while a < cells.len() && cells[a] < lo {
                        a += 1;
                    }
                    b = b.max(a);
                    while b < cells.len() && cells[b] <= hi {
                        b += 1;
                    }
                    if a < b {
                        o.runs[o.len as usize] = (a as u32, b as u32);
                        o.len += 1;
                    }
                }
            }
        });
}

/// Cells per task when their neighbour runs are found (either way).
const RUNS_CHUNK: usize = 512;

/// The (x, y) offsets of a cell's neighbour columns, in the order their runs are stored: the
/// cell's own column first (core counting usually stops inside it).
fn column_offsets() -> impl Iterator<Item = (i64, i64)> {
    let r = REACH as i64;
    std::iter::once((0, 0)).chain(
        (-r..=r)
            .flat_map(move |dx| (-r..=r).map(move |dy| (dx, dy)))
            .filter(|&d| d != (0, 0)),
    )
}

/// Sort (key, index) pairs by the low `bits` bits of the key, stably (least significant digit
/// first, in as few passes of up to 12 bits as cover them, every pass's counts taken in one
/// read): pairs built in index order come out ordered by (key, index). 17k random keys of 24
/// bits, as a frame's DBSCAN sorts, took 0.14 ms against 0.26 in three passes of 11 bits, each
/// counted on its own (the best of 200 calls).
fn radix_sort(keys: &mut Vec<(u64, u32)>, tmp: &mut Vec<(u64, u32)>, bits: u32) {
    const MOST: u32 = 12;
    let passes = bits.div_ceil(MOST);
    if passes == 0 {
        return;
    }
    let digit_bits = bits.div_ceil(passes);
    let mask = (1u64 << digit_bits) - 1;
    // Every pass's counts, then (pass by pass) where each digit's run starts; the keys number
    // fewer than 2^32 (see `Dbscan::run_with_borders`).
    let mut counts = vec![[0u32; 1 << MOST]; passes as usize];
    for &(k, _) in keys.iter() {
        for (p, c) in counts.iter_mut().enumerate() {
            c[((k >> (p as u32 * digit_bits)) & mask) as usize] += 1;
        }
    }
    tmp.resize(keys.len(), (0, 0));
    for (p, c) in counts.iter_mut().enumerate() {
        let shift = p as u32 * digit_bits;
        let mut at = 0;
        for c in c.iter_mut() {
            (*c, at) = (at, at + *c);
        }
        for &e in keys.iter() {
            let d = ((e.0 >> shift) & mask) as usize;
            tmp[c[d] as usize] = e;
            c[d] += 1;
        }
        std::mem::swap(keys, tmp);
    }
}

/// The (up to) three coordinates with the widest spread: the grid over them separates the most
/// points (the metric axes for a trained model's features; embedding axes where they spread
/// more, as with random weights). The spread comes from at most 4,096 evenly strided points:
/// the choice only steers the speed, never the clusters (the full distance decides), and over
/// every point it took 0.27 ms of a 37k-point frame.
fn grid_axes(features: &[f32], dim: usize) -> Vec<usize> {
    if dim <= 3 {
        return (0..dim).collect();
    }
    let n = features.len() / dim;
    let (mut sum, mut sq, mut count) = (vec![0f64; dim], vec![0f64; dim], 0usize);
    for p in features.chunks_exact(dim).step_by(n.div_ceil(4096).max(1)) {
        for k in 0..dim {
            sum[k] += p[k] as f64;
            sq[k] += p[k] as f64 * p[k] as f64;
        }
        count += 1;
    }
    let m = count.max(1) as f64;
    let var = |k: usize| sq[k] / m - (sum[k] / m).powi(2);
    let mut axes: Vec<usize> = (0..dim).collect();
    axes.sort_by(|&a, &b| var(b).total_cmp(&var(a)).then(a.cmp(&b)));
    axes.truncate(3);
    axes
}

/// Cells of side eps / REACH: a point's neighbours lie within REACH cells of its own on each
/// grid axis. With 2, the (5 eps / 2)³ searched hold 58 % of the points that 3 eps-sized cells
/// per axis hold.
const REACH: usize = 2;

/// The packed cells' columns (cells with the same first two fields) in a dense table, when
/// the fields' ranges are small enough: per (x, y) field pair the column's number, and per
/// column where its cells start. A cell's neighbour run in a column is then a look-up and a
/// count over the column's few cells, without a branch, where [`find_runs`] sweeps the sorted
/// keys.
#[derive(Debug, Default)]
struct ColumnTable {
    /// Per x field, per y field: the column's number; an empty place holds 0, the number of
    /// a column without cells.
    table: Vec<u32>,
    /// Per column, the empty one first: its first cell; one extra entry closes the last.
    start: Vec<u32>,
    y_len: usize,
}

/// The most entries [`ColumnTable::table`] may have (4 MiB).
const MAX_COLUMN_TABLE: usize = 1 << 20;

/// The three fields of a packed cell key (see `Dbscan::sort`): shifts[0] and shifts[1] are
/// where the first and second start, the third fills the bits below.
fn fields(key: u64, shifts: [u32; 3]) -> [usize; 3] {
    let below = |bits: u32| (1u64 << bits) - 1;
    [
        (key >> shifts[0]) as usize,
        ((key >> shifts[1]) & below(shifts[0] - shifts[1])) as usize,
        (key & below(shifts[1])) as usize,
    ]
}

impl ColumnTable {
    /// Fill the table for `keys` (sorted, packed with `shifts`); false, and the table left
    /// empty, where the fields' ranges make it too large.
    fn build(&mut self, keys: &[u64], shifts: [u32; 3]) -> bool {
        let Some(&last) = keys.last() else {
            return false;
        };
        // Every neighbour's field is at most REACH above a cell's (and never below 0: a
        // field holds c − lo + REACH).
        let x_len = fields(last, shifts)[0] + REACH + 1;
        let y_len = keys
            .iter()
            .map(|&k| fields(k, shifts)[1])
            .max()
            .unwrap_or(0)
            + REACH
            + 1;
        self.table.clear();
        self.start.clear();
        if x_len.saturating_mul(y_len) > MAX_COLUMN_TABLE {
            return false;
        }
        self.table.resize(x_len * y_len, 0);
        // Column 0 is [0, 0): it ends where the first real one starts.
        self.start.push(0);
        for (i, &k) in keys.iter().enumerate() {
            if i == 0 || k >> shifts[1] != keys[i - 1] >> shifts[1] {
                let [x, y, _] = fields(k, shifts);
                self.table[x * y_len + y] = self.start.len() as u32;
                self.start.push(i as u32);
            }
        }
        self.start.push(keys.len() as u32);
        self.y_len = y_len;
        true
    }

    /// Whether the last [`Self::build`] filled the table.
    fn is_built(&self) -> bool {
        !self.table.is_empty()
    }

    /// The sorted cells of the column at fields (x, y), where the table is built and holds
    /// that place (an empty range for a place without cells).
    fn column(&self, x: usize, y: usize) -> Option<std::ops::Range<usize>> {
        if !self.is_built() || y >= self.y_len {
            return None;
        }
        let c = *self.table.get(x * self.y_len + y)? as usize;
        Some(self.start[c] as usize..self.start[c + 1] as usize)
    }

    /// [`find_runs`] by look-ups in the table: the same runs in the same order.
    fn find_runs(&self, keys: &[u64], shifts: [u32; 3], out: &mut [Runs]) {
        let columns: Vec<(i64, i64)> = column_offsets().collect();
        out.par_chunks_mut(RUNS_CHUNK)
            .zip(keys.par_chunks(RUNS_CHUNK))
            .for_each(|(out, chunk)| {
                for (o, &k) in out.iter_mut().zip(chunk) {
                    let [x, y, z] = fields(k, shifts);
                    o.len = 0;
                    for &(dx, dy) in &columns {
                        let (cx, cy) = ((x as i64 + dx) as usize, (y as i64 + dy) as usize);
                        let c = self.table[cx * self.y_len + cy] as usize;
                        // The column's cells within REACH of z, counted; the run is stored
                        // in any case and kept when it is not empty.
                        let (first, end) = (self.start[c], self.start[c + 1]);
                        let (mut a, mut b) = (first, first);
                        for &key in &keys[first as usize..end as usize] {
                            let zk = fields(key, shifts)[2];
                            a += u32::from(zk + REACH < z);
                            b += u32::from(zk <= z + REACH);
                        }
                        o.runs[o.len as usize] = (a, b);
                        o.len += u8::from(a < b);
                    }
                }
            });
    }
}

/// Up to (2·REACH + 1)² runs `[first, end)` of sorted cells, each contiguous in sorted order.
#[derive(Clone, Copy, Debug)]
struct Runs {
    len: u8,
    runs: [(u32, u32); (2 * REACH + 1) * (2 * REACH + 1)],
}

impl Default for Runs {
    fn default() -> Self {
        Self {
            len: 0,
            runs: [(0, 0); (2 * REACH + 1) * (2 * REACH + 1)],
        }
    }
}

fn resize_with<T>(v: &mut Vec<T>, n: usize, f: impl FnMut() -> T) {
    v.truncate(n);
    let more = n - v.len();
    v.extend(std::iter::repeat_with(f).take(more));
}

fn check(features: &[f32], dim: usize, eps: f32, min_points: usize) -> Result<()> {
    if dim == 0 || dim > MAX_DIM {
        return Err(Error::InvalidArgument(format!(
            "feature dimension {dim} is outside 1..={MAX_DIM}"
        )));
    }
    if features.len() % dim != 0 {
        return Err(Error::InvalidArgument(format!(
            "{} feature values is not a whole number of {dim}-dimensional points",
            features.len()
        )));
    }
    if !(eps.is_finite() && eps > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "eps must be finite and > 0, got {eps}"
        )));
    }
    if min_points == 0 {
        return Err(Error::InvalidArgument(
            "min_points must be at least 1".into(),
        ));
    }
    // Blocks tested without a branch per value (vectorised), then the bad one searched.
    let finite = |v: &f32| v.is_finite();
    let block = features
        .chunks(256)
        .position(|c| !c.iter().fold(true, |all, v| all & finite(v)));
    if let Some(i) = block.map(|b| {
        b * 256
            + features[b * 256..]
                .iter()
                .position(|v| !finite(v))
                .expect("a value that is not finite")
    }) {
        return Err(Error::InvalidArgument(format!(
            "feature {} of point {} is not finite ({})",
            i % dim,
            i / dim,
            features[i]
        )));
    }
    if features.len() / dim >= u32::MAX as usize {
        return Err(Error::InvalidArgument("more than 2^32 − 2 points".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook O(n²) algorithm, written as scikit-learn's `dbscan_inner` runs it.
    fn reference(features: &[f32], dim: usize, eps: f32, min_points: usize) -> Vec<i32> {
        let n = features.len() / dim;
        let pt = |i: usize| &features[i * dim..(i + 1) * dim];
        let d2 =
            |a: &[f32], b: &[f32]| -> f32 { a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum() };
        let nb: Vec<Vec<usize>> = (0..n)
            .map(|i| (0..n).filter(|&j| d2(pt(i), pt(j)) <= eps * eps).collect())
            .collect();
        let core: Vec<bool> = nb.iter().map(|v| v.len() >= min_points).collect();
        let mut labels = vec![-1; n];
        let mut label = 0;
        for start in 0..n {
            if labels[start] != -1 || !core[start] {
                continue;
            }
            let mut stack = vec![start];
            while let Some(i) = stack.pop() {
                if labels[i] != -1 {
                    continue;
                }
                labels[i] = label;
                if core[i] {
                    stack.extend(nb[i].iter().copied().filter(|&j| labels[j] == -1));
                }
            }
            label += 1;
        }
        labels
    }

    /// [`reference`] on `features`, then each of `border_only` labelled by the lowest label
    /// among the core points of `features` within eps (noise where none is).
    fn reference_with_borders(
        features: &[f32],
        border_only: &[f32],
        dim: usize,
        eps: f32,
        min_points: usize,
    ) -> Vec<i32> {
        let mut labels = reference(features, dim, eps, min_points);
        let d2 =
            |a: &[f32], b: &[f32]| -> f32 { a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum() };
        let rows: Vec<&[f32]> = features.chunks_exact(dim).collect();
        let core: Vec<bool> = rows
            .iter()
            .map(|p| rows.iter().filter(|q| d2(p, q) <= eps * eps).count() >= min_points)
            .collect();
        for q in border_only.chunks_exact(dim) {
            let best = (0..rows.len())
                .filter(|&j| core[j] && d2(q, rows[j]) <= eps * eps)
                .map(|j| labels[j])
                .min();
            labels.push(best.unwrap_or(NOISE));
        }
        labels
    }

    /// Every third point of `f` (`dim` wide) moved to a second list.
    fn every_third(f: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
        let (mut main, mut third) = (Vec::new(), Vec::new());
        for (i, p) in f.chunks_exact(dim).enumerate() {
            if i % 3 == 2 { &mut third } else { &mut main }.extend_from_slice(p);
        }
        (main, third)
    }

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32) / (1u64 << 24) as f32
    }

    #[test]
    fn matches_the_quadratic_reference_on_random_data() {
        let mut seed = 42;
        let mut reused = Dbscan::default();
        reused.run(&[5.0; 90], 3, 0.5, 2).unwrap();
        for (dim, n, eps, minp, far) in [
            (2, 400, 0.06, 4, false),
            (3, 600, 0.1, 5, false),
            (11, 300, 0.5, 3, false),
            (1, 200, 0.01, 2, false),
            (3, 3000, 0.03, 5, false),
            (5, 1500, 0.08, 4, false),
            (3, 3000, 0.03, 5, true),
        ] {
            // Blobs plus uniform noise, so that core, border and noise points all occur; with
            // `far`, one blob 300 away on two axes, too far for the dense column table.
            let mut f = Vec::with_capacity(n * dim);
            for i in 0..n {
                let centre = (i % 5) as f32 * 0.2;
                for k in 0..dim {
                    let v = if i % 4 == 0 {
                        lcg(&mut seed)
                    } else {
                        centre + 0.05 * lcg(&mut seed)
                    };
                    let shift = if far && i % 5 == 1 && k < 2 {
                        300.0
                    } else {
                        0.0
                    };
                    f.push(v + shift);
                }
            }
            let got = dbscan(&f, dim, eps, minp).unwrap();
            let want = reference(&f, dim, eps, minp);
            assert_eq!(got, want, "dim {dim}");
            // A reused workspace (last used on other data) gives the same labels.
            assert_eq!(
                reused.run(&f, dim, eps, minp).unwrap(),
                &want[..],
                "dim {dim}, reused"
            );
            assert!(
                got.contains(&NOISE) && got.iter().any(|&l| l > 0),
                "dim {dim}: degenerate case"
            );
            // Both ways to the neighbour runs are taken.
            assert_eq!(reused.columns.table.is_empty(), far, "dim {dim}");
            // A third of the points only as borders: neither counted nor core.
            let (main, third) = every_third(&f, dim);
            let want = reference_with_borders(&main, &third, dim, eps, minp);
            let got = reused
                .run_with_borders(&main, &third, dim, eps, minp)
                .unwrap();
            assert_eq!(got, &want[..], "dim {dim}, border-only");
            let extra = &got[main.len() / dim..];
            assert!(
                extra.contains(&NOISE) && extra.iter().any(|&l| l > 0),
                "dim {dim}: border-only degenerate"
            );
        }
    }

    #[test]
    fn a_pair_two_cells_apart_on_any_grid_axis_is_found() {
        // Cells are eps / 2 wide: a pair 0.99 eps apart from 0.24 eps to 1.23 eps lies in cells
        // 0 and 2 of that axis. Six spread points (noise) give the three axes different spreads,
        // so that the pair's axis is each of the key's three fields in turn; at the larger eps
        // the columns fit the dense table, at the smaller they do not.
        for eps in [0.5f32, 0.01] {
            for axis in 0..3 {
                let mut f = Vec::new();
                for (k, v) in [
                    (0, 10.0),
                    (0, -10.0),
                    (1, 6.0),
                    (1, -6.0),
                    (2, 3.0),
                    (2, -3.0),
                ] {
                    let mut p = [0f32; 3];
                    p[k] = v;
                    f.extend(p);
                }
                let mut p = [0.1 * eps; 3];
                p[axis] = 0.24 * eps;
                f.extend(p);
                p[axis] = 1.23 * eps;
                f.extend(p);
                let mut d = Dbscan::default();
                let got = d.run(&f, 3, eps, 2).unwrap();
                assert_eq!(
                    got,
                    &[-1, -1, -1, -1, -1, -1, 0, 0],
                    "eps {eps}, axis {axis}"
                );
                assert_eq!(d.columns.table.is_empty(), eps < 0.1, "eps {eps}");
            }
        }
    }

    #[test]
    fn radix_sort_orders_by_key_then_index() {
        let mut x = 17u64;
        for (n, bits) in [
            (0, 5),
            (1, 0),
            (1000, 7),
            (5000, 20),
            (4000, 25),
            (3000, 63),
        ] {
            // At 7 bits, 1000 keys hold many ties, which must stay in index order.
            let mut keys: Vec<(u64, u32)> = (0..n)
                .map(|i| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 1) & ((1u64 << bits) - 1), i as u32)
                })
                .collect();
            let mut want = keys.clone();
            want.sort_unstable();
            radix_sort(&mut keys, &mut Vec::new(), bits);
            assert_eq!(keys, want, "{n} keys of {bits} bits");
        }
    }

    #[test]
    fn cells_too_spread_to_pack_into_one_key_sort_the_long_way() {
        // Half the blobs 10^5 away on every axis: at eps / 2 = 0.025 that is 4·10^6 cells
        // (22 bits) per axis, 66 bits for a key.
        let mut seed = 7;
        let mut f = Vec::new();
        for i in 0..400 {
            let far = if i % 2 == 0 { 1e5 } else { 0.0 };
            let centre = (i % 5) as f32 * 0.2;
            for k in 0..3 {
                let v = if i % 4 == 1 {
                    lcg(&mut seed)
                } else {
                    centre + 0.05 * lcg(&mut seed)
                };
                f.push(v + far * (k + 1) as f32);
            }
        }
        let got = dbscan(&f, 3, 0.05, 4).unwrap();
        assert_eq!(got, reference(&f, 3, 0.05, 4));
        assert!(got.contains(&NOISE) && got.iter().any(|&l| l > 4));
        let (main, third) = every_third(&f, 3);
        let mut d = Dbscan::default();
        let got = d
            .run_with_borders(&main, &third, 3, 0.05, 4)
            .unwrap()
            .to_vec();
        assert!(matches!(d.cells, Cells::Wide(_)));
        assert_eq!(got, reference_with_borders(&main, &third, 3, 0.05, 4));
    }

    #[test]
    fn border_only_points_just_past_the_grid_s_ends_find_their_cores() {
        // A cluster on a 3 × 3 × 3 lattice 0.1 apart (eps 0.25): the grid's cells span it, and
        // border-only points beyond its ends on each axis, 0.24 and 0.26 from its nearest
        // point, lie in the cells REACH past the last sorted one, or one more: the first join,
        // the second are noise.
        let eps = 0.25;
        let lattice: Vec<f32> = (0..27)
            .flat_map(|i| [i % 3, i / 3 % 3, i / 9].map(|c| 0.1 * c as f32))
            .collect();
        let mut border = Vec::new();
        for axis in 0..3 {
            for (from, sign) in [(0.0, -1.0), (0.2, 1.0)] {
                for gap in [0.24, 0.26] {
                    let mut p = [0.1f32; 3];
                    p[axis] = from + sign * gap;
                    border.extend(p);
                }
            }
        }
        let got = Dbscan::default()
            .run_with_borders(&lattice, &border, 3, eps, 4)
            .unwrap()
            .to_vec();
        assert_eq!(got, reference_with_borders(&lattice, &border, 3, eps, 4));
        assert_eq!(&got[..27], &[0; 27]);
        assert_eq!(&got[27..], &[0, NOISE].repeat(6));
    }

    #[test]
    fn border_only_points_never_join_two_clusters() {
        // Two rows of points 0.1 apart, 0.5 from each other; the gap is bridged by points 0.1
        // apart that may only be borders: the rows stay two clusters, and the bridge's points
        // join the nearer row's, or none in the middle.
        let row = |x0: f32| (0..6).flat_map(move |i| [x0 + 0.1 * i as f32, 0.0]);
        let rows: Vec<f32> = row(0.0).chain(row(1.0)).collect();
        let bridge: Vec<f32> = (0..4).flat_map(|i| [0.6 + 0.1 * i as f32, 0.0]).collect();
        let mut d = Dbscan::default();
        let got = d
            .run_with_borders(&rows, &bridge, 2, 0.15, 2)
            .unwrap()
            .to_vec();
        assert_eq!(&got[..12], &[0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]);
        assert_eq!(&got[12..], &[0, NOISE, NOISE, 1]);
        // As ordinary points, the bridge joins them.
        let all = [rows.clone(), bridge.clone()].concat();
        assert!(dbscan(&all, 2, 0.15, 2).unwrap().iter().all(|&l| l == 0));
        // Border-only points beside no points at all, and bad ones, refused by name.
        assert_eq!(
            d.run_with_borders(&[], &bridge, 2, 0.15, 2).unwrap(),
            &[NOISE; 4]
        );
        let err = d
            .run_with_borders(&rows, &[0.0, f32::NAN], 2, 0.15, 2)
            .unwrap_err();
        assert!(err.to_string().contains("border-only points"), "{err}");
        assert_eq!(d.run(&rows, 2, 0.15, 2).unwrap().len(), 12);
    }

    #[test]
    fn a_cell_made_one_component_by_a_neighbour_still_links_the_next() {
        // dim 4, eps 1, grid over x, y, z (the far blobs give them the widest spread), cells of
        // side 0.5. Cell A = (0, 0, 0) holds two blobs apart in w (two components); the chain
        // in cell (1, 0, 0) joins them; blob B in cell (1, 1, 0) touches only the first of
        // them. A meets the chain's cell before B's, so when it meets B it is one component,
        // B is another, and one edge must still link them.
        let mut f: Vec<f32> = Vec::new();
        let mut blob = |c: [f32; 4]| {
            for i in 0..5 {
                let d = 0.002 * i as f32;
                f.extend_from_slice(&[c[0] + d, c[1] - d, c[2] + d, c[3] - d]);
            }
        };
        blob([0.4, 0.4, 0.1, 0.0]); // a1
        blob([0.2, 0.2, 0.2, 3.0]); // a2
        blob([0.6, 0.6, 0.1, -0.6]); // B
        blob([60.0, 60.0, 60.0, 0.0]);
        blob([-60.0, -60.0, -60.0, 0.0]);
        for w in [0.7, 1.4, 2.1, 2.8] {
            f.extend_from_slice(&[0.7, 0.1, 0.1, w]);
        }
        let got = dbscan(&f, 4, 1.0, 3).unwrap();
        assert_eq!(got, reference(&f, 4, 1.0, 3));
        assert_eq!(got[0], got[10], "B joins a1's cluster");
        assert_eq!(got[0], got[5], "the chain joins a1 and a2");
    }

    #[test]
    fn objects_sharing_space_but_not_embedding_stay_apart() {
        // Eq. (2)-like features: three objects fill the same 1 m cube in xyz (dense: every
        // 3-D cell holds all three) and differ only in their 8 embedding dimensions, plus a
        // sparse chain that links two cells' worth of points across the cube. Exercises the
        // cell boxes, the "whole cell" shortcut and cells that hold several components.
        let mut seed = 7;
        let dim = 11;
        let mut f = Vec::new();
        for i in 0..3000 {
            let object = i % 3;
            for _ in 0..3 {
                f.push(lcg(&mut seed));
            }
            for k in 0..8 {
                let centre = if k == object { 1.5 } else { 0.0 };
                f.push(centre + 0.05 * lcg(&mut seed));
            }
        }
        for i in 0..40 {
            f.extend([0.05 * i as f32, 0.5, 0.5]);
            f.extend([0.75; 8]);
        }
        for (eps, minp) in [(0.2, 4), (0.12, 6), (0.08, 3)] {
            let got = dbscan(&f, dim, eps, minp).unwrap();
            let want = reference(&f, dim, eps, minp);
            assert_eq!(got, want, "eps {eps}, min_points {minp}");
            let clusters = want.iter().copied().max().unwrap() + 1;
            assert!(clusters >= 3, "eps {eps}: {clusters} clusters");
        }
    }

    #[test]
    fn border_point_joins_the_first_cluster() {
        // Two core groups on a line with a border point (x = 2.0) between them, reachable from both.
        let f = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 10.0];
        let labels = dbscan(&f, 1, 0.6, 3).unwrap();
        assert_eq!(labels, reference(&f, 1, 0.6, 3));
        assert_eq!(labels[9], NOISE);
        // Values exact in binary, so that the distances 0.5 are exactly eps.
        let f = [0.0, 0.25, 0.5, 1.0, 1.5, 1.75, 2.0];
        // 1.0 has 0.5 and 1.5 within 0.5 (plus itself): 3 ≥ 3 → core, so one cluster.
        assert_eq!(dbscan(&f, 1, 0.5, 3).unwrap(), vec![0; 7]);
        // With min_points 4, 1.0 is a border point of both clusters and joins the first.
        let l = dbscan(&f, 1, 0.5, 4).unwrap();
        assert_eq!(l, vec![0, 0, 0, 0, 1, 1, 1]);
    }

    #[test]
    fn two_cells_pruned_by_their_boxes_only_when_no_pair_is_within_eps() {
        // Two points in neighbouring cells (on the 3 widest axes, cells of eps / 2) whose
        // distance is eps² to the last bit when its lanes are added in sq_dist's tree, and one
        // ulp more when added one after another: the box test must add them as sq_dist does,
        // or it prunes a pair that is within eps (two clusters instead of one).
        let q = [
            -0.114_619_08_f32,
            -0.062_666_15,
            0.264_560_52,
            -0.179_278_08,
            0.292_931_35,
            0.154_983_52,
            -0.084_127_84,
            0.084_908_15,
            -0.071_411_07,
            -0.071_104_24,
            0.002_281_77,
        ];
        let eps = 0.503_461_6_f32;
        let mut f = vec![0.0; 11];
        f.extend_from_slice(&q);
        let d2 = sq_dist(&f[..11], &f[11..]);
        assert!(d2 <= eps * eps, "the pair is within eps");
        // Lane k holds q_k² + q_{k+8}², as the 16-float padded rows give it.
        let mut lanes = [0f32; 8];
        for (k, v) in q.iter().enumerate() {
            lanes[k % 8] += v * v;
        }
        let sequential: f32 = lanes.iter().sum();
        assert!(
            sequential > eps * eps,
            "one after another, the lanes round above eps²"
        );
        assert_eq!(dbscan(&f, 11, eps, 2).unwrap(), vec![0, 0]);
        assert_eq!(reference(&f, 11, eps, 2), vec![0, 0]);
    }

    #[test]
    fn box_gaps_in_avx2_registers_are_the_lanes_floats() {
        // Boxes of 16 floats (lo, hi) apart, overlapping or touching on each coordinate, and
        // with coordinates far from 0, where a different order of adds would round apart.
        let mut seed = 7;
        for case in 0..2000 {
            let mut side = || -> Vec<f32> {
                let scale = if case % 3 == 0 { 1e4 } else { 1.0 };
                (0..16).map(|_| scale * lcg(&mut seed)).collect()
            };
            let (a0, b0) = (side(), side());
            let widths: Vec<f32> = (0..16).map(|k| (k % 4) as f32 * 0.1).collect();
            let hi =
                |lo: &[f32]| -> Vec<f32> { lo.iter().zip(&widths).map(|(l, w)| l + w).collect() };
            let (a1, b1) = (hi(&a0), hi(&b0));
            let (a, b) = ((&a0[..], &a1[..]), (&b0[..], &b1[..]));
            let want = box_gap2_lanes(a, b);
            assert_eq!(box_gap2(a, b).to_bits(), want.to_bits(), "case {case}");
            assert_eq!(box_gap2((&a0, &a0), (&a0, &a0)), 0.0);
        }
    }

    #[test]
    fn distance_exactly_eps_is_a_neighbour_and_bad_input_is_refused() {
        let f = [0.0, 0.5, 1.0];
        assert_eq!(dbscan(&f, 1, 0.5, 2).unwrap(), vec![0, 0, 0]);
        assert!(dbscan(&f, 0, 0.5, 2).is_err());
        assert!(dbscan(&f, 2, 0.5, 2)
            .unwrap_err()
            .to_string()
            .contains("whole number"));
        assert!(dbscan(&f, 1, -1.0, 2).is_err());
        assert!(dbscan(&f, 1, 0.5, 0).is_err());
        assert!(dbscan(&[f32::NAN], 1, 0.5, 1)
            .unwrap_err()
            .to_string()
            .contains("not finite"));
        // Past the first blocks of 256 values: the message names the right point.
        let mut many = vec![0.25; 600 * 2];
        many[2 * 450 + 1] = f32::INFINITY;
        let e = dbscan(&many, 2, 0.5, 1).unwrap_err().to_string();
        assert!(e.contains("feature 1 of point 450 is not finite"), "{e}");
        assert_eq!(dbscan(&[], 3, 0.5, 1).unwrap(), Vec::<i32>::new());
    }
}
