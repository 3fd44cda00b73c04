//! Closed-set perception: each point is scored against the prototypes of its k nearest thing
//! anchors and every stuff prototype by eq. (1), and against the learned constant U; the argmax
//! is its instance, and U means "unknown". With a box gate (not in the paper, which predicts
//! boxes for supervision only), a thing anchor whose BEV box, grown by a margin, does not hold
//! the point drops out of its competitors.

use std::num::NonZero;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::decode::{Anchor, Prototype};
use crate::ground::{floor_per_square, GroundGrid};
#[cfg(target_arch = "x86_64")]
use crate::lanes::tree_sums8;
use crate::lanes::{bounds, sq_dist};

/// Where a point went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Assignment {
    /// Index into the thing prototypes.
    Thing(u32),
    /// Index into the stuff prototypes (stuff classes in config order).
    Stuff(u32),
    /// Closer to no prototype than U allows.
    Unknown,
}

/// Eq. (1): ŷ = −‖φ − μ‖² / (2σ²) − (F/2)·log σ².
pub fn association_score(phi: &[f32], proto: &Prototype) -> f32 {
    Scorer::new(proto, phi.len()).score(phi, &proto.mu)
}

/// Eq. (1) with the prototype's constants worked out once.
#[derive(Clone, Copy)]
struct Scorer {
    /// 1 / (2σ²)
    half_inv_var: f32,
    /// −(F/2)·log σ²
    offset: f32,
}

impl Scorer {
    fn new(proto: &Prototype, f: usize) -> Self {
        Self {
            half_inv_var: 0.5 * (-proto.log_var).exp(),
            offset: -0.5 * f as f32 * proto.log_var,
        }
    }

    #[inline]
    fn score(&self, phi: &[f32], mu: &[f32]) -> f32 {
        -sq_dist(phi, mu) * self.half_inv_var + self.offset
    }
}

/// One point's result: its assignment and, for a point assigned [`Assignment::Unknown`], the
/// softmax probability of U among its candidates (the confidence of an unknown instance is
/// their mean). Points assigned elsewhere carry `None`: the softmax is skipped for them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Association {
    pub assignment: Assignment,
    pub unknown_prob: Option<f32>,
}

/// Thing prototypes with the BEV object centre of their anchor.
pub struct ThingSet<'a> {
    pub centers: &'a [[f32; 2]],
    pub prototypes: &'a [Prototype],
    /// Where set, a point competes only with those of its k nearest anchors whose box holds it.
    pub gate: Option<BoxGate<'a>>,
}

/// The anchors' BEV boxes (one per thing prototype), each grown by `margin` (m) on every side.
#[derive(Clone, Copy)]
pub struct BoxGate<'a> {
    pub anchors: &'a [Anchor],
    pub margin: f32,
}

impl BoxGate<'_> {
    /// The anchors' grown boxes, in order.
    fn grown(&self) -> impl Iterator<Item = GrownBox> + '_ {
        self.anchors.iter().map(|a| GrownBox::new(a, self.margin))
    }
}

/// One grown box in its own frame: the centre, the heading's cosine and sine, and the half
/// length and half width.
#[derive(Clone, Copy)]
struct GrownBox {
    center: [f32; 2],
    cos_sin: [f32; 2],
    half: [f32; 2],
}

impl GrownBox {
    fn new(a: &Anchor, margin: f32) -> Self {
        let (s, c) = a.yaw.sin_cos();
        Self {
            center: a.center,
            cos_sin: [c, s],
            half: [0.5 * a.length + margin, 0.5 * a.width + margin],
        }
    }

    /// Whether the box holds `p` (its edges included), seen from above.
    fn holds(&self, p: &[f32; 3]) -> bool {
        let (dx, dy) = (p[0] - self.center[0], p[1] - self.center[1]);
        let [c, s] = self.cos_sin;
        ((dx * c + dy * s).abs() <= self.half[0]) & ((dy * c - dx * s).abs() <= self.half[1])
    }

    /// The circle around the centre that holds every point the box may hold: the centre and
    /// the squared radius (through its corners, a hair wider against [`Self::holds`]'
    /// rounding).
    fn circle(&self) -> ([f32; 2], f32) {
        let reach = a_hair_wider(self.half[0].hypot(self.half[1]));
        (self.center, reach * reach)
    }
}

/// A distance bound made a hair wider, against the rounding of the exact test it stands for.
fn a_hair_wider(d: f32) -> f32 {
    d * (1.0 + 1e-5) + 1e-4
}

/// Side of the cells over which the k nearest anchors are looked up (m).
const CELL: f32 = 2.0;

/// For every cell of a grid over the points, the anchors that can be among the k nearest of a
/// point in it: those within d_k + 2r of the cell centre, where d_k is the centre's k-th nearest
/// anchor distance and r the cell's half-diagonal (a point is within r of the centre, so its
/// own k-th distance is at most d_k + r, and any of its k nearest within d_k + 2r of the centre).
struct Candidates {
    origin: [f32; 2],
    cols: usize,
    rows: usize,
    /// CSR: cell c's anchors are `items[start[c]..start[c + 1]]`: its candidates, or, where
    /// `fixed[c]`, the k nearest of every point in it (ascending).
    start: Vec<u32>,
    items: Vec<u32>,
    fixed: Vec<bool>,
    /// Where a cell is not fixed: per quarter (−x−y, +x−y, −x+y, +x+y) the offset in
    /// `quarter_sets` of its k nearest when they are the same for all of its points, else
    /// [`NO_SET`].
    quarters: Vec<[u32; 4]>,
    quarter_sets: Vec<u32>,
    /// Per cell: its first [`RANKED`] candidates' centres, x and y side by side, padded with
    /// +∞ (at an infinite distance); read for the cells with no more candidates than that.
    short: Vec<[[f32; RANKED]; 2]>,
    k: usize,
}

/// Candidate lists up to this long find a point's k nearest by counting ranks in a block of
/// this many; longer ones by insertion into a sorted list of k.
const RANKED: usize = 8;

/// A quarter without a set of its own.
const NO_SET: u32 = u32::MAX;

/// The k nearest of `candidates` to `centre` (ascending index), when they are the k nearest of
/// every point of the square of half-side `half` around it: each of them nearer than each other
/// candidate at all four corners (a hair outside, against rounding). Where one anchor is nearer
/// than another is a half-plane, so the corners decide for the square.
fn fixed_set(
    centers: &[[f32; 2]],
    candidates: &[u32],
    centre: [f32; 2],
    half: f32,
    k: usize,
) -> Option<Vec<u32>> {
    let d2 = |a: u32, x: [f32; 2]| {
        let c = centers[a as usize];
        (x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2)
    };
    let mut by_centre = candidates.to_vec();
    by_centre.sort_by(|&a, &b| d2(a, centre).total_cmp(&d2(b, centre)).then(a.cmp(&b)));
    let (set, rest) = by_centre.split_at(k.min(by_centre.len()));
    let h = half + 1e-3;
    let corners =
        [[-h, -h], [-h, h], [h, -h], [h, h]].map(|o| [centre[0] + o[0], centre[1] + o[1]]);
    let fixed = set.iter().all(|&a| {
        rest.iter()
            .all(|&b| corners.iter().all(|&x| d2(a, x) < d2(b, x)))
    });
    fixed.then(|| {
        let mut set = set.to_vec();
        set.sort_unstable();
        set
    })
}

