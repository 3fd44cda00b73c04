//! The noise attach (not in the paper), right after DBSCAN: an unknown point that DBSCAN left
//! as noise joins the cluster of its nearest clustered point in 3D, where that lies within a
//! radius (see [`crate::config::InferenceConfig::noise_attach`]).
//!
//! DBSCAN measures eq. (2)'s distance, 3D and embedding together. The points an object loses
//! that way are mostly its lowest ones: the ground removal (see
//! [`crate::cluster::Dbscan::run_with_borders`]) lets the unknown points less than 0.25 m above
//! the ground only join a cluster as border points, within eps of a core, and the embedding of
//! an object's bottom, next to the ground, is not its body's. On the fresh Sim4D `rare` split,
//! 96 % of the noise points of the unknown objects that a cluster matched lay in that band
//! (0.11–0.21 m above the floor for the middle 80 %), and 62 % within 0.2 m of a point of their
//! object's cluster.

use rayon::prelude::*;

use crate::cluster::NOISE;

/// Most cells of the attach's grid: a region wider than that many cells of the radius gets
/// cells as many times wider as it takes (any side of at least the radius finds every point
/// within it).
const MAX_CELLS: usize = 1 << 22;

/// The noise attach's buffers, kept from call to call (the grid's cell table is a megabyte for
/// the `default` region at 0.15 m).
#[derive(Debug, Default)]
pub struct NoiseAttach {
    /// Where each cell's clustered points start in `order` (row-major cells, one more entry).
    start: Vec<u32>,
    /// The clustered points (their index in the labels), cell by cell, in index order within
    /// a cell.
    order: Vec<u32>,
}

