//! The ground under the points, for the two steps that are not in the paper and look at it:
//! the ground gate of the association ([`crate::associate::GroundCheck`]) and the ground
//! removal before the unknown points are clustered ([`Floor`]). Both split the region's BEV
//! plane into [`GROUND_CELL`] squares and take a square's ground height from its lowest
//! points ([`floor_per_square`]).

use rayon::prelude::*;

use crate::config::{Roi, GROUND_CELL};
use crate::lanes::{max, min};

/// The [`GROUND_CELL`] squares over a region's x and y ranges, numbered row by row (y outer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundGrid {
    x0: f32,
    y0: f32,
    nx: usize,
    ny: usize,
}

impl GroundGrid {
    /// The squares that cover `x` × `y` (at least one along each; a model's region, whose
    /// spans [`crate::config::MAX_ROI_SPAN`] bounds, has at most 2.5·10^7).
    pub fn new(x: [f32; 2], y: [f32; 2]) -> Self {
        let n = |r: [f32; 2]| (((r[1] - r[0]) / GROUND_CELL).ceil() as usize).max(1);
        Self {
            x0: x[0],
            y0: y[0],
            nx: n(x),
            ny: n(y),
        }
    }

    /// The squares over a model's region.
    pub fn of(roi: &Roi) -> Self {
        Self::new(roi.x, roi.y)
    }

    /// Per square, `floor`'s value where it is finite, else the lowest finite one of the 8
    /// squares around it (+∞ where none is).
    pub fn from_neighbours(&self, floor: &[f32]) -> Vec<f32> {
        assert_eq!(floor.len(), self.len());
        let (nx, ny) = (self.nx, self.ny);
        (0..nx * ny)
            .map(|c| {
                if floor[c].is_finite() {
                    return floor[c];
                }
                let (x, y) = (c % nx, c / nx);
                let mut low = f32::INFINITY;
                for yy in y.saturating_sub(1)..(y + 2).min(ny) {
                    for xx in x.saturating_sub(1)..(x + 2).min(nx) {
                        low = low.min(floor[yy * nx + xx]);
                    }
                }
                low
            })
            .collect()
    }

    /// How many squares there are.
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    /// Whether there are none (never: a grid has at least one square).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The square of a point inside the region; the clamp keeps a rounding at an edge inside
    /// the grid. (Through i32: converted to usize, the ground gate's floor loop ran 1.5 times
    /// as long.)
    #[inline]
    pub fn square(&self, p: &[f32; 3]) -> u32 {
        let c = |v: f32, v0: f32, n: usize| {
            (((v - v0) * (1.0 / GROUND_CELL)) as i32).clamp(0, n as i32 - 1) as u32
        };
        c(p[1], self.y0, self.ny) * self.nx as u32 + c(p[0], self.x0, self.nx)
    }
}

/// The floor of each of `squares` squares over `items`, `at` giving an item's square and
/// height (+∞ for one that does not count): the second-lowest height, so that one stray return
/// below the ground (a LiDAR's multipath, or Sim4D's spurious points) does not lower a whole
/// square's floor; +∞ where a square has fewer than two. A grid of the two lowest per piece
/// of the items on the pool, then the pieces' merged. Neighbouring items often share a square:
/// the even and the odd ones take a grid each, so that each update waits on the one before
/// the last.
pub fn floor_per_square<T: Sync>(
    items: &[T],
    squares: usize,
    at: impl Fn(&T) -> (usize, f32) + Sync,
) -> Vec<f32> {
    // The two lowest of (a, b), a ≤ b, and z; or of two such pairs. (Heights are never NaN: the
    // floor of a Sim4D `rare` frame's 117k points took 0.78–0.81 ms with these minima against
    // 0.92–0.93 with `f32::min`'s, in a slow spell; the bench frame's, 0.37–0.38 against 0.45.)
    let add = |(a, b): (f32, f32), z: f32| (min(a, z), min(b, max(a, z)));
    let merge = |(a, b): (f32, f32), (c, d): (f32, f32)| (min(a, c), min(min(b, d), max(a, c)));
    let piece = items.len().div_ceil(rayon::current_num_threads()).max(1);
    let none = (f32::INFINITY, f32::INFINITY);
    items
        .par_chunks(piece)
        .map(|items| {
            let mut g = vec![none; 2 * squares];
            let (even, odd) = g.split_at_mut(squares);
            for pair in items.chunks(2) {
                let (c, z) = at(&pair[0]);
                even[c] = add(even[c], z);
                if let Some(item) = pair.get(1) {
                    let (c, z) = at(item);
                    odd[c] = add(odd[c], z);
                }
            }
            for (e, o) in even.iter_mut().zip(odd.iter()) {
                *e = merge(*e, *o);
            }
            g.truncate(squares);
            g
        })
        .reduce(
            || vec![none; squares],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x = merge(*x, y);
                }
                a
            },
        )
        .into_iter()
        .map(|(_, second)| second)
        .collect()
}