impl Candidates {
    /// The look-up of `points`' k nearest of `centers`. With the gate's `boxes`, a cell that
    /// none of them reaches gets no anchor: whichever were nearest, the gate would drop them.
    fn new(
        points: &[[f32; 3]],
        centers: &[[f32; 2]],
        k: usize,
        boxes: Option<&[GrownBox]>,
    ) -> Self {
        // The points' horizontal bounds.
        let (lo, hi) = bounds(points, 8192, |p| [p[0], p[1]]);
        let count = |a: usize| (((hi[a] - lo[a]) / CELL).floor() as usize + 1).min(4096);
        let (cols, rows) = (count(0), count(1));
        let tree = ImmutableKdTree::<f32, 2>::new_from_slice(centers)
            .expect("fewer than 2^32 anchors build a tree");
        let kk = NonZero::new(k).expect("k >= 1");
        let r = CELL * std::f32::consts::FRAC_1_SQRT_2;
        let circles: Option<Vec<([f32; 2], f32)>> =
            boxes.map(|b| b.iter().map(GrownBox::circle).collect());
        #[allow(clippy::type_complexity)]
        let lists: Vec<(Vec<u32>, bool, [Option<Vec<u32>>; 4])> = (0..cols * rows)
            .into_par_iter()
            .map(|c| {
                let (col, row) = (c % cols, c / cols);
                let q = [
                    lo[0] + (col as f32 + 0.5) * CELL,
                    lo[1] + (row as f32 + 0.5) * CELL,
                ];
                if let Some(circles) = &circles {
                    // The cell's extent; the last column and row also hold what lies past
                    // them (the grid has at most 4096 of each).
                    let side = |i: usize, n: usize, a: usize| {
                        let at = lo[a] + i as f32 * CELL;
                        (at, if i + 1 == n { f32::INFINITY } else { at + CELL })
                    };
                    let ((x0, x1), (y0, y1)) = (side(col, cols, 0), side(row, rows, 1));
                    // On a Sim4D `rare` sequence's frames (18 anchors, 1,320 cells), 126 cells
                    // are reached, and the cells' lists took 0.10 ms against 0.37 (in one
                    // process, frame by frame in turn).
                    let reached = |&(c, r2): &([f32; 2], f32)| {
                        let gap = |c: f32, lo: f32, hi: f32| (lo - c).max(c - hi).max(0.0);
                        gap(c[0], x0, x1).powi(2) + gap(c[1], y0, y1).powi(2) <= r2
                    };
                    if !circles.iter().any(reached) {
                        return (Vec::new(), true, [None, None, None, None]);
                    }
                }
                let nearest = tree
                    .query(&q)
                    .nearest_n::<SquaredEuclidean<f32>>(kk)
                    .execute();
                let dk = nearest.last().map_or(0.0, |n| n.distance.sqrt());
                // A hair more than the bound, against rounding; the exact choice is per point.
                let reach = a_hair_wider(dk + 2.0 * r);
                let mut v: Vec<u32> = tree
                    .query(&q)
                    .within::<SquaredEuclidean<f32>>(reach * reach)
                    .unsorted()
                    .without_distances()
                    .execute()
                    .iter()
                    .map(|h| h.item)
                    .collect();
                v.sort_unstable();
                if let Some(set) = fixed_set(centers, &v, q, 0.5 * CELL, k) {
                    return (set, true, [None, None, None, None]);
                }
                // Not one set for the whole cell: perhaps one per quarter of it.
                let quarters = [[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]].map(|o| {
                    let qc = [q[0] + o[0] * 0.25 * CELL, q[1] + o[1] * 0.25 * CELL];
                    fixed_set(centers, &v, qc, 0.25 * CELL, k)
                });
                (v, false, quarters)
            })
            .collect();
        let mut start = Vec::with_capacity(lists.len() + 1);
        let mut items = Vec::with_capacity(lists.iter().map(|l| l.0.len()).sum());
        let fixed = lists.iter().map(|l| l.1).collect();
        let mut quarters = Vec::with_capacity(lists.len());
        let mut quarter_sets = Vec::new();
        for (l, _, qs) in &lists {
            start.push(items.len() as u32);
            items.extend_from_slice(l);
            quarters.push(qs.each_ref().map(|q| match q {
                Some(set) => {
                    let at = quarter_sets.len() as u32;
                    quarter_sets.extend_from_slice(set);
                    at
                }
                None => NO_SET,
            }));
        }
        start.push(items.len() as u32);
        let short = lists
            .iter()
            .map(|(l, _, _)| {
                let mut xy = [[f32::INFINITY; RANKED]; 2];
                for (i, &t) in l.iter().take(RANKED).enumerate() {
                    (xy[0][i], xy[1][i]) = (centers[t as usize][0], centers[t as usize][1]);
                }
                xy
            })
            .collect();
        Self {
            origin: lo,
            cols,
            rows,
            start,
            items,
            fixed,
            quarters,
            quarter_sets,
            short,
            k,
        }
    }

    /// The k anchors nearest to `p`, in ascending index order: the cell's own set where it is
    /// the same for all of the cell's points, else searched among the cell's candidates.
    fn nearest<'a>(
        &'a self,
        p: &[f32; 3],
        centers: &[[f32; 2]],
        k: usize,
        near: &mut Vec<(f32, u32)>,
        out: &'a mut Vec<u32>,
    ) -> &'a [u32] {
        let c = self.cell_of(p);
        if self.fixed[c] {
            return self.list(c);
        }
        // The quarter of the cell the point is in.
        let half = |a: usize, n: usize| {
            let u = ((p[a] - self.origin[a]) / CELL).max(0.0);
            let i = (u as i32 as usize).min(n - 1);
            usize::from(u - i as f32 >= 0.5)
        };
        let at = self.quarters[c][half(1, self.rows) * 2 + half(0, self.cols)];
        if at != NO_SET {
            return &self.quarter_sets[at as usize..at as usize + self.k];
        }
        self.k_nearest(c, p, centers, k, near, out);
        out
    }

    /// The k anchors nearest to `p`, in cell `c` (by distance, then index), in ascending index
    /// order.
    fn k_nearest(
        &self,
        c: usize,
        p: &[f32; 3],
        centers: &[[f32; 2]],
        k: usize,
        near: &mut Vec<(f32, u32)>,
        out: &mut Vec<u32>,
    ) {
        let list = self.list(c);
        let d2 = |t: u32| {
            let q = centers[t as usize];
            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
        };
        out.clear();
        if list.len() <= RANKED {
            // A short list (the usual case): each candidate's rank among all of them (by
            // distance, then place in the list, which is ascending index), counted over a
            // padded block without branches; what is kept stays in ascending index.
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: AVX2 is there.
                let keep = unsafe { ranked_avx2(&self.short[c], p, list.len(), k) };
                out.extend(
                    (0..list.len())
                        .filter(|i| keep & (1 << i) != 0)
                        .map(|i| list[i]),
                );
                return;
            }
            let mut d = [f32::INFINITY; RANKED];
            for (d, &t) in d.iter_mut().zip(list) {
                *d = d2(t);
            }
            for (i, &t) in list.iter().enumerate() {
                let di = d[i];
                let rank: u32 = (0..RANKED)
                    .map(|j| u32::from((d[j] < di) | ((d[j] == di) & (j < i))))
                    .sum();
                if (rank as usize) < k {
                    out.push(t);
                }
            }
            return;
        }
        // A long one: the k best so far, best first (by distance, then index), each new one
        // inserted into that short sorted list.
        let before = |a: (f32, u32), b: (f32, u32)| a.0 < b.0 || (a.0 == b.0 && a.1 < b.1);
        near.clear();
        for &t in list {
            let c = (d2(t), t);
            if near.len() == k {
                if !before(c, near[k - 1]) {
                    continue;
                }
                near.pop();
            }
            let at = near.partition_point(|&n| before(n, c));
            near.insert(at, c);
        }
        out.extend(near.iter().map(|n| n.1));
        // Ascending prototype order makes ties resolve the same way every run.
        out.sort_unstable();
    }

    fn cell_of(&self, p: &[f32; 3]) -> usize {
        // Through i32 (one conversion instruction on x86-64, where usize needs a fix-up); the
        // value is at least 0, and saturates far above n − 1.
        let cell = |a: usize, n: usize| {
            (((p[a] - self.origin[a]) / CELL).max(0.0) as i32 as usize).min(n - 1)
        };
        cell(1, self.rows) * self.cols + cell(0, self.cols)
    }

    fn list(&self, c: usize) -> &[u32] {
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// Bit i set for each of the first `n` candidates of a cell (centres `xy`, x then y, padded
/// with +∞) whose rank among all 8 by squared distance to `p` (then place) is below `k`: the
/// distances and counts of [`Candidates::k_nearest`]'s short-list loop, 8 at a time.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn ranked_avx2(xy: &[[f32; RANKED]; 2], p: &[f32; 3], n: usize, k: usize) -> u32 {
    use std::arch::x86_64::*;
    // One 256-bit register holds the whole padded list.
    const { assert!(RANKED == 8) };
    let dx = _mm256_sub_ps(_mm256_set1_ps(p[0]), _mm256_loadu_ps(xy[0].as_ptr()));
    let dy = _mm256_sub_ps(_mm256_set1_ps(p[1]), _mm256_loadu_ps(xy[1].as_ptr()));
    let all = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
    let real = (1u32 << n) - 1;
    // k = 1 (the shipped model's): rank 0 is the first of the smallest, found by a minimum
    // across the lanes, where no distance is NaN (whose rank the loop below counts as 0).
    // The bench frame's k-nearest look-ups of 120k points (19k of them searched here) took
    // 1.81–1.82 thread-ms with it, 1.93–1.99 with the loop (three alternating runs).
    if k == 1
        && n > 0
        && _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(all, all)) as u32 & real == 0
    {
        let m = _mm256_min_ps(all, _mm256_permute2f128_ps::<1>(all, all));
        let m = _mm256_min_ps(m, _mm256_shuffle_ps::<0b0100_1110>(m, m));
        let m = _mm256_min_ps(m, _mm256_shuffle_ps::<0b1011_0001>(m, m));
        let at = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(all, m)) as u32 & real;
        return 1 << at.trailing_zeros();
    }
    let mut d = [0f32; RANKED];
    _mm256_storeu_ps(d.as_mut_ptr(), all);
    let mut keep = 0;
    for (i, &di) in d.iter().enumerate().take(n) {
        let x = _mm256_set1_ps(di);
        let below = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(all, x)) as u32;
        let tied = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(all, x)) as u32;
        let rank = (below | (tied & ((1 << i) - 1))).count_ones();
        keep |= u32::from((rank as usize) < k) << i;
    }
    keep
}