impl NoiseAttach {
    /// Every point labelled [`NOISE`] takes the label of its nearest labelled point, in 3D,
    /// where that lies within `radius` (distance ≤ radius; of two at the same distance, the
    /// one first in the labels); the others keep theirs. Decided on the labels as they came in:
    /// an attached point draws no other. `point(k)` is where the point labelled `labels[k]`
    /// lies. Returns how many points joined a cluster.
    ///
    /// The clustered points go into a grid of cells of side `radius` over x and y (a counting
    /// sort), so a noise point looks only at the 3 × 3 cells around its own: on the bench
    /// frame 17k noise points, of which 300 join, took 13–19 ms on a k-d tree over the 18k
    /// clustered ones, most of it for the points far from any cluster.
    pub fn run<P>(&mut self, labels: &mut [i32], point: P, radius: f32) -> usize
    where
        P: Fn(usize) -> [f32; 3] + Sync,
    {
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        let mut clustered = 0usize;
        for (k, l) in labels.iter().enumerate() {
            if *l != NOISE {
                let p = point(k);
                clustered += 1;
                for a in 0..2 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        }
        if clustered == 0 || clustered == labels.len() || radius.is_nan() || radius <= 0.0 {
            return 0;
        }
        let mut cell = radius;
        let span = |cell: f32, a: usize| ((hi[a] - lo[a]) / cell) as usize + 1;
        while span(cell, 0).saturating_mul(span(cell, 1)) > MAX_CELLS {
            cell *= 2.0;
        }
        let (nx, ny) = (span(cell, 0), span(cell, 1));
        let cell_of = |p: &[f32; 3]| {
            let x = (((p[0] - lo[0]) / cell) as usize).min(nx - 1);
            let y = (((p[1] - lo[1]) / cell) as usize).min(ny - 1);
            y * nx + x
        };
        // Counting sort of the clustered points by cell.
        let start = &mut self.start;
        start.clear();
        start.resize(nx * ny + 1, 0);
        for (k, l) in labels.iter().enumerate() {
            if *l != NOISE {
                start[cell_of(&point(k)) + 1] += 1;
            }
        }
        for c in 0..nx * ny {
            start[c + 1] += start[c];
        }
        let order = &mut self.order;
        order.resize(clustered, 0);
        for (k, l) in labels.iter().enumerate() {
            if *l != NOISE {
                // start[c] is the next free slot of cell c until the fill is done.
                let c = cell_of(&point(k));
                order[start[c] as usize] = k as u32;
                start[c] += 1;
            }
        }
        // Each start moved to its cell's end, which is where the next one starts.
        start.rotate_right(1);
        start[0] = 0;
        let (start, order, labels_in) = (&*start, &*order, &*labels);
        let r2 = radius * radius;
        let joined: Vec<(usize, i32)> = (0..labels_in.len())
            .into_par_iter()
            .filter(|&k| labels_in[k] == NOISE)
            .filter_map(|k| {
                let p = point(k);
                let (fx, fy) = ((p[0] - lo[0]) / cell, (p[1] - lo[1]) / cell);
                // Beyond the cells next to the grid (or not finite): no clustered point near.
                if !(fx >= -1.0 && fx < (nx + 1) as f32 && fy >= -1.0 && fy < (ny + 1) as f32) {
                    return None;
                }
                let (cx, cy) = (fx.floor() as isize, fy.floor() as isize);
                let mut best: Option<(f32, u32)> = None;
                for row in (cy - 1).max(0)..=(cy + 1).min(ny as isize - 1) {
                    let (c0, c1) = ((cx - 1).max(0), (cx + 1).min(nx as isize - 1));
                    if c0 > c1 {
                        continue;
                    }
                    let first = row as usize * nx;
                    let run = start[first + c0 as usize]..start[first + c1 as usize + 1];
                    for &j in &order[run.start as usize..run.end as usize] {
                        let q = point(j as usize);
                        let d2 = (p[0] - q[0]) * (p[0] - q[0])
                            + (p[1] - q[1]) * (p[1] - q[1])
                            + (p[2] - q[2]) * (p[2] - q[2]);
                        if d2 <= r2 && best.is_none_or(|b| (d2, j) < b) {
                            best = Some((d2, j));
                        }
                    }
                }
                best.map(|(_, j)| (k, labels_in[j as usize]))
            })
            .collect();
        for &(k, label) in &joined {
            labels[k] = label;
        }
        joined.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_joins_the_nearest_cluster_within_the_radius() {
        // Two clusters on the x axis (0 at x 0 and 0.1, 1 at x 1.0); noise at x 0.25 (0.15 from
        // cluster 0), 0.6 (0.4 from cluster 1, 0.5 from 0), 0.85 (0.15 from 1), and at x 0.38,
        // 0.13 from the noise point at 0.25 only.
        let xs = [0.0, 0.1, 1.0, 0.25, 0.6, 0.85, 0.38];
        let points: Vec<[f32; 3]> = xs.iter().map(|&x| [x, 0.0, 0.0]).collect();
        let mut labels = vec![0, 0, 1, NOISE, NOISE, NOISE, NOISE];
        assert_eq!(
            NoiseAttach::default().run(&mut labels, |k| points[k], 0.2),
            2
        );
        assert_eq!(
            labels,
            [0, 0, 1, 0, NOISE, 1, NOISE],
            "no chain through a joined point"
        );
        // In 3D: (0.1, 0.3, 0.39) lies 0.492 from (0.1, 0, 0), (0.1, 0.3, 0.41) 0.508.
        let points = [[0.1, 0.0, 0.0], [0.1, 0.3, 0.39], [0.1, 0.3, 0.41]];
        let mut labels = [4, NOISE, NOISE];
        assert_eq!(
            NoiseAttach::default().run(&mut labels, |k| points[k], 0.5),
            1
        );
        assert_eq!(labels, [4, 4, NOISE]);
    }

    /// What [`NoiseAttach::run`] promises, by brute force.
    fn reference(labels: &[i32], points: &[[f32; 3]], radius: f32) -> Vec<i32> {
        let d2 = |a: &[f32; 3], b: &[f32; 3]| {
            (a[0] - b[0]) * (a[0] - b[0])
                + (a[1] - b[1]) * (a[1] - b[1])
                + (a[2] - b[2]) * (a[2] - b[2])
        };
        (0..labels.len())
            .map(|k| {
                if labels[k] != NOISE {
                    return labels[k];
                }
                (0..labels.len())
                    .filter(|&j| labels[j] != NOISE)
                    .map(|j| (d2(&points[k], &points[j]), j))
                    .filter(|&(d, _)| d <= radius * radius)
                    .min_by(|a, b| a.partial_cmp(b).unwrap())
                    .map_or(NOISE, |(_, j)| labels[j])
            })
            .collect()
    }

    #[test]
    fn the_grid_finds_what_brute_force_finds() {
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut attach = NoiseAttach::default();
        // Clumps of points in a 6 m box, a third of them noise; radii below, at and above the
        // clumps' spacing; and a region so wide for its radius that the grid's cells widen.
        for (n, side, radius) in [
            (600, 6.0, 0.15),
            (600, 6.0, 0.5),
            (400, 6.0, 2.0),
            (300, 1e7, 0.01),
        ] {
            let points: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    [
                        rng.range(0.0, side) as f32,
                        rng.range(0.0, side) as f32,
                        rng.range(0.0, 2.0) as f32,
                    ]
                })
                .collect();
            let labels: Vec<i32> = (0..n)
                .map(|_| {
                    if rng.range(0.0, 1.0) < 0.33 {
                        NOISE
                    } else {
                        rng.range(0.0, 5.0) as i32
                    }
                })
                .collect();
            let want = reference(&labels, &points, radius);
            let mut got = labels.clone();
            let joined = attach.run(&mut got, |k| points[k], radius);
            assert_eq!(got, want, "{n} points, side {side}, radius {radius}");
            let moved = labels.iter().zip(&got).filter(|(a, b)| a != b).count();
            assert_eq!(joined, moved);
            if side < 10.0 && radius >= 0.5 {
                assert!(joined > 0, "radius {radius}");
            }
        }
    }

    #[test]
    fn nothing_to_join_is_no_change() {
        let mut attach = NoiseAttach::default();
        let points = [[0.0; 3], [0.1, 0.0, 0.0]];
        let mut all_noise = [NOISE; 2];
        assert_eq!(attach.run(&mut all_noise, |k| points[k], 1.0), 0);
        assert_eq!(all_noise, [NOISE; 2]);
        let mut none = [0, 1];
        assert_eq!(attach.run(&mut none, |k| points[k], 1.0), 0);
        assert_eq!(none, [0, 1]);
        assert_eq!(attach.run(&mut [], |_| [0.0; 3], 1.0), 0);
    }
}
