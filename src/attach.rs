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

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::cluster::NOISE;

/// Every point labelled [`NOISE`] takes the label of its nearest labelled point, in 3D, where
/// that lies within `radius` (distance ≤ radius); the others keep theirs. Decided on the labels
/// as they came in: an attached point draws no other. `points[k]` is where the point labelled
/// `labels[k]` lies. Returns how many points joined a cluster.
pub fn attach_noise(labels: &mut [i32], points: &[[f32; 3]], radius: f32) -> usize {
    assert_eq!(labels.len(), points.len(), "a position per label");
    let clustered: Vec<usize> = (0..labels.len()).filter(|&k| labels[k] != NOISE).collect();
    if clustered.is_empty() || clustered.len() == labels.len() {
        return 0;
    }
    let cloud: Vec<[f32; 3]> = clustered.iter().map(|&k| points[k]).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&cloud)
        .expect("fewer than 2^32 points build a tree");
    let r2 = radius * radius;
    let joined: Vec<(usize, i32)> = (0..labels.len())
        .into_par_iter()
        .filter(|&k| labels[k] == NOISE)
        .filter_map(|k| {
            let nearest = tree
                .query(&points[k])
                .nearest_one::<SquaredEuclidean<f32>>()
                .execute();
            (nearest.distance <= r2).then(|| (k, labels[clustered[nearest.item as usize]]))
        })
        .collect();
    for &(k, label) in &joined {
        labels[k] = label;
    }
    joined.len()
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
        assert_eq!(attach_noise(&mut labels, &points, 0.2), 2);
        assert_eq!(
            labels,
            [0, 0, 1, 0, NOISE, 1, NOISE],
            "no chain through a joined point"
        );
        // In 3D: (0.1, 0.3, 0.39) lies 0.492 from (0.1, 0, 0), (0.1, 0.3, 0.41) 0.508.
        let points = [[0.1, 0.0, 0.0], [0.1, 0.3, 0.39], [0.1, 0.3, 0.41]];
        let mut labels = [4, NOISE, NOISE];
        assert_eq!(attach_noise(&mut labels, &points, 0.5), 1);
        assert_eq!(labels, [4, 4, NOISE]);
    }

    #[test]
    fn nothing_to_join_is_no_change() {
        let points = [[0.0; 3], [0.1, 0.0, 0.0]];
        let mut all_noise = [NOISE; 2];
        assert_eq!(attach_noise(&mut all_noise, &points, 1.0), 0);
        assert_eq!(all_noise, [NOISE; 2]);
        let mut none = [0, 1];
        assert_eq!(attach_noise(&mut none, &points, 1.0), 0);
        assert_eq!(none, [0, 1]);
        assert_eq!(attach_noise(&mut [], &[], 1.0), 0);
    }
}