/// Per-thread buffers of [`associate`].
#[derive(Default)]
struct Work {
    /// (squared distance, anchor) of the candidates.
    near: Vec<(f32, u32)>,
    /// The k nearest, in ascending anchor order.
    chosen: Vec<u32>,
    /// A chunk's thing competitors, competitor-major like `rows`: row r holds every point's
    /// r-th nearest anchor (in ascending anchor order), or the index past the last anchor
    /// where a point has fewer.
    sets: Vec<u32>,
    /// A chunk's scores, competitor-major: row r holds competitor r's score of every point
    /// of the chunk (−∞ for a competitor a point lacks, and past the chunk's last point), so
    /// that the softmax runs across points, [`LANES`] at a time.
    rows: Vec<f32>,
}

/// Points per task of [`associate`] (a multiple of [`LANES`]).
const CHUNK: usize = 2048;

/// Width of the blocks the softmax runs in.
const LANES: usize = 8;

/// Scores below the largest by more than this contribute e^−87 or less: a float holds 0.
const EXP_FLOOR: f32 = -87.0;

/// e^x for x ≤ 0 in every lane (0 below [`EXP_FLOOR`], and for NaN), in a form that compiles to
/// vector instructions: x = n·ln 2 + r with |r| ≤ ½ ln 2, Cephes' degree-6 polynomial for e^r
/// (relative error about 1e-7), and 2^n put in the exponent bits.
fn exp_lanes(x: &[f32; LANES]) -> [f32; LANES] {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2^23: adding it rounds to an integer, which sits in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let mut out = [0f32; LANES];
    for (o, &v) in out.iter_mut().zip(x) {
        let keep = v >= EXP_FLOOR;
        let v = v.clamp(EXP_FLOOR, 0.0);
        let t = v * LOG2E + ROUND;
        let n = t - ROUND;
        let r = (v - n * LN2_HI) - n * LN2_LO;
        let mut p = 1.987_569_1e-4f32;
        for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
            p = p * r + c;
        }
        let e = p * r * r + r + 1.0;
        // n in [−126, 0]: 2^n is a normal float.
        let bits = (t.to_bits() as i32 - ROUND.to_bits() as i32 + 127) << 23;
        let scaled = e * f32::from_bits(bits as u32);
        *o = if keep { scaled } else { 0.0 };
    }
    out
}

/// Every prototype's scorer and mean, for [`associate`]'s chunks.
struct Scorers<'a> {
    dim: usize,
    /// Per thing anchor, then one that never wins (see [`Self::nothing`]).
    thing_mu: &'a [f32],
    things: &'a [Scorer],
    stuff_mu: &'a [f32],
    stuff: &'a [Scorer],
    unknown: f32,
}

impl Scorers<'_> {
    /// The thing competitor a point does not have: it scores −∞ without being scored (as
    /// an empty row of competitors it is passed over in 8 points at a time).
    fn nothing(&self) -> u32 {
        self.things.len() as u32 - 1
    }

    /// Competitor r of point i of a chunk whose thing competitors are `sets` (competitor-major,
    /// [`CHUNK`]-long rows): its r-th thing below `sets`' rows, a stuff class from there.
    #[inline]
    fn competitor(&self, r: usize, sets: &[u32], i: usize) -> (Scorer, &[f32]) {
        let dim = self.dim;
        match r.checked_sub(sets.len() / CHUNK) {
            None => {
                let t = sets[r * CHUNK + i] as usize;
                (self.things[t], &self.thing_mu[t * dim..(t + 1) * dim])
            }
            Some(s) => (self.stuff[s], &self.stuff_mu[s * dim..(s + 1) * dim]),
        }
    }
}

/// Scores of point i of a chunk (its embedding `phi`) against each of its competitors into
/// `rows` (competitor-major, [`CHUNK`]-long rows), and the competitor its argmax chose (−1: U;
/// the first best wins).
fn scores_point(sc: &Scorers, phi: &[f32], sets: &[u32], rows: &mut [f32], i: usize) -> i32 {
    let mut best = (-1, sc.unknown);
    let nothing = sc.nothing();
    for r in 0..rows.len() / CHUNK {
        let (scorer, mu) = sc.competitor(r, sets, i);
        let v = if r < sets.len() / CHUNK && sets[r * CHUNK + i] == nothing {
            f32::NEG_INFINITY
        } else {
            scorer.score(phi, mu)
        };
        rows[r * CHUNK + i] = v;
        if v > best.1 {
            best = (r as i32, v);
        }
    }
    best.0
}

/// The assignment of point i's winning competitor r (−1: U), its thing competitors in `sets`.
#[inline]
fn winner(r: i32, sets: &[u32], i: usize) -> Assignment {
    match usize::try_from(r) {
        Err(_) => Assignment::Unknown,
        Ok(r) if r < sets.len() / CHUNK => Assignment::Thing(sets[r * CHUNK + i]),
        Ok(r) => Assignment::Stuff((r - sets.len() / CHUNK) as u32),
    }
}

/// Scores of points `i..i + 8` of a chunk (their embeddings `emb`, `dim` a multiple of 8)
/// against each of their competitors into `rows`, and the competitor each one's argmax chose
/// (−1: U): the same floats as [`Scorer::score`] and the same first-best rule, 8 points in one
/// register ([`tree_sums8`] is [`sq_dist`]'s tree).
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scores_avx2(
    sc: &Scorers,
    emb: &[f32],
    sets: &[u32],
    rows: &mut [f32],
    i: usize,
) -> [i32; 8] {
    use std::arch::x86_64::*;
    let dim = sc.dim;
    assert!(emb.len() == 8 * dim && dim % 8 == 0);
    assert!(i + 8 <= CHUNK && sets.len() % CHUNK == 0);
    let sign = _mm256_set1_ps(-0.0);
    let minus_inf = _mm256_set1_ps(f32::NEG_INFINITY);
    let nothing = _mm256_set1_epi32(sc.nothing() as i32);
    let mut best = _mm256_set1_ps(sc.unknown);
    let mut won = _mm256_set1_epi32(-1);
    for r in 0..rows.len() / CHUNK {
        let out = rows[r * CHUNK + i..][..8].as_mut_ptr();
        // The lanes whose competitor is the one a point does not have (none in stuff rows).
        let absent = match r < sets.len() / CHUNK {
            true => _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                _mm256_loadu_si256(sets[r * CHUNK + i..][..8].as_ptr().cast()),
                nothing,
            )),
            false => _mm256_setzero_ps(),
        };
        if _mm256_movemask_ps(absent) == 0xff {
            // With the shipped model's gate most rows are: a `rare` sequence's association
            // took 3.49–3.57 ms against 3.67–3.83 (three runs, in one process).
            _mm256_storeu_ps(out, minus_inf);
            continue;
        }
        let (mut hiv, mut off) = ([0f32; 8], [0f32; 8]);
        let mut mu = [std::ptr::null::<f32>(); 8];
        for j in 0..8 {
            let (scorer, m) = sc.competitor(r, sets, i + j);
            (hiv[j], off[j], mu[j]) = (scorer.half_inv_var, scorer.offset, m.as_ptr());
        }
        let mut acc = [_mm256_setzero_ps(); 8];
        for (j, a) in acc.iter_mut().enumerate() {
            let p = emb.as_ptr().add(j * dim);
            for b in (0..dim).step_by(8) {
                let d = _mm256_sub_ps(_mm256_loadu_ps(p.add(b)), _mm256_loadu_ps(mu[j].add(b)));
                *a = _mm256_add_ps(*a, _mm256_mul_ps(d, d));
            }
        }
        // −‖φ − μ‖² · 1/(2σ²) + offset, as Scorer::score; −∞ for the absent competitors.
        let v = _mm256_add_ps(
            _mm256_mul_ps(
                _mm256_xor_ps(tree_sums8(&acc), sign),
                _mm256_loadu_ps(hiv.as_ptr()),
            ),
            _mm256_loadu_ps(off.as_ptr()),
        );
        let v = _mm256_blendv_ps(v, minus_inf, absent);
        _mm256_storeu_ps(out, v);
        // Strictly better only (a NaN never is): the first best wins, as point by point.
        let better = _mm256_cmp_ps::<_CMP_GT_OQ>(v, best);
        best = _mm256_blendv_ps(best, v, better);
        won = _mm256_blendv_epi8(
            won,
            _mm256_set1_epi32(r as i32),
            _mm256_castps_si256(better),
        );
    }
    let mut out = [0i32; 8];
    _mm256_storeu_si256(out.as_mut_ptr().cast(), won);
    out
}

