//! Closed-set perception: each point is scored against the prototypes of its k nearest thing
//! anchors and every stuff prototype by eq. (1), and against the learned constant U; the argmax
//! is its instance, and U means "unknown".

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::decode::Prototype;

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
    let d2: f32 = phi
        .iter()
        .zip(&proto.mu)
        .map(|(a, b)| (a - b) * (a - b))
        .sum();
    let f = phi.len() as f32;
    -d2 * 0.5 * (-proto.log_var).exp() - 0.5 * f * proto.log_var
}

/// One point's result: its assignment and the softmax probability of U among its candidates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Association {
    pub assignment: Assignment,
    pub unknown_prob: f32,
}

/// Thing prototypes with the BEV object centre of their anchor.
pub struct ThingSet<'a> {
    pub centers: &'a [[f32; 2]],
    pub prototypes: &'a [Prototype],
}

/// Associate every point (with embedding `embeddings[i*F..(i+1)*F]`) to a prototype or U.
pub fn associate(
    points: &[[f32; 3]],
    embeddings: &[f32],
    dim: usize,
    things: &ThingSet,
    stuff: &[Prototype],
    unknown_score: f32,
    k_nearest: usize,
) -> Vec<Association> {
    assert_eq!(embeddings.len(), points.len() * dim);
    assert_eq!(things.centers.len(), things.prototypes.len());
    let n_things = things.prototypes.len();
    // With no more prototypes than k, every point sees all of them: no tree needed.
    let tree = if n_things > k_nearest {
        ImmutableKdTree::<f32, 2>::new_from_slice(things.centers).ok()
    } else {
        None
    };
    let k = NonZero::new(k_nearest.max(1)).expect("k >= 1");
    points
        .par_iter()
        .zip(embeddings.par_chunks(dim))
        .map_init(Vec::new, |candidates: &mut Vec<u32>, (p, phi)| {
            candidates.clear();
            match &tree {
                Some(t) => {
                    let hits = t
                        .query(&[p[0], p[1]])
                        .nearest_n::<SquaredEuclidean<f32>>(k)
                        .execute();
                    candidates.extend(hits.iter().map(|h| h.item));
                    // Ascending prototype order makes ties resolve the same way every run.
                    candidates.sort_unstable();
                }
                None => candidates.extend(0..n_things as u32),
            }
            let mut best = (Assignment::Unknown, unknown_score);
            let mut scores = Vec::with_capacity(candidates.len() + stuff.len());
            for &t in candidates.iter() {
                let s = association_score(phi, &things.prototypes[t as usize]);
                scores.push(s);
                if s > best.1 {
                    best = (Assignment::Thing(t), s);
                }
            }
            for (i, proto) in stuff.iter().enumerate() {
                let s = association_score(phi, proto);
                scores.push(s);
                if s > best.1 {
                    best = (Assignment::Stuff(i as u32), s);
                }
            }
            let max = scores.iter().copied().fold(unknown_score, f32::max);
            let denom: f32 =
                (unknown_score - max).exp() + scores.iter().map(|s| (s - max).exp()).sum::<f32>();
            Association {
                assignment: best.0,
                unknown_prob: (unknown_score - max).exp() / denom,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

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
        };
        let pts = [[0.0, 0.0, 0.0]];
        // a (stuff) wins over b (thing) and over U = −1.
        let r = associate(&pts, &phi, 2, &things, std::slice::from_ref(&a), -1.0, 4);
        assert_eq!(r[0].assignment, Assignment::Stuff(0));
        let e = |s: f32| s.exp();
        let want = e(-1.0) / (e(-1.0) + e(-0.5) + e(-1.0 - 2f32.ln()));
        assert!((r[0].unknown_prob - want).abs() < 1e-6);
        // With U above both, the point is unknown.
        let r = associate(&pts, &phi, 2, &things, std::slice::from_ref(&a), -0.1, 4);
        assert_eq!(r[0].assignment, Assignment::Unknown);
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
        };
        let pts = [[9.0, 0.0, 0.0]];
        let r = associate(&pts, &[0.0], 1, &things, &[], -100.0, 2);
        assert_eq!(r[0].assignment, Assignment::Thing(1));
        let r = associate(&pts, &[0.0], 1, &things, &[], -100.0, 10);
        assert_eq!(r[0].assignment, Assignment::Thing(9));
    }
}
