//! Exact DBSCAN (Ester et al. 1996) with scikit-learn's conventions: a point is core when at
//! least `min_points` points, itself included, lie within `eps` (distance ≤ eps); clusters are
//! the connected components of core points plus the border points within eps of a core point;
//! the rest is noise (−1). Cluster labels are numbered in order of their lowest-index core point,
//! and a border point reachable from several clusters joins the lowest-numbered one — exactly
//! what scikit-learn's DBSCAN outputs on the same data.
//!
//! Neighbour search uses kiddo on the (dim)-dimensional features, in parallel with rayon.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Largest feature dimension [`dbscan`] accepts (3 + an embedding of up to 29).
pub const MAX_DIM: usize = 32;

/// Label of a noise point.
pub const NOISE: i32 = -1;

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// DBSCAN of `features` (`n × dim`, row-major). Returns one label per point: 0, 1, … or −1.
pub fn dbscan(features: &[f32], dim: usize, eps: f32, min_points: usize) -> Result<Vec<i32>> {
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
    if let Some(i) = features.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "feature {} of point {} is not finite ({})",
            i % dim,
            i / dim,
            features[i]
        )));
    }
    if features.len() / dim > u32::MAX as usize {
        return Err(Error::InvalidArgument("more than 2^32 − 1 points".into()));
    }
    let neighbours = neighbourhoods(features, dim, eps);
    Ok(label(&neighbours, min_points))
}

/// For every point, the indices of the points within eps (itself included).
fn neighbourhoods(features: &[f32], dim: usize, eps: f32) -> Vec<Vec<u32>> {
    macro_rules! dispatch {
        ($($k:literal)*) => {
            match dim {
                $($k => neighbourhoods_k::<$k>(features, eps),)*
                _ => unreachable!("dimension checked by the caller"),
            }
        };
    }
    dispatch!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27 28 29 30 31 32)
}

fn neighbourhoods_k<const K: usize>(features: &[f32], eps: f32) -> Vec<Vec<u32>> {
    let points: Vec<[f32; K]> = features
        .chunks_exact(K)
        .map(|c| c.try_into().expect("chunk of K"))
        .collect();
    if points.is_empty() {
        return Vec::new();
    }
    let eps2 = eps * eps;
    let tree = ImmutableKdTree::<f32, K>::new_from_slice(&points)
        .expect("a point count that fits u32 builds a tree");
    // The tree's own distance may round differently: ask for a little more, then decide
    // membership with one exact rule, so the result does not depend on the tree's arithmetic.
    let search = eps2 * (1.0 + 1e-5) + f32::MIN_POSITIVE;
    points
        .par_iter()
        .map(|p| {
            let mut out = Vec::new();
            tree.query(p)
                .within::<SquaredEuclidean<f32>>(search)
                .unsorted()
                .without_distances()
                .visit(|hit| {
                    let j = hit.item;
                    if sq_dist(p, &points[j as usize]) <= eps2 {
                        out.push(j);
                    }
                });
            out.sort_unstable();
            out
        })
        .collect()
}

/// Labels from neighbourhoods, scikit-learn's numbering.
fn label(neighbours: &[Vec<u32>], min_points: usize) -> Vec<i32> {
    let n = neighbours.len();
    let core: Vec<bool> = neighbours.iter().map(|nb| nb.len() >= min_points).collect();
    // Union-find over core–core edges.
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut i: u32) -> u32 {
        while parent[i as usize] != i {
            let up = parent[parent[i as usize] as usize];
            parent[i as usize] = up;
            i = up;
        }
        i
    }
    for i in 0..n {
        if !core[i] {
            continue;
        }
        for &j in &neighbours[i] {
            if (j as usize) > i && core[j as usize] {
                let (a, b) = (find(&mut parent, i as u32), find(&mut parent, j));
                if a != b {
                    parent[a.max(b) as usize] = a.min(b);
                }
            }
        }
    }
    // Number the components by their lowest-index core point.
    let mut labels = vec![NOISE; n];
    let mut root_label = vec![NOISE; n];
    let mut next = 0;
    for i in 0..n {
        if core[i] {
            let r = find(&mut parent, i as u32) as usize;
            if root_label[r] == NOISE {
                root_label[r] = next;
                next += 1;
            }
            labels[i] = root_label[r];
        }
    }
    // A border point joins the lowest-numbered cluster among its core neighbours.
    for i in 0..n {
        if !core[i] {
            labels[i] = neighbours[i]
                .iter()
                .filter(|&&j| core[j as usize])
                .map(|&j| labels[j as usize])
                .min()
                .unwrap_or(NOISE);
        }
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook O(n²) algorithm, written as scikit-learn's `dbscan_inner` runs it.
    fn reference(features: &[f32], dim: usize, eps: f32, min_points: usize) -> Vec<i32> {
        let n = features.len() / dim;
        let pt = |i: usize| &features[i * dim..(i + 1) * dim];
        let nb: Vec<Vec<usize>> = (0..n)
            .map(|i| {
                (0..n)
                    .filter(|&j| sq_dist(pt(i), pt(j)) <= eps * eps)
                    .collect()
            })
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

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32) / (1u64 << 24) as f32
    }

    #[test]
    fn matches_the_quadratic_reference_on_random_data() {
        let mut seed = 42;
        for (dim, n, eps, minp) in [
            (2, 400, 0.06, 4),
            (3, 600, 0.1, 5),
            (11, 300, 0.5, 3),
            (1, 200, 0.01, 2),
        ] {
            // Blobs plus uniform noise, so that core, border and noise points all occur.
            let mut f = Vec::with_capacity(n * dim);
            for i in 0..n {
                let centre = (i % 5) as f32 * 0.2;
                for _ in 0..dim {
                    let v = if i % 4 == 0 {
                        lcg(&mut seed)
                    } else {
                        centre + 0.05 * lcg(&mut seed)
                    };
                    f.push(v);
                }
            }
            let got = dbscan(&f, dim, eps, minp).unwrap();
            let want = reference(&f, dim, eps, minp);
            assert_eq!(got, want, "dim {dim}");
            assert!(
                got.contains(&NOISE) && got.iter().any(|&l| l > 0),
                "dim {dim}: degenerate case"
            );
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
        assert_eq!(dbscan(&[], 3, 0.5, 1).unwrap(), Vec::<i32>::new());
    }
}