/// Associate every point (with embedding `embeddings[i*F..(i+1)*F]`) to a prototype or U,
/// into `out` (one per point). A point competes against its k nearest thing anchors (ties to
/// the lower index; with a box gate, those whose grown box holds it), every stuff prototype
/// and U; with a ground check, a point put on a ground class high above its ground then
/// competes again without the ground classes (see [`GroundCheck`]).
#[allow(clippy::too_many_arguments)]
pub fn associate(
    points: &[[f32; 3]],
    embeddings: &[f32],
    dim: usize,
    things: &ThingSet,
    stuff: &[Prototype],
    unknown_score: f32,
    k_nearest: usize,
    ground: Option<&GroundCheck>,
    out: &mut Vec<Association>,
) {
    assert_eq!(embeddings.len(), points.len() * dim);
    assert_eq!(things.centers.len(), things.prototypes.len());
    let k = k_nearest.max(1);
    // With no more prototypes than k, every point sees all of them: no search needed.
    let candidates = (things.prototypes.len() > k && !points.is_empty()).then(|| {
        let boxes: Option<Vec<GrownBox>> = things.gate.map(|g| g.grown().collect());
        Candidates::new(points, things.centers, k, boxes.as_deref())
    });
    let step = Step {
        dim,
        things,
        k,
        unknown_score,
        candidates: candidates.as_ref(),
    };
    one_pass(&step, points, embeddings, stuff, ground, out);
    if let Some(check) = ground {
        gate_ground(&step, points, embeddings, stuff, check, out);
    }
}

/// What an association pass shares with the next: the thing side, k, U, and the k-nearest
/// look-up built over all of the frame's points (so that it serves any subset of them).
struct Step<'a> {
    dim: usize,
    things: &'a ThingSet<'a>,
    k: usize,
    unknown_score: f32,
    candidates: Option<&'a Candidates>,
}

/// One association pass: `points` (inside the bounds the look-up was built over) against the
/// things, the `stuff` prototypes and U, into `out`.
fn one_pass(
    step: &Step,
    points: &[[f32; 3]],
    embeddings: &[f32],
    stuff: &[Prototype],
    ground: Option<&GroundCheck>,
    out: &mut Vec<Association>,
) {
    if let Some(g) = ground {
        assert!(g.marks.len() >= points.len(), "a ground mark per point");
    }
    let Step {
        dim,
        things,
        k,
        unknown_score,
        candidates,
    } = *step;
    let n_things = things.prototypes.len();
    // With a gate, the grown boxes, then one that holds nothing for the competitor that never
    // wins (so that a row of competitors is gated without a test for it).
    let boxes: Option<Vec<GrownBox>> = things.gate.map(|g| {
        assert_eq!(g.anchors.len(), n_things);
        let nothing = GrownBox {
            center: [0.0; 2],
            cos_sin: [1.0, 0.0],
            half: [-1.0; 2],
        };
        g.grown().chain([nothing]).collect()
    });
    // The scorers and means side by side, so that scoring a point reads one array; the things'
    // end with one that never wins (scored −∞ without its mean: Scorers::nothing), for the
    // competitors a point does not have.
    let mut thing_scorers: Vec<Scorer> = things
        .prototypes
        .iter()
        .map(|p| Scorer::new(p, dim))
        .collect();
    thing_scorers.push(Scorer {
        half_inv_var: 0.0,
        offset: f32::NEG_INFINITY,
    });
    let stuff_scorers: Vec<Scorer> = stuff.iter().map(|p| Scorer::new(p, dim)).collect();
    let all: Vec<u32> = (0..n_things as u32).collect();
    let pack = |ps: &[Prototype]| -> Vec<f32> { ps.iter().flat_map(|p| p.mu.clone()).collect() };
    let (mut thing_mu, stuff_mu) = (pack(things.prototypes), pack(stuff));
    thing_mu.resize(thing_mu.len() + dim, 0.0);
    let scorers = Scorers {
        dim,
        thing_mu: &thing_mu,
        things: &thing_scorers,
        stuff_mu: &stuff_mu,
        stuff: &stuff_scorers,
        unknown: unknown_score,
    };
    // Competitors: at most k things, then every stuff class (U is the same for all points).
    let first_stuff = k.min(n_things);
    let n_rows = first_stuff + stuff.len();
    #[cfg(target_arch = "x86_64")]
    let eight = dim % 8 == 0 && std::arch::is_x86_feature_detected!("avx2");
    // Every field of every point is written below, so a buffer kept from the last frame is
    // not filled first.
    out.resize(
        points.len(),
        Association {
            assignment: Assignment::Unknown,
            unknown_prob: None,
        },
    );
    out.par_chunks_mut(CHUNK)
        .zip(points.par_chunks(CHUNK))
        .zip(embeddings.par_chunks(CHUNK * dim))
        .enumerate()
        .for_each_init(Work::default, |work, (c, ((out, pts), emb))| {
            let Work {
                near,
                chosen: buf,
                sets,
                rows,
            } = work;
            rows.clear();
            rows.resize(n_rows * CHUNK, f32::NEG_INFINITY);
            sets.clear();
            sets.resize(first_stuff * CHUNK, n_things as u32);
            // Each point's k nearest anchors.
            for (i, p) in pts.iter().enumerate() {
                let chosen: &[u32] = match candidates {
                    Some(c) => c.nearest(p, things.centers, k, near, buf),
                    None => &all,
                };
                for (r, &t) in chosen.iter().enumerate() {
                    sets[r * CHUNK + i] = t;
                }
            }
            // With a gate, an anchor whose box does not hold the point becomes the competitor
            // that never wins: one pass per row, without a branch.
            if let Some(b) = &boxes {
                for row in sets.chunks_exact_mut(CHUNK) {
                    for (t, p) in row.iter_mut().zip(pts) {
                        let keep = b[*t as usize].holds(p);
                        *t = if keep { *t } else { n_things as u32 };
                    }
                }
            }
            // Scores and the argmax: 8 points at a time where the CPU has AVX2, point by
            // point for the rest, with the same floats.
            #[allow(unused_mut)]
            let mut done = 0;
            #[cfg(target_arch = "x86_64")]
            if eight {
                done = pts.len() / 8 * 8;
                for i in (0..done).step_by(8) {
                    // SAFETY: AVX2 is there; points i..i + 8 are in the chunk.
                    let won = unsafe {
                        scores_avx2(&scorers, &emb[i * dim..(i + 8) * dim], sets, rows, i)
                    };
                    for (j, &r) in won.iter().enumerate() {
                        out[i + j].assignment = winner(r, sets, i + j);
                    }
                }
            }
            for i in done..pts.len() {
                let r = scores_point(&scorers, &emb[i * dim..(i + 1) * dim], sets, rows, i);
                out[i].assignment = winner(r, sets, i);
            }
            // The softmax probability of U, across points, for the unknown ones only: a block
            // of lanes without any is passed over.
            for (b, block) in out.chunks_mut(LANES).enumerate() {
                if block.iter().all(|o| o.assignment != Assignment::Unknown) {
                    for o in block {
                        o.unknown_prob = None;
                    }
                    continue;
                }
                let lane = |r: usize| -> &[f32; LANES] {
                    rows[r * CHUNK + b * LANES..][..LANES]
                        .try_into()
                        .expect("LANES floats")
                };
                let mut max = [unknown_score; LANES];
                for r in 0..n_rows {
                    for (m, &v) in max.iter_mut().zip(lane(r)) {
                        *m = if v > *m { v } else { *m };
                    }
                }
                let u = exp_lanes(&max.map(|m| unknown_score - m));
                let mut denom = u;
                for r in 0..n_rows {
                    let row = lane(r);
                    // A competitor no point of the block has adds e^−∞ = 0 in every lane:
                    // a `rare` sequence's association took 3.14–3.20 ms skipping those against
                    // 3.24–3.26 (three runs, in one process).
                    if row.iter().all(|&v| v == f32::NEG_INFINITY) {
                        continue;
                    }
                    let e = exp_lanes(&std::array::from_fn(|l| row[l] - max[l]));
                    for (d, e) in denom.iter_mut().zip(e) {
                        *d += e;
                    }
                }
                for (l, o) in block.iter_mut().enumerate() {
                    o.unknown_prob = (o.assignment == Assignment::Unknown).then(|| u[l] / denom[l]);
                }
            }
            if let Some(g) = ground {
                let marks = &g.marks[c * CHUNK..c * CHUNK + pts.len()];
                for ((m, p), a) in marks.iter().zip(pts).zip(out.iter()) {
                    m.store(g.mark(p, a), Relaxed);
                }
            }
        });
}

/// The ground gate's side of the association (not in the paper): which stuff prototypes lie on
/// the ground, how high above it they may reach, and the region's BEV extent.
pub struct GroundCheck<'a> {
    /// Per stuff prototype (in class order), whether its class lies on the ground.
    pub ground: &'a [bool],
    /// See [`crate::config::GroundGate::max_height`].
    pub max_height: f32,
    /// See [`crate::config::GroundGate::thing_clearance`].
    pub thing_clearance: Option<f32>,
    /// See [`crate::config::GroundGate::unknown_clearance`].
    pub unknown_clearance: Option<f32>,
    /// The squares over the region, which holds every point.
    pub grid: GroundGrid,
    /// Scratch of at least one entry per point, kept by the caller from frame to frame: the
    /// first pass marks each point with its square and, if it went to a ground class (or,
    /// with a clearance, to a thing), that and its height, while the point is still in cache.
    pub marks: &'a [AtomicU64],
}

