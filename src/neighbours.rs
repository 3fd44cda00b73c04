//! Fixed-radius neighbour search in 3D for the steps after DBSCAN (the noise attach and the
//! fragment absorption's contact test): the points sorted into square cells over x and y of
//! at least the radius's side, so that every point within the radius of a query lies in the
//! 3 × 3 cells around the query's own, whose rows are 3 runs of the sorted points. The points
//! are stored with their cells, so a run is read without a gather.
//!
//! (A row-major table of cells over the points' box beat a hashed one: the noise attach took
//! 2.6–2.9 ms on bench frames with 9 buckets a query against 1.4–1.8 for the table's 3 row
//! runs on the same frames; and a k-d tree per instance in the contact test, 1.23 ms at the
//! median of 21 frames for the whole absorption against 0.69 with this grid.)

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::lanes::bounds;

/// Most cells per point: points spread thin over a wide box get wider cells instead of a
/// table of empty ones (any side of at least the radius finds every point within it).
const CELLS_PER_POINT: usize = 16;

/// Points per task of a build's passes on the pool.
const PIECE: usize = 4096;

/// Cells a grid may have whatever its number of points.
const MIN_CELLS: usize = 256;

/// Where `p` lies on the cells of side `cell` from `origin`, in cells (x, y): the one formula of
/// both the build and the queries, so that they agree to the last bit.
#[inline]
fn cell_coords(p: &[f32; 3], origin: [f64; 2], cell: f64) -> [f64; 2] {
    [
        (p[0] as f64 - origin[0]) / cell,
        (p[1] as f64 - origin[1]) / cell,
    ]
}

/// Points (each with the caller's id) in row-major cells over their box, kept from call to
/// call.
#[derive(Debug, Default)]
pub struct PlaneCells {
    /// The cells' origin and side, in f64 (see [`Self::build`]).
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    /// Where each cell's points start in `entries` (one more entry closes the last).
    start: Vec<u32>,
    /// The points and their ids, cell by cell, in the order given within a cell.
    entries: Vec<(u32, [f32; 3])>,
    /// The points as given, and their cells (the counting sort's input).
    given: Vec<(u32, [f32; 3])>,
    cells: Vec<u32>,
}

impl PlaneCells {
    /// Sort `points` for queries within `radius` (> 0; +∞ puts them all in one cell). Forgets
    /// the points of the call before.
    pub fn build(&mut self, radius: f32, points: impl Iterator<Item = (u32, [f32; 3])>) {
        assert!(radius > 0.0, "radius {radius}");
        self.given.clear();
        self.given.extend(points);
        // The box of the finite coordinates (a non-finite one, as NaN, counts for nothing: it
        // goes to an edge cell, and no distance to it is within the radius), on the pool, and
        // then the cells. On one thread the two made the noise attach take 1.65 ms against 1.42
        // on a Sim4D `rare` sequence's 21k clustered points a frame (in one process, frame by
        // frame in turn); 1.16–1.19 against 1.12–1.13 on the bench frame's.
        let finite = |v: f32| if v.is_finite() { v } else { f32::NAN };
        let (mut lo, mut hi) = bounds(&self.given, PIECE, |(_, p)| [finite(p[0]), finite(p[1])]);
        for a in 0..2 {
            if lo[a] > hi[a] {
                (lo[a], hi[a]) = (0.0, 0.0);
            }
        }
        let most = (CELLS_PER_POINT * self.given.len()).max(MIN_CELLS);
        // A hair wider than the radius, and the cell coordinates in f64: two points whose f32
        // distance is within the radius then never land two cells apart. (In f32, with cells
        // of the radius, (x − x0) / cell of two points 0.15 apart floored two apart: 4 of 2M
        // random pairs over ±40 m.)
        let mut cell = (radius as f64 * (1.0 + 1e-5)).min(f32::MAX as f64);
        let (lo, hi) = (lo.map(f64::from), hi.map(f64::from));
        let span = |cell: f64, a: usize| ((hi[a] - lo[a]) / cell) as usize + 1;
        while span(cell, 0).saturating_mul(span(cell, 1)) > most && cell < f32::MAX as f64 / 2.0 {
            cell *= 2.0;
        }
        let (nx, ny) = (span(cell, 0), span(cell, 1));
        (self.x0, self.y0, self.cell, self.nx, self.ny) = (lo[0], lo[1], cell, nx, ny);
        let cell_of = |p: &[f32; 3]| {
            let [fx, fy] = cell_coords(p, lo, cell);
            let (x, y) = ((fx as usize).min(nx - 1), (fy as usize).min(ny - 1));
            (y * nx + x) as u32
        };
        self.cells.clear();
        self.cells
            .par_extend((self.given.par_iter().with_min_len(PIECE)).map(|(_, p)| cell_of(p)));
        let start = &mut self.start;
        start.clear();
        start.resize(nx * ny + 1, 0);
        for &c in &self.cells {
            start[c as usize] += 1;
        }
        // Each cell's end, as a running sum (the table has up to 16 cells a point: adding each
        // entry to the next one's, then a rotation, made the build of 18k points in clumps take
        // 0.97 ms at the median of 300 against 0.55).
        let mut end = 0;
        for s in start.iter_mut() {
            end += *s;
            *s = end;
        }
        self.entries.resize(self.given.len(), (0, [0.0; 3]));
        // Backwards, each point one slot below its cell's end: the cells keep the order given,
        // and each end moves down to its cell's start.
        for (&c, &entry) in self.cells.iter().zip(&self.given).rev() {
            start[c as usize] -= 1;
            self.entries[start[c as usize] as usize] = entry;
        }
    }