/// Ground removal (not in the paper): the floor of each square, so that
/// the unknown points close above it, which are ground (a sidewalk, a verge, a road the
/// network did not call road) and not an object, are not clustered but only attached to the
/// clusters (see [`crate::cluster::Dbscan::run_with_borders`]).
///
/// In the paper's data every kind of ground is a known stuff class, so no ground reaches
/// DBSCAN. Where a model knows only some of them, the rest go to U, and DBSCAN joins each
/// object that stands on them to one cluster of the whole surface.
#[derive(Debug, Default)]
pub struct Floor {
    /// Per square: its floor (see [`floor_per_square`]).
    heights: Vec<f32>,
}

impl Floor {
    /// The floor of each square of `grid` under `points` (all inside its region).
    pub fn measure(&mut self, grid: &GroundGrid, points: &[[f32; 3]]) {
        self.heights = floor_per_square(points, grid.len(), |p| (grid.square(p) as usize, p[2]));
    }

    /// Whether `p` lies less than `height` above its square's floor.
    #[inline]
    pub fn near(&self, grid: &GroundGrid, p: &[f32; 3], height: f32) -> bool {
        p[2] - self.heights[grid.square(p) as usize] < height
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squares_cover_the_region_row_by_row() {
        let g = GroundGrid::new([-4.0, 4.0], [0.0, 3.0]);
        assert_eq!(g.len(), 4 * 2);
        assert_eq!(g.square(&[-4.0, 0.0, 0.0]), 0);
        assert_eq!(g.square(&[-2.0, 0.0, 0.0]), 1);
        assert_eq!(g.square(&[3.9, 2.9, 0.0]), 7);
        // A rounding past an edge stays in the last square.
        assert_eq!(g.square(&[4.0, 3.0, 0.0]), 7);
    }

    #[test]
    fn a_square_without_a_floor_takes_the_lowest_around_it() {
        // 3 × 3 squares (y = 0 first): floors in the middle and in the last row's first two;
        // a square with one keeps it, the others take the lowest of the 8 around them.
        let g = GroundGrid::new([0.0, 6.0], [0.0, 6.0]);
        let inf = f32::INFINITY;
        #[rustfmt::skip]
        let floor = [
            inf, inf, inf,
            inf, 0.3, inf,
            0.1, 0.2, inf,
        ];
        #[rustfmt::skip]
        let want = [
            0.3, 0.3, 0.3,
            0.1, 0.3, 0.2,
            0.1, 0.2, 0.2,
        ];
        assert_eq!(g.from_neighbours(&floor), want);
        // No floor anywhere near: none.
        let g = GroundGrid::new([0.0, 8.0], [0.0, 2.0]);
        assert_eq!(
            g.from_neighbours(&[0.5, inf, inf, inf]),
            [0.5, 0.5, inf, inf]
        );
    }

    #[test]
    fn the_floor_is_each_squares_second_lowest_point() {
        let g = GroundGrid::new([0.0, 4.0], [0.0, 2.0]);
        // Square 0: a sidewalk at 0.15 with an object on it; square 1: the road at 0.
        let pts: Vec<[f32; 3]> = (0..1000)
            .map(|i| {
                let t = i as f32 / 1000.0;
                match i % 4 {
                    0 => [t * 1.9, 1.0, 0.15],
                    1 => [0.5, t * 1.9, 0.15 + t],
                    _ => [2.0 + t * 1.9, 1.0, 0.0],
                }
            })
            .collect();
        let mut f = Floor::default();
        f.measure(&g, &pts);
        assert_eq!(f.heights, vec![0.15, 0.0]);
        assert!(f.near(&g, &[1.0, 1.0, 0.2], 0.1));
        assert!(!f.near(&g, &[1.0, 1.0, 0.3], 0.1));
        assert!(!f.near(&g, &[1.0, 1.0, 0.15], 0.0));
        assert!(f.near(&g, &[3.0, 1.0, 0.05], 0.1));
        // One stray return below the road does not lower its floor; a second one does.
        let stray = [3.0, 1.0, -0.3];
        f.measure(&g, &[pts.clone(), vec![stray]].concat());
        assert_eq!(f.heights, vec![0.15, 0.0]);
        f.measure(&g, &[pts.clone(), vec![stray, [3.5, 0.5, -0.2]]].concat());
        assert_eq!(f.heights, vec![0.15, -0.2]);
        // A square with fewer than two points has no floor.
        f.measure(&g, &[[1.0, 1.0, 0.0]]);
        assert_eq!(f.heights, vec![f32::INFINITY; 2]);
    }
}