impl GroundCheck<'_> {
    /// A point's mark: its square (the low 29 bits), whether it went to a ground class or
    /// (with their clearances) to a thing or to U (bits 29–31), and then its height (high
    /// half; +∞ if none of these).
    #[inline]
    fn mark(&self, p: &[f32; 3], a: &Association) -> u64 {
        let kind = match a.assignment {
            Assignment::Stuff(s) if self.ground.get(s as usize).copied().unwrap_or(false) => {
                MARK_GROUND
            }
            Assignment::Thing(_) if self.thing_clearance.is_some() => MARK_THING,
            Assignment::Unknown if self.unknown_clearance.is_some() => MARK_UNKNOWN,
            _ => 0,
        };
        let z = if kind != 0 { p[2] } else { f32::INFINITY };
        u64::from(z.to_bits()) << 32 | kind | u64::from(self.grid.square(p))
    }
}

/// A mark's flags: the point went to a ground class, to a thing, or to U.
const MARK_GROUND: u64 = 1 << 29;
const MARK_THING: u64 = 1 << 30;
const MARK_UNKNOWN: u64 = 1 << 31;

/// A mark's square, its kind (one of the flags or 0) and height.
#[inline]
fn unmark(m: u64) -> (usize, u64, f32) {
    (
        (m & (MARK_GROUND - 1)) as usize,
        m & (MARK_GROUND | MARK_THING | MARK_UNKNOWN),
        f32::from_bits((m >> 32) as u32),
    )
}

/// Points the first pass put on a ground class are checked against the ground under them:
/// the floor of the points put on a ground class within the same
/// [`crate::config::GROUND_CELL`] square (their second-lowest: [`floor_per_square`]). One
/// that lies more than `max_height` above it is associated again without the ground classes
/// (its U probability too), and goes to a thing, another stuff class or U.
/// With a thing clearance, a point put on a thing that lies less than the clearance above it
/// (or, in a square without a floor, above the lowest floor of the 8 squares around: the
/// road beside a car whose body hides most of its square's) is associated again without the
/// things, and goes to a stuff class or U; with an unknown
/// clearance, a point put on U that lies less than that above it is associated again without
/// U and the things, and goes to a stuff class (or stays where it was, if no stuff class
/// scores: a non-finite embedding).
///
/// (On the Sim4D `val` splits the points the network put on the road lay within 0.037 m of
/// their cell's lowest in 95 % of cases, and the unknown objects' points it put there 0.12 m
/// above it at the median: `docs/results.md`, "The ground gate".)
fn gate_ground(
    step: &Step,
    points: &[[f32; 3]],
    embeddings: &[f32],
    stuff: &[Prototype],
    check: &GroundCheck,
    out: &mut [Association],
) {
    assert_eq!(check.ground.len(), stuff.len());
    assert_eq!(out.len(), points.len());
    let squares = check.grid.len();
    let marks = &check.marks[..points.len()];
    // The floor of each square's ground points (a thing's height is not the ground's).
    let floor = floor_per_square(marks, squares, |m| {
        let (c, kind, z) = unmark(m.load(Relaxed));
        (
            c,
            if kind == MARK_GROUND {
                z
            } else {
                f32::INFINITY
            },
        )
    });
    // The things' floor: where a square has none (a car can hide most of the road of its
    // square), the lowest of the 8 around it.
    let thing_floor = match check.thing_clearance {
        Some(_) => check.grid.from_neighbours(&floor),
        None => Vec::new(),
    };
    let piece = points.len().div_ceil(rayon::current_num_threads()).max(1);
    // The ground points high above their floor and the thing and unknown points close above
    // it, piece by piece, a block at a time: every index is stored, and each count moves past
    // the ones found (a height of +∞, none of these kinds, is never high; a square without
    // ground has no floor to be close to).
    let none = f32::NEG_INFINITY;
    let (thing_c, unknown_c) = (
        check.thing_clearance.unwrap_or(none),
        check.unknown_clearance.unwrap_or(none),
    );
    let (high, low, low_u): (Vec<usize>, Vec<usize>, Vec<usize>) = marks
        .par_chunks(piece)
        .enumerate()
        .map(|(k, marks)| {
            let (mut high, mut low, mut low_u) = (Vec::new(), Vec::new(), Vec::new());
            const BLOCK: usize = 1024;
            let (mut hb, mut lb, mut ub) = ([0usize; BLOCK], [0usize; BLOCK], [0usize; BLOCK]);
            for (b, block) in marks.chunks(BLOCK).enumerate() {
                let (mut nh, mut nl, mut nu) = (0, 0, 0);
                for (i, m) in block.iter().enumerate() {
                    let (c, kind, z) = unmark(m.load(Relaxed));
                    let above = z - floor[c];
                    let floored = floor[c] != f32::INFINITY;
                    let at = k * piece + b * BLOCK + i;
                    (hb[nh], lb[nl], ub[nu]) = (at, at, at);
                    nh += usize::from(kind == MARK_GROUND && above > check.max_height);
                    nl += usize::from(
                        kind == MARK_THING
                            && thing_floor[c] != f32::INFINITY
                            && z - thing_floor[c] < thing_c,
                    );
                    nu += usize::from(kind == MARK_UNKNOWN && floored && above < unknown_c);
                }
                high.extend_from_slice(&hb[..nh]);
                low.extend_from_slice(&lb[..nl]);
                low_u.extend_from_slice(&ub[..nu]);
            }
            (high, low, low_u)
        })
        .reduce(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(mut h, mut l, mut u), (h2, l2, u2)| {
                h.extend(h2);
                l.extend(l2);
                u.extend(u2);
                (h, l, u)
            },
        );
    // The high ones without the ground classes: the stuff prototypes that stay, and their
    // indices among all.
    let kept: Vec<u32> = (0..stuff.len() as u32)
        .filter(|&s| !check.ground[s as usize])
        .collect();
    let others: Vec<Prototype> = kept.iter().map(|&s| stuff[s as usize].clone()).collect();
    again(step, points, embeddings, &high, &others, out, |s| {
        kept[s as usize]
    });
    // The low ones without the things.
    let no_things = ThingSet {
        centers: &[],
        prototypes: &[],
        gate: None,
    };
    let stuff_only = Step {
        things: &no_things,
        candidates: None,
        ..*step
    };
    again(&stuff_only, points, embeddings, &low, stuff, out, |s| s);
    // The low unknown ones without U and the things.
    let no_unknown = Step {
        unknown_score: f32::NEG_INFINITY,
        ..stuff_only
    };
    again(&no_unknown, points, embeddings, &low_u, stuff, out, |s| s);
}