    /// How many points the grid holds.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the grid holds no point.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Call `visit` with the id and place of every point in the 3 × 3 cells around `p` (so
    /// with every point within the radius of `p`, and some others), until it breaks. Returns
    /// whether it broke.
    pub fn near(
        &self,
        p: &[f32; 3],
        mut visit: impl FnMut(u32, &[f32; 3]) -> ControlFlow<()>,
    ) -> bool {
        if self.entries.is_empty() {
            return false;
        }
        let [fx, fy] = cell_coords(p, [self.x0, self.y0], self.cell);
        // Beyond the cells next to the grid (or not finite): no point near.
        let (nx, ny) = (self.nx as f64, self.ny as f64);
        if !(fx >= -1.0 && fx < nx + 1.0 && fy >= -1.0 && fy < ny + 1.0) {
            return false;
        }
        let (cx, cy) = (fx.floor() as isize, fy.floor() as isize);
        let (c0, c1) = ((cx - 1).max(0), (cx + 1).min(self.nx as isize - 1));
        if c0 > c1 {
            return false;
        }
        for row in (cy - 1).max(0)..=(cy + 1).min(self.ny as isize - 1) {
            let first = row as usize * self.nx;
            let run = self.start[first + c0 as usize] as usize
                ..self.start[first + c1 as usize + 1] as usize;
            for (id, q) in &self.entries[run] {
                if visit(*id, q).is_break() {
                    return true;
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lanes::sq_dist;

    /// Points exactly the radius apart along x, in f32, whose cells' f32 coordinates, (x − x0)
    /// / radius, floor two apart (found by a random search): each query still sees its point.
    #[test]
    fn a_point_the_radius_away_on_a_cell_edge_is_found() {
        let radius = 0.15f32;
        let pairs = [
            (28.380001f32, 28.53f32),
            (1.2299994, 1.3799994),
            (10.230001, 10.380001),
            (18.630003, 18.780003),
        ];
        // The grid starts at x = −39.87, and enough points keep its cells at the radius.
        let mut points: Vec<[f32; 3]> = (0..40).map(|i| [-39.87 + i as f32, 0.0, 0.0]).collect();
        points.extend(pairs.iter().map(|&(p, _)| [p, 0.0, 0.0]));
        let mut grid = PlaneCells::default();
        grid.build(
            radius,
            points.iter().enumerate().map(|(k, p)| (k as u32, *p)),
        );
        for (k, &(p, q)) in pairs.iter().enumerate() {
            let q = [q, 0.0, 0.0];
            assert!(sq_dist(&q, &[p, 0.0, 0.0]) <= radius * radius);
            let mut seen = false;
            grid.near(&q, |id, _| {
                seen |= id as usize == 40 + k;
                ControlFlow::Continue(())
            });
            assert!(seen, "the point at x = {p} from x = {}", q[0]);
        }
    }

    /// Every point within the radius of each query, by the grid and by brute force.
    #[test]
    fn the_cells_around_a_query_hold_every_point_within_the_radius() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let mut grid = PlaneCells::default();
        // Dense and sparse clouds, a thin one 60 m long (its cells widen), coordinates of
        // kilometres, a single point; queries fill a box a little larger than the points'.
        for (n, side, thin, radius, at) in [
            (500, 4.0, 1.0, 0.3, 0.0),
            (2000, 60.0, 1.0, 0.15, -30.0),
            (300, 60.0, 0.01, 0.3, 0.0),
            (400, 10.0, 1.0, 0.5, 5e4),
            (1, 1.0, 1.0, 0.5, 0.0),
        ] {
            let mut v = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
            let points: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    [
                        at as f32 + v(0.0, side),
                        at as f32 + v(0.0, side * thin),
                        v(0.0, 1.0),
                    ]
                })
                .collect();
            grid.build(
                radius,
                points.iter().enumerate().map(|(k, p)| (k as u32, *p)),
            );
            assert_eq!(grid.len(), n);
            assert!(grid.nx * grid.ny <= (CELLS_PER_POINT * n).max(MIN_CELLS));
            let r2 = radius * radius;
            let mut found = 0;
            for _ in 0..1000 {
                let q = [
                    at as f32 + v(-1.0, side + 1.0),
                    at as f32 + v(-1.0, side * thin + 1.0),
                    v(-0.5, 1.5),
                ];
                let mut got = Vec::new();
                let broke = grid.near(&q, |id, at| {
                    assert_eq!(*at, points[id as usize]);
                    if sq_dist(&q, at) <= r2 {
                        got.push(id);
                    }
                    ControlFlow::Continue(())
                });
                assert!(!broke);
                got.sort_unstable();
                let want: Vec<u32> = (0..n as u32)
                    .filter(|&j| sq_dist(&q, &points[j as usize]) <= r2)
                    .collect();
                assert_eq!(got, want, "{n} points, side {side}, radius {radius}");
                found += want.len();
            }
            assert!(found > 0, "{found} found");
        }
        // A break stops the visit.
        let mut seen = 0;
        assert!(grid.near(&[0.5, 0.5, 0.5], |_, _| {
            seen += 1;
            ControlFlow::Break(())
        }));
        assert_eq!(seen, 1);
        grid.build(1.0, std::iter::empty());
        assert!(grid.is_empty());
        assert!(!grid.near(&[0.0; 3], |_, _| panic!("an empty grid visits nothing")));
        grid.build(1.0, [(7, [0.0; 3])].into_iter());
        for q in [[f32::NAN; 3], [f32::INFINITY, 0.0, 0.0]] {
            assert!(!grid.near(&q, |_, _| panic!("a non-finite query meets nothing")));
        }
        // Non-finite points leave the box to the others; an infinite radius, one cell.
        let odd = [
            (0, [f32::NAN, 1.0, 0.0]),
            (1, [f32::INFINITY, 0.0, 0.0]),
            (2, [0.5; 3]),
        ];
        grid.build(0.25, odd.into_iter());
        // x: the one finite value; y: 0 to 1 m in cells a hair over 0.25 m.
        assert_eq!((grid.nx, grid.ny), (1, 4));
        grid.build(
            f32::INFINITY,
            [(0, [-1e30, 0.0, 0.0]), (1, [1e30, 0.0, 0.0])].into_iter(),
        );
        assert_eq!((grid.nx, grid.ny), (1, 1));
        let mut ids = Vec::new();
        grid.near(&[0.0; 3], |id, _| {
            ids.push(id);
            ControlFlow::Continue(())
        });
        assert_eq!(ids, [0, 1]);
    }
}
