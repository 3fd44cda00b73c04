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

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::cluster::NOISE;
use crate::lanes::sq_dist;
use crate::neighbours::PlaneCells;

/// The noise attach's buffers, kept from call to call.
#[derive(Debug, Default)]
pub struct NoiseAttach {
    /// The clustered points, by their index in the labels.
    grid: PlaneCells,
}

impl NoiseAttach {
    /// Every point labelled [`NOISE`] takes the label of its nearest labelled point, in 3D,
    /// where that lies within `radius` (distance ≤ radius; of two at the same distance, the
    /// one first in the labels); the others keep theirs. Decided on the labels as they came in:
    /// an attached point draws no other. `point(k)` is where the point labelled `labels[k]`
    /// lies. Returns how many points joined a cluster.
    ///
    /// The clustered points go into a [`PlaneCells`] grid, so a noise point looks only at the
    /// 3 × 3 cells around its own: on the bench frame 17k noise points, of which 300 join,
    /// took 13–19 ms on a k-d tree over the 18k clustered ones, most of it for the points far
    /// from any cluster.
    pub fn run<P>(&mut self, labels: &mut [i32], point: P, radius: f32) -> usize
    where
        P: Fn(usize) -> [f32; 3] + Sync,
    {
        if radius.is_nan() || radius <= 0.0 {
            return 0;
        }
        let grid = &mut self.grid;
        grid.build(
            radius,
            (labels.iter().enumerate())
                .filter(|(_, l)| **l != NOISE)
                .map(|(k, _)| (k as u32, point(k))),
        );
        if grid.is_empty() || grid.len() == labels.len() {
            return 0;
        }
        let (grid, labels_in) = (&*grid, &*labels);
        let r2 = radius * radius;
        let joined: Vec<(usize, i32)> = (0..labels_in.len())
            .into_par_iter()
            .filter(|&k| labels_in[k] == NOISE)
            .filter_map(|k| {
                let p = point(k);
                let mut best: Option<(f32, u32)> = None;
                grid.near(&p, |j, q| {
                    let d2 = sq_dist(&p, q);
                    if d2 <= r2 && best.is_none_or(|b| (d2, j) < b) {
                        best = Some((d2, j));
                    }
                    ControlFlow::Continue(())
                });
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