/// Associate the points `which` again with `step` against `stuff` (stuff index s being the
/// full list's `index(s)`), over their first assignments in `out`. Where the step leaves U
/// out (a score of −∞), a point that still goes to U (nothing scored it) keeps its first
/// assignment.
fn again(
    step: &Step,
    points: &[[f32; 3]],
    embeddings: &[f32],
    which: &[usize],
    stuff: &[Prototype],
    out: &mut [Association],
    index: impl Fn(u32) -> u32,
) {
    let keep_unknown = step.unknown_score == f32::NEG_INFINITY;
    if which.is_empty() {
        return;
    }
    let dim = step.dim;
    let pts: Vec<[f32; 3]> = which.iter().map(|&i| points[i]).collect();
    let emb: Vec<f32> = which
        .iter()
        .flat_map(|&i| &embeddings[i * dim..(i + 1) * dim])
        .copied()
        .collect();
    let mut again = Vec::new();
    one_pass(step, &pts, &emb, stuff, None, &mut again);
    for (&i, mut a) in which.iter().zip(again) {
        match a.assignment {
            Assignment::Stuff(s) => a.assignment = Assignment::Stuff(index(s)),
            Assignment::Unknown if keep_unknown => continue,
            _ => {}
        }
        out[i] = a;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn eight_points_in_a_register_score_as_one_by_one_to_the_last_bit() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut rng = crate::rng::SplitMix64::new(8);
        let mut v = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        for dim in [8, 16] {
            let n_things = 6;
            let mu: Vec<f32> = (0..(n_things + 2) * dim).map(|_| v(-2.0, 2.0)).collect();
            let scorer = |v: &mut dyn FnMut(f64, f64) -> f32| Scorer {
                half_inv_var: v(0.05, 3.0),
                offset: v(-8.0, 8.0),
            };
            let mut things: Vec<Scorer> = (0..n_things).map(|_| scorer(&mut v)).collect();
            things.push(Scorer {
                half_inv_var: 0.0,
                offset: f32::NEG_INFINITY,
            });
            // Two stuff classes alike: their ties go to the first.
            let stuff = vec![scorer(&mut v); 2];
            let (thing_mu, stuff_mu) = mu.split_at((n_things + 1) * dim);
            let stuff_mu = [&stuff_mu[..dim], &stuff_mu[..dim]].concat();
            let sc = Scorers {
                dim,
                thing_mu,
                things: &things,
                stuff_mu: &stuff_mu,
                stuff: &stuff,
                unknown: -20.0,
            };
            // 3 thing competitors per point, some the one past the last anchor; embeddings
            // over a wide range (and one NaN), so that a different order of adds would show.
            let (first_stuff, n_rows) = (3, 5);
            let mut sets: Vec<u32> = (0..first_stuff * CHUNK)
                .map(|_| (v(0.0, n_things as f64 + 0.99) as u32).min(n_things as u32))
                .collect();
            // Two blocks of 8 without their last thing competitor, one of them also without
            // their first (a row passed over, as the gate leaves most points).
            sets[2 * CHUNK + 32..2 * CHUNK + 48].fill(n_things as u32);
            sets[32..40].fill(n_things as u32);
            let mut emb: Vec<f32> = (0..64 * dim)
                .map(|i| v(-2.0, 2.0) * 10f32.powi((i % 3) as i32 - 2))
                .collect();
            emb[17 * dim + 3] = f32::NAN;
            let (mut rows_v, mut rows_s) = (vec![0f32; n_rows * CHUNK], vec![1f32; n_rows * CHUNK]);
            let mut winners = std::collections::HashSet::new();
            for i in (0..64).step_by(8) {
                // SAFETY: AVX2 is there.
                let won = unsafe {
                    scores_avx2(&sc, &emb[i * dim..(i + 8) * dim], &sets, &mut rows_v, i)
                };
                for (j, &r) in won.iter().enumerate() {
                    let phi = &emb[(i + j) * dim..(i + j + 1) * dim];
                    assert_eq!(
                        r,
                        scores_point(&sc, phi, &sets, &mut rows_s, i + j),
                        "dim {dim}, point {}",
                        i + j
                    );
                    winners.insert(r);
                }
            }
            for (a, b) in rows_v.iter().zip(&rows_s).filter(|(_, b)| **b != 1.0) {
                assert_eq!(a.to_bits(), b.to_bits(), "dim {dim}");
            }
            // Each kind of winner occurs: a thing, a stuff class and U.
            assert!(
                !winners.contains(&4),
                "dim {dim}: a tie went to the second stuff class"
            );
            for kind in [
                0..first_stuff as i32,
                first_stuff as i32..n_rows as i32,
                -1..0,
            ] {
                assert!(
                    winners.iter().any(|r| kind.contains(r)),
                    "dim {dim}: winners {winners:?}"
                );
            }
        }
    }

    #[test]
    fn matches_a_point_by_point_reference_on_every_path() {
        // Many anchors (cells with a fixed set, scored in lanes, and searched cells), few
        // anchors (every point sees all: one set of lanes), and more competitors than lanes.
        let mut rng = crate::rng::SplitMix64::new(21);
        let mut v = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        let f = 8;
        let points: Vec<[f32; 3]> = (0..3000)
            .map(|_| [v(-30.0, 30.0), v(-30.0, 30.0), 0.0])
            .collect();
        let emb: Vec<f32> = (0..3000 * f).map(|_| v(-1.0, 1.0)).collect();
        let proto = |v: &mut dyn FnMut(f64, f64) -> f32| Prototype {
            mu: (0..f).map(|_| v(-1.0, 1.0)).collect(),
            log_var: v(-1.0, 1.0),
        };
        let centers: Vec<[f32; 2]> = (0..40).map(|_| [v(-30.0, 30.0), v(-30.0, 30.0)]).collect();
        let protos: Vec<Prototype> = (0..40).map(|_| proto(&mut v)).collect();
        let stuff = vec![proto(&mut v), proto(&mut v)];
        let anchors: Vec<Anchor> = centers
            .iter()
            .map(|&center| Anchor {
                class: 0,
                score: 1.0,
                center,
                length: v(1.0, 12.0),
                width: v(0.5, 6.0),
                yaw: v(-1.57, 1.57),
            })
            .collect();
        // Whether a box grown by m holds p: p on the inner side of each edge of its corners
        // (counter-clockwise), a second way to the gate's test in the box's frame.
        let holds = |a: &Anchor, m: f32, p: &[f32; 3]| {
            let grown = Anchor {
                length: a.length + 2.0 * m,
                width: a.width + 2.0 * m,
                ..a.clone()
            };
            let c = grown.corners();
            (0..4).all(|e| {
                let (q, r) = (c[e], c[(e + 1) % 4]);
                (r[0] - q[0]) * (p[1] - q[1]) - (r[1] - q[1]) * (p[0] - q[0]) >= 0.0
            })
        };
        for (n_things, k, margin) in [
            (40, 4, None),
            (3, 4, None),
            (40, 7, None),
            (40, 4, Some(1.5)),
            (40, 1, Some(0.0)),
            (3, 4, Some(0.0)),
        ] {
            let things = ThingSet {
                centers: &centers[..n_things],
                prototypes: &protos[..n_things],
                gate: margin.map(|margin| BoxGate {
                    anchors: &anchors[..n_things],
                    margin,
                }),
            };
            let mut out = Vec::new();
            associate(&points, &emb, f, &things, &stuff, -2.0, k, None, &mut out);
            if let (Some(gate), true) = (&things.gate, n_things > k) {
                // Both cells that no grown box reaches (given no anchor) and cells it does.
                let boxes: Vec<GrownBox> = gate.grown().collect();
                let c = Candidates::new(&points, things.centers, k, Some(&boxes));
                let empty = (0..c.fixed.len())
                    .filter(|&i| c.fixed[i] && c.list(i).is_empty())
                    .count();
                assert!(
                    empty > 0 && empty < c.fixed.len(),
                    "{empty} cells reached by none"
                );
            }
            let (mut unknown, mut gated, mut kept) = (0, 0, 0);
            for (i, p) in points.iter().enumerate() {
                let phi = &emb[i * f..(i + 1) * f];
                let mut near: Vec<(f32, u32)> = things
                    .centers
                    .iter()
                    .enumerate()
                    .map(|(t, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2), t as u32))
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let mut chosen: Vec<u32> = near.iter().take(k).map(|n| n.1).collect();
                chosen.sort_unstable();
                if let Some(m) = margin {
                    let before = chosen.len();
                    chosen.retain(|&t| holds(&anchors[t as usize], m, p));
                    (gated, kept) = (gated + before - chosen.len(), kept + chosen.len());
                }
                let mut scored: Vec<(Assignment, f32)> = chosen
                    .iter()
                    .map(|&t| {
                        (
                            Assignment::Thing(t),
                            association_score(phi, &protos[t as usize]),
                        )
                    })
                    .collect();
                scored.extend(
                    stuff
                        .iter()
                        .enumerate()
                        .map(|(s, q)| (Assignment::Stuff(s as u32), association_score(phi, q))),
                );
                let mut best = (Assignment::Unknown, -2.0f32);
                for &(w, s) in &scored {
                    if s > best.1 {
                        best = (w, s);
                    }
                }
                let max = scored.iter().map(|c| c.1).fold(-2.0f32, f32::max);
                let z: f32 =
                    scored.iter().map(|c| (c.1 - max).exp()).sum::<f32>() + (-2.0 - max).exp();
                assert_eq!(
                    out[i].assignment, best.0,
                    "{n_things} anchors, k {k}, point {i}"
                );
                let want = (-2.0 - max).exp() / z;
                match out[i].unknown_prob {
                    Some(got) => assert!((got - want).abs() < 1e-6, "point {i}"),
                    None => assert_ne!(best.0, Assignment::Unknown, "point {i}"),
                }
                unknown += usize::from(best.0 == Assignment::Unknown);
            }
            // Both kinds of point, and blocks of lanes with and without unknown points; with a
            // gate, some anchors in and some out.
            assert!(unknown > 0 && unknown < points.len(), "{unknown} unknown");
            if margin.is_some() {
                assert!(gated > 0 && kept > 0, "{gated} out, {kept} in");
            }
            let blocks = out
                .chunks(LANES)
                .map(|b| b.iter().any(|a| a.unknown_prob.is_some()));
            assert!(blocks.clone().any(|u| u) && blocks.clone().any(|u| !u));
        }
    }

    #[test]
    fn exp_lanes_is_exp_to_a_few_ulp() {
        let mut worst = 0f64;
        for i in 0..87_000 {
            let x = (-(i as f64) * 1e-3) as f32;
            let got = exp_lanes(&[x; LANES]);
            let want = (x as f64).exp();
            worst = worst.max((got[0] as f64 - want).abs() / want);
            assert!(got.iter().all(|&g| g == got[0]));
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        let mut edge = [0f32; LANES];
        edge[1] = f32::NEG_INFINITY;
        edge[2] = f32::NAN;
        edge[3] = EXP_FLOOR - 1.0;
        assert_eq!(exp_lanes(&edge)[..4], [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn eq1_on_a_two_prototype_case_by_hand() {
        // F = 2, φ = (1, 0).
        let phi = [1.0, 0.0];
        let a = Prototype {
            mu: vec![0.0, 0.0],
            log_var: 0.0,
        }; // σ² = 1: −1/2 − 0 = −0.5
        let b = Prototype {
            mu: vec![3.0, 0.0],
            log_var: 2f32.ln(),
        }; // σ² = 2: −4/4 − ln 2 = −1.6931
        assert!((association_score(&phi, &a) + 0.5).abs() < 1e-6);
        assert!((association_score(&phi, &b) + 1.0 + 2f32.ln()).abs() < 1e-6);

        let things = ThingSet {
            centers: &[[0.0, 0.0]],
            prototypes: std::slice::from_ref(&b),
            gate: None,
        };
        let pts = [[0.0, 0.0, 0.0]];
        let run = |u: f32| {
            let mut r = Vec::new();
            associate(
                &pts,
                &phi,
                2,
                &things,
                std::slice::from_ref(&a),
                u,
                4,
                None,
                &mut r,
            );
            r
        };
        // a (stuff) wins over b (thing) and over U = −1; no U probability is worked out.
        let r = run(-1.0);
        assert_eq!(r[0].assignment, Assignment::Stuff(0));
        assert_eq!(r[0].unknown_prob, None);
        // With U above both, the point is unknown, with U's softmax probability.
        let r = run(-0.1);
        assert_eq!(r[0].assignment, Assignment::Unknown);
        let e = |s: f32| s.exp();
        let want = e(-0.1) / (e(-0.1) + e(-0.5) + e(-1.0 - 2f32.ln()));
        assert!((r[0].unknown_prob.unwrap() - want).abs() < 1e-6);
    }

    #[test]
    fn cell_candidates_give_the_exact_k_nearest() {
        let mut rng = crate::rng::SplitMix64::new(9);
        let mut v = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        let centers: Vec<[f32; 2]> = (0..60).map(|_| [v(-30.0, 30.0), v(-30.0, 30.0)]).collect();
        let points: Vec<[f32; 3]> = (0..2000)
            .map(|_| [v(-40.0, 40.0), v(-40.0, 40.0), 0.0])
            .collect();
        for k in [1, 4, 7] {
            let c = Candidates::new(&points, &centers, k, None);
            // Every kind of cell occurs: with one set for all their points, with one for some
            // of their quarters, and searched.
            assert!(c.fixed.contains(&true) && c.fixed.contains(&false), "k {k}");
            let quarters = c.quarters.iter().flatten();
            assert!(quarters.clone().any(|&q| q != NO_SET), "k {k}");
            assert!(quarters.clone().any(|&q| q == NO_SET), "k {k}");
            // Searched cells with short candidate lists (ranked) and, for k > 1, long ones
            // (inserted).
            let searched = (0..c.fixed.len())
                .filter(|&i| !c.fixed[i])
                .map(|i| c.list(i).len());
            assert!(searched.clone().any(|n| n <= RANKED), "k {k}");
            assert!(k == 1 || searched.clone().any(|n| n > RANKED), "k {k}");
            let (mut near, mut chosen) = (Vec::new(), Vec::new());
            for p in &points {
                let got = c.nearest(p, &centers, k, &mut near, &mut chosen).to_vec();
                let mut all: Vec<(f32, u32)> = centers
                    .iter()
                    .enumerate()
                    .map(|(i, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2), i as u32))
                    .collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let mut want: Vec<u32> = all[..k].iter().map(|a| a.1).collect();
                want.sort_unstable();
                assert_eq!(got, want, "k {k} at {p:?}");
            }
        }
    }

    #[test]
    fn only_the_k_nearest_thing_anchors_compete() {
        // Ten thing prototypes along x; the one that matches φ best sits far away.
        let centers: Vec<[f32; 2]> = (0..10).map(|i| [i as f32 * 10.0, 0.0]).collect();
        let mut protos: Vec<Prototype> = (0..10)
            .map(|_| Prototype {
                mu: vec![5.0],
                log_var: 0.0,
            })
            .collect();
        protos[9].mu = vec![0.0];
        protos[1].mu = vec![1.0];
        let things = ThingSet {
            centers: &centers,
            prototypes: &protos,
            gate: None,
        };
        let pts = [[9.0, 0.0, 0.0]];
        let mut r = Vec::new();
        associate(&pts, &[0.0], 1, &things, &[], -100.0, 2, None, &mut r);
        assert_eq!(r[0].assignment, Assignment::Thing(1));
        let mut r = Vec::new();
        associate(&pts, &[0.0], 1, &things, &[], -100.0, 10, None, &mut r);
        assert_eq!(r[0].assignment, Assignment::Thing(9));
    }

    #[test]
    fn a_gated_anchor_whose_box_misses_the_point_does_not_compete() {
        // One anchor 4 m long and 2 m wide, turned 90°: it covers |x| ≤ 1, |y| ≤ 2. Its
        // prototype matches φ exactly; the stuff one less well, U least.
        let anchor = Anchor {
            class: 0,
            score: 1.0,
            center: [0.0, 0.0],
            length: 4.0,
            width: 2.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        let thing = Prototype {
            mu: vec![0.0],
            log_var: 0.0,
        };
        let stuff = Prototype {
            mu: vec![1.0],
            log_var: 0.0,
        };
        let run = |p: [f32; 3], margin: Option<f32>, stuff: &[Prototype]| {
            let things = ThingSet {
                centers: &[anchor.center],
                prototypes: std::slice::from_ref(&thing),
                gate: margin.map(|margin| BoxGate {
                    anchors: std::slice::from_ref(&anchor),
                    margin,
                }),
            };
            let mut r = Vec::new();
            associate(&[p], &[0.0], 1, &things, stuff, -100.0, 1, None, &mut r);
            r[0]
        };
        let stuff = std::slice::from_ref(&stuff);
        let inside = [0.9, 1.9, 0.0];
        let beside = [1.5, 0.0, 0.0]; // 0.5 m past a long side
        let beyond = [0.0, 2.5, 0.0]; // 0.5 m past a short side
        assert_eq!(run(beside, None, stuff).assignment, Assignment::Thing(0));
        assert_eq!(
            run(inside, Some(0.0), stuff).assignment,
            Assignment::Thing(0)
        );
        for p in [beside, beyond] {
            let out = run(p, Some(0.4), stuff);
            assert_eq!(out.assignment, Assignment::Stuff(0), "{p:?}");
            assert_eq!(out.unknown_prob, None);
            assert_eq!(
                run(p, Some(0.6), stuff).assignment,
                Assignment::Thing(0),
                "{p:?}"
            );
        }
        // With no stuff class, a gated-out point has U alone: U's probability is 1.
        let out = run(beside, Some(0.0), &[]);
        assert_eq!(out.assignment, Assignment::Unknown);
        assert_eq!(out.unknown_prob, Some(1.0));
    }

    #[test]
    fn the_ground_gate_sends_points_high_above_their_cells_ground_elsewhere() {
        // Stuff 0 and 2 stand on their own, stuff 1 lies on the ground; U scores −2.
        let proto = |mu: [f32; 2]| Prototype {
            mu: mu.to_vec(),
            log_var: 0.0,
        };
        let stuff = [proto([10.0, 0.0]), proto([0.0, 0.0]), proto([0.0, 3.0])];
        let things = ThingSet {
            centers: &[],
            prototypes: &[],
            gate: None,
        };
        // (point, embedding): the first cell's ground at z = 0 (two points); in it a point
        // 0.5 m up with the ground's own embedding, one whose runner-up is stuff 2, and one
        // within the height; a point alone in another cell, which has no floor to be above.
        let cases: [([f32; 3], [f32; 2]); 6] = [
            ([0.5, 0.5, 0.0], [0.0, 0.0]),
            ([1.5, 0.5, 0.0], [0.0, 0.0]),
            ([1.0, 1.0, 0.5], [0.0, 0.0]),
            ([1.0, 1.5, 0.5], [0.0, 1.2]),
            ([0.5, 1.5, 0.08], [0.0, 0.0]),
            ([5.0, 1.0, 0.5], [0.0, 0.0]),
        ];
        let pts: Vec<[f32; 3]> = cases.iter().map(|c| c.0).collect();
        let emb: Vec<f32> = cases.iter().flat_map(|c| c.1).collect();
        let mut out = Vec::new();
        let mut run = |check: Option<&GroundCheck>| {
            associate(&pts, &emb, 2, &things, &stuff, -2.0, 1, check, &mut out);
            out.clone()
        };
        let on_the_ground =
            |out: &[Association]| out.iter().all(|a| a.assignment == Assignment::Stuff(1));
        assert!(on_the_ground(&run(None)));
        let marks: Vec<AtomicU64> = (0..pts.len()).map(|_| AtomicU64::new(0)).collect();
        let check = GroundCheck {
            ground: &[false, true, false],
            max_height: 0.1,
            thing_clearance: None,
            unknown_clearance: None,
            grid: GroundGrid::new([-4.0, 8.0], [-4.0, 8.0]),
            marks: &marks,
        };
        let out = run(Some(&check));
        let got: Vec<Assignment> = out.iter().map(|a| a.assignment).collect();
        use Assignment::{Stuff, Unknown};
        assert_eq!(
            got,
            [Stuff(1), Stuff(1), Unknown, Stuff(2), Stuff(1), Stuff(1)]
        );
        // The point sent to U carries U's probability among what it competed with again.
        let p = out[2]
            .unknown_prob
            .expect("an unknown point has its U probability");
        let e = |s: f32| s.exp();
        let want = e(-2.0) / (e(-2.0) + e(-50.0) + e(-4.5));
        assert!((p - want).abs() < 1e-6, "{p} against {want}");
        assert_eq!(out[3].unknown_prob, None);
        // Up to 0.5 m is allowed: nothing moves.
        let high = GroundCheck {
            max_height: 0.5,
            ..check
        };
        assert!(on_the_ground(&run(Some(&high))));
    }

    #[test]
    fn the_ground_gate_matches_associating_the_high_and_low_points_on_their_own() {
        // Many anchors (the k-nearest look-up of the whole frame serves the second pass), three
        // stuff classes of which the middle one lies on the ground, heights up to 0.3 m; with
        // and without the clearances. Point 0, on the ground with a NaN embedding, goes to U,
        // and no stuff class scores it when it competes again.
        let mut rng = crate::rng::SplitMix64::new(33);
        let mut v = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        let f = 8;
        let n = 8000;
        let mut points: Vec<[f32; 3]> = (0..n)
            .map(|_| [v(-30.0, 30.0), v(-30.0, 30.0), v(0.0, 0.3)])
            .collect();
        let mut emb: Vec<f32> = (0..n * f).map(|_| v(-1.0, 1.0)).collect();
        points[0][2] = 0.0;
        emb[..f].fill(f32::NAN);
        let proto = |v: &mut dyn FnMut(f64, f64) -> f32| Prototype {
            mu: (0..f).map(|_| v(-1.0, 1.0)).collect(),
            log_var: v(-0.5, 0.5),
        };
        let mut centers: Vec<[f32; 2]> =
            (0..40).map(|_| [v(-30.0, 30.0), v(-30.0, 30.0)]).collect();
        let protos: Vec<Prototype> = (0..40).map(|_| proto(&mut v)).collect();
        // Four squares of thing points close to the ground, with no floor of their own: an
        // anchor at their centre, and their points on its prototype.
        centers[0] = [2.0, 2.0];
        for (p, e) in points.iter_mut().zip(emb.chunks_exact_mut(f)).skip(1) {
            if (0.0..4.0).contains(&p[0]) && (0.0..4.0).contains(&p[1]) {
                e.copy_from_slice(&protos[0].mu);
                p[2] *= 0.1;
            }
        }
        // The ground's prototype at the centre of the embeddings, so that it wins most points.
        let mut stuff: Vec<Prototype> = (0..3).map(|_| proto(&mut v)).collect();
        stuff[1] = Prototype {
            mu: vec![0.0; f],
            log_var: 0.0,
        };
        let things = ThingSet {
            centers: &centers,
            prototypes: &protos,
            gate: None,
        };
        let (k, h, unknown) = (2, 0.1, -2.0);
        let marks: Vec<AtomicU64> = (0..n).map(|_| AtomicU64::new(0)).collect();
        // The reference's plain association and the floor of each 2 m square by brute force.
        let mut plain = Vec::new();
        associate(
            &points, &emb, f, &things, &stuff, unknown, k, None, &mut plain,
        );
        let square = |p: &[f32; 3]| {
            (
                ((p[0] + 30.0) / 2.0) as usize,
                ((p[1] + 30.0) / 2.0) as usize,
            )
        };
        let on_ground: Vec<bool> = plain
            .iter()
            .map(|a| a.assignment == Assignment::Stuff(1))
            .collect();
        // The floor: the second-lowest ground point of the square (+∞ with fewer than two).
        let floor = |p: &[f32; 3]| {
            let mut z: Vec<f32> = points
                .iter()
                .zip(&on_ground)
                .filter(|(q, &g)| g && square(q) == square(p))
                .map(|(q, _)| q[2])
                .collect();
            z.sort_by(f32::total_cmp);
            z.get(1).copied().unwrap_or(f32::INFINITY)
        };
        let floors: Vec<f32> = points.iter().map(floor).collect();
        // The things' floor: the square's own, or where it has none the lowest of the 8
        // around it.
        let thing_floors: Vec<f32> = (points.iter().zip(&floors))
            .map(|(p, &own)| {
                if own.is_finite() {
                    return own;
                }
                let mut low = f32::INFINITY;
                for dy in [-2.0, 0.0, 2.0] {
                    for dx in [-2.0, 0.0, 2.0] {
                        let q = [p[0] + dx, p[1] + dy, 0.0];
                        if q[0].abs() < 30.0 && q[1].abs() < 30.0 {
                            low = low.min(floor(&q));
                        }
                    }
                }
                low
            })
            .collect();
        let no_things = ThingSet {
            centers: &[],
            prototypes: &[],
            gate: None,
        };
        // The points `which` associated on their own, against `things`, `stuff` (whose s is
        // the full list's `index[s]`) and a U of `u`, over `want`; where U wins with `u` = −∞,
        // a point keeps its first association.
        let again = |want: &mut [Association],
                     which: &[usize],
                     things: &ThingSet,
                     stuff: &[Prototype],
                     index: &[u32],
                     u: f32| {
            let pts: Vec<[f32; 3]> = which.iter().map(|&i| points[i]).collect();
            let sub: Vec<f32> = which
                .iter()
                .flat_map(|&i| emb[i * f..(i + 1) * f].to_vec())
                .collect();
            let mut again = Vec::new();
            associate(&pts, &sub, f, things, stuff, u, k, None, &mut again);
            for (&i, mut a) in which.iter().zip(again) {
                match a.assignment {
                    Assignment::Stuff(s) => a.assignment = Assignment::Stuff(index[s as usize]),
                    Assignment::Unknown if u == f32::NEG_INFINITY => continue,
                    _ => {}
                }
                want[i] = a;
            }
        };
        // The points of `kind` within `c` of their floor among `floors`.
        let near_floor = |kind: fn(&Assignment) -> bool, floors: &[f32], c: f32| -> Vec<usize> {
            (0..n)
                .filter(|&i| {
                    kind(&plain[i].assignment)
                        && floors[i].is_finite()
                        && points[i][2] - floors[i] < c
                })
                .collect()
        };
        // Few points go to U here: the unknown clearance is wider, so that enough are near.
        for clearance in [None, Some(0.05)] {
            let unknown_clearance = clearance.map(|c| 4.0 * c);
            let check = GroundCheck {
                ground: &[false, true, false],
                max_height: h,
                thing_clearance: clearance,
                unknown_clearance,
                grid: GroundGrid::new([-30.0, 30.0], [-30.0, 30.0]),
                marks: &marks,
            };
            let mut got = Vec::new();
            associate(
                &points,
                &emb,
                f,
                &things,
                &stuff,
                unknown,
                k,
                Some(&check),
                &mut got,
            );
            // The high points without stuff 1; the low thing points without the things.
            let mut want = plain.clone();
            let high: Vec<usize> = (0..n)
                .filter(|&i| on_ground[i] && points[i][2] - floors[i] > h)
                .collect();
            let others = [stuff[0].clone(), stuff[2].clone()];
            again(&mut want, &high, &things, &others, &[0, 2], unknown);
            let ground = on_ground.iter().filter(|&&g| g).count();
            assert!(
                high.len() > 50 && high.len() < ground,
                "{} of {ground}",
                high.len()
            );
            if let Some(c) = clearance {
                let low = near_floor(|a| matches!(a, Assignment::Thing(_)), &thing_floors, c);
                let lent = low.iter().filter(|&&i| floors[i].is_infinite()).count();
                assert!(lent > 5, "{lent} low thing points on a floor from around");
                let things_won = plain
                    .iter()
                    .filter(|a| matches!(a.assignment, Assignment::Thing(_)))
                    .count();
                assert!(
                    low.len() > 20 && low.len() < things_won,
                    "{} of {things_won}",
                    low.len()
                );
                again(&mut want, &low, &no_things, &stuff, &[0, 1, 2], unknown);
                assert!(low
                    .iter()
                    .any(|&i| want[i].assignment == Assignment::Stuff(1)));
                // And the low unknown points without U and the things.
                let u_won = plain
                    .iter()
                    .filter(|a| a.assignment == Assignment::Unknown)
                    .count();
                let low_u = near_floor(|a| *a == Assignment::Unknown, &floors, 4.0 * c);
                assert!(
                    low_u.len() > 20 && low_u.len() < u_won,
                    "{} of {u_won}",
                    low_u.len()
                );
                let inf = f32::NEG_INFINITY;
                again(&mut want, &low_u, &no_things, &stuff, &[0, 1, 2], inf);
                assert!(low_u.contains(&0) && want[0] == plain[0]);
                assert!(low_u
                    .iter()
                    .all(|&i| i == 0 || matches!(want[i].assignment, Assignment::Stuff(_))));
            }
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.assignment, w.assignment, "point {i}");
                assert_eq!(
                    g.unknown_prob.map(f32::to_bits),
                    w.unknown_prob.map(f32::to_bits),
                    "point {i}"
                );
            }
        }
    }
}
