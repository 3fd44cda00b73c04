//! Fragment absorption (not in the paper), the last stage: a known-thing instance that is only
//! part of a larger unknown object joins that object's instance (see
//! [`crate::config::Absorption`]).
//!
//! The closed-set decision is per point: a detection of a known class on part of an unseen
//! object (a motorbike on a tractor's wheel, a pedestrian on a deer's forequarters) claims the
//! points of that part, and U the rest, so neither instance matches the object. Seen whole,
//! such a detection touches an unknown instance bigger than itself, which a real vehicle,
//! pedestrian or motorbike rarely does.

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::config::Absorption;
use crate::lanes::sq_dist;
use crate::neighbours::PlaneCells;
use crate::result::{centroid_and_height, fit_box, Segmentation, CLASS_UNKNOWN};

/// Apply `rule` to `seg`: every known-thing instance joins the largest unknown instance that
/// has at least `min_ratio` times its points and within `max_gap` of which lie at least
/// `min_contact` of its points (and at least one). Its points become unknown points of that
/// instance, whose box and centroid are fitted again and whose score (the mean U probability
/// of its clustered points) is kept; the instances are then numbered again from 1 in their
/// order. Every decision is taken on the instances as they came in, so none depends on
/// another. Returns how many things joined.
///
/// `pts` are the region's points and `input_index[i]` the input index of `pts[i]`; `seg`
/// labels the input points, and every instance member lies in the region.
pub fn absorb(
    seg: &mut Segmentation,
    pts: &[[f32; 3]],
    input_index: &[u32],
    rule: &Absorption,
) -> usize {
    if !mixed(seg) {
        return 0;
    }
    let n = seg.instances.len();
    // Members of each instance, listed by the threads in pieces of the region's points and
    // joined. Four pieces a thread, since the members do not spread evenly over the points: a
    // Sim4D sweep's two halves held 17k and 36k, and the listing took 0.545 ms at the median
    // of 45 frames in four pieces a thread against 0.593 in one (eight: level with four), in
    // one process, frame by frame in turn.
    let piece = input_index
        .len()
        .div_ceil(4 * rayon::current_num_threads())
        .max(1);
    let pieces: Vec<Vec<Vec<u32>>> = (input_index.par_chunks(piece).enumerate())
        .map(|(c, idx)| {
            let mut members: Vec<Vec<u32>> = vec![Vec::new(); n];
            for (i, &o) in idx.iter().enumerate() {
                let id = seg.instance_ids[o as usize];
                if id != 0 {
                    members[id as usize - 1].push((c * piece + i) as u32);
                }
            }
            members
        })
        .collect();
    let members: Vec<Vec<u32>> = (0..n)
        .map(|k| {
            let mut m = Vec::with_capacity(pieces.iter().map(|p| p[k].len()).sum());
            for p in &pieces {
                m.extend_from_slice(&p[k]);
            }
            m
        })
        .collect();
    absorb_listed(seg, pts, input_index, members, rule)
}

/// Whether `seg` has both known-thing and unknown instances, without which none joins.
pub(crate) fn mixed(seg: &Segmentation) -> bool {
    seg.instances.iter().any(|i| i.is_unknown) && !seg.instances.iter().all(|i| i.is_unknown)
}

/// [`absorb`] given the members of each instance, in its order: indices into `pts`, ascending
/// (the pipeline has them from its stages, and need not list them again from the labels).
pub(crate) fn absorb_listed(
    seg: &mut Segmentation,
    pts: &[[f32; 3]],
    input_index: &[u32],
    mut members: Vec<Vec<u32>>,
    rule: &Absorption,
) -> usize {
    let n = seg.instances.len();
    assert_eq!(members.len(), n, "a member list per instance");
    if !mixed(seg) {
        return 0;
    }
    let bounds: Vec<Bounds> = members
        .par_iter()
        .map(|m| {
            m.iter().fold(Bounds::EMPTY, |mut b, &i| {
                b.add(&pts[i as usize]);
                b
            })
        })
        .collect();
    let sizes: Vec<usize> = members.iter().map(Vec::len).collect();
    let unknown = |k: usize| seg.instances[k].is_unknown;
    // Per thing: the unknown instances it may join, largest first (the first of equals): big
    // enough, and with boxes within the gap of each other.
    let candidates: Vec<Vec<usize>> = (0..n)
        .map(|k| {
            if unknown(k) {
                return Vec::new();
            }
            let mut c: Vec<usize> = (0..n)
                .filter(|&u| {
                    unknown(u)
                        && sizes[u] as f32 >= rule.min_ratio * sizes[k] as f32
                        && bounds[u].grown(rule.max_gap).meets(&bounds[k])
                })
                .collect();
            c.sort_by_key(|&u| (std::cmp::Reverse(sizes[u]), u));
            c
        })
        .collect();
    // A grid over each candidate's points.
    let mut wanted = vec![false; n];
    for &u in candidates.iter().flatten() {
        wanted[u] = true;
    }
    let grids: Vec<Option<PlaneCells>> = (0..n)
        .into_par_iter()
        .map(|u| {
            wanted[u].then(|| {
                let mut grid = PlaneCells::default();
                grid.build(
                    rule.max_gap,
                    members[u].iter().map(|&i| (i, pts[i as usize])),
                );
                grid
            })
        })
        .collect();
    let gap2 = rule.max_gap * rule.max_gap;
    let touches = |grid: &PlaneCells, p: &[f32; 3]| {
        grid.near(p, |_, q| {
            if sq_dist(p, q) <= gap2 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
    };
    // Per instance: the unknown instance it joins, the first candidate that enough of its
    // points touch (in the rule's f32: 0.1 of 10 points is 1 point there, not a hair more).
    let joins: Vec<Option<usize>> = (0..n)
        .into_par_iter()
        .map(|k| {
            let need = rule.min_contact * sizes[k] as f32;
            candidates[k].iter().copied().find(|&u| {
                let grid = grids[u].as_ref().expect("a candidate has a grid");
                let mut touching = 0usize;
                for &i in &members[k] {
                    if touches(grid, &pts[i as usize]) {
                        // At least one point, and enough of them.
                        touching += 1;
                        if touching as f32 >= need {
                            return true;
                        }
                    }
                }
                false
            })
        })
        .collect();
    let absorbed = joins.iter().flatten().count();
    if absorbed == 0 {
        return 0;
    }
    for (k, u) in joins.iter().enumerate() {
        if let Some(u) = *u {
            let moved = std::mem::take(&mut members[k]);
            for &i in &moved {
                seg.class_ids[input_index[i as usize] as usize] = CLASS_UNKNOWN;
            }
            members[u].extend(moved);
        }
    }
    // The grown instances measured again; the joined ones dropped and the rest renumbered.
    // `renumber[id]`: an instance's new id, or that of the one it joined (no joined instance
    // is joined: the unknown ones join none); 0 stays 0.
    let mut kept = Vec::with_capacity(n - absorbed);
    let mut renumber = vec![0u32; n + 1];
    for (k, mut inst) in std::mem::take(&mut seg.instances).into_iter().enumerate() {
        if joins[k].is_some() {
            continue;
        }
        let m = &members[k];
        if m.len() != inst.num_points as usize {
            let spread = centroid_and_height(pts, m);
            inst.centroid = spread.0;
            inst.bbox = fit_box(pts, m, spread);
            inst.num_points = m.len() as u32;
        }
        inst.id = kept.len() as u32 + 1;
        renumber[k + 1] = inst.id;
        kept.push(inst);
    }
    for (k, u) in joins.iter().enumerate() {
        if let Some(u) = *u {
            renumber[k + 1] = renumber[u + 1];
        }
    }
    // On the pool, in one pass over the input's ids (each instance's members in turn, on one
    // thread, took 0.14–0.2 ms of a bench frame).
    seg.instance_ids.par_chunks_mut(16 * 1024).for_each(|ids| {
        for id in ids {
            *id = renumber[*id as usize];
        }
    });
    seg.instances = kept;
    absorbed
}

/// An axis-aligned 3D box.
#[derive(Clone, Copy)]
struct Bounds {
    lo: [f32; 3],
    hi: [f32; 3],
}

impl Bounds {
    /// The box of no point (lo > hi).
    const EMPTY: Self = Self {
        lo: [f32::INFINITY; 3],
        hi: [f32::NEG_INFINITY; 3],
    };

    /// Grow the box to hold `p`.
    #[inline]
    fn add(&mut self, p: &[f32; 3]) {
        for ((lo, hi), v) in self.lo.iter_mut().zip(&mut self.hi).zip(p) {
            *lo = lo.min(*v);
            *hi = hi.max(*v);
        }
    }

    fn grown(&self, by: f32) -> Self {
        Self {
            lo: self.lo.map(|v| v - by),
            hi: self.hi.map(|v| v + by),
        }
    }

    fn meets(&self, o: &Self) -> bool {
        (0..3).all(|a| self.lo[a] <= o.hi[a] && o.lo[a] <= self.hi[a])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::result::{Box3, Instance, Timings, CLASS_IGNORED};

    /// A row of `n` points along x from `x0`, 0.1 m apart.
    fn row(x0: f32, n: usize) -> Vec<[f32; 3]> {
        (0..n).map(|i| [x0 + 0.1 * i as f32, 0.0, 0.5]).collect()
    }

    fn instance(id: u32, class_id: i32, num_points: usize) -> Instance {
        Instance {
            id,
            class_id,
            is_unknown: class_id == CLASS_UNKNOWN,
            num_points: num_points as u32,
            score: 0.5 + id as f32 / 10.0,
            centroid: [0.0; 3],
            bbox: Box3::default(),
        }
    }

    /// Region points: a thing of 10 points (class 1, id 1), then 1 m on an unknown of 6
    /// points (id 3) and 0.25 m past its end another unknown of `big` points (id 4), and far
    /// away a thing of 4 points (class 0, id 2). The input has one ignored point first.
    fn scene(big: usize) -> (Segmentation, Vec<[f32; 3]>, Vec<u32>) {
        let mut pts = row(0.0, 10); // x 0.0 ..= 0.9
        pts.extend(row(1.0, 6)); // x 1.0 ..= 1.5
        pts.extend(row(1.75, big)); // x 1.75 ..
        pts.extend(row(30.0, 4));
        let n = pts.len();
        let input_index: Vec<u32> = (1..=n as u32).collect();
        let mut class_ids = vec![CLASS_IGNORED];
        let mut instance_ids = vec![0];
        for (id, class, count) in [
            (1, 1, 10),
            (3, CLASS_UNKNOWN, 6),
            (4, CLASS_UNKNOWN, big),
            (2, 0, 4),
        ] {
            class_ids.extend(std::iter::repeat_n(class, count));
            instance_ids.extend(std::iter::repeat_n(id, count));
        }
        let seg = Segmentation {
            class_ids,
            instance_ids,
            instances: vec![
                instance(1, 1, 10),
                instance(2, 0, 4),
                instance(3, CLASS_UNKNOWN, 6),
                instance(4, CLASS_UNKNOWN, big),
            ],
            timings: Timings::default(),
            num_anchors: 2,
            num_prototypes: 2,
            embeddings: None,
        };
        (seg, pts, input_index)
    }

    fn rule(min_ratio: f32, min_contact: f32, max_gap: f32) -> Absorption {
        Absorption {
            min_ratio,
            min_contact,
            max_gap,
        }
    }

    /// Each instance's id, class and number of points, in order.
    fn listed(seg: &Segmentation) -> Vec<(u32, i32, u32)> {
        seg.instances
            .iter()
            .map(|i| (i.id, i.class_id, i.num_points))
            .collect()
    }

    #[test]
    fn members_given_as_listed_by_hand_absorb_as_the_labels_do() {
        let (mut seg, pts, idx) = scene(5);
        let mut given = seg.clone();
        // The region's points 0..10, 21..25, 10..16 and 16..21, in the instances' order.
        let members = [0..10, 21..25, 10..16, 16..21].map(|r| r.collect::<Vec<u32>>());
        let r = rule(0.5, 0.0, 0.15);
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 1);
        assert_eq!(
            absorb_listed(&mut given, &pts, &idx, members.to_vec(), &r),
            1
        );
        assert_eq!(given, seg);
    }

    #[test]
    fn a_thing_touching_a_big_enough_unknown_instance_joins_it() {
        let (mut seg, pts, idx) = scene(5);
        let before = seg.clone();
        // The first thing touches only the 6-point unknown (0.1 m away): 6 ≥ 0.5 × 10.
        let r = rule(0.5, 0.0, 0.15);
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 1);
        // Instances numbered again in order: the far thing, the grown unknown, the other.
        assert_eq!(
            listed(&seg),
            [(1, 0, 4), (2, CLASS_UNKNOWN, 16), (3, CLASS_UNKNOWN, 5)]
        );
        // Its points are unknown points of the grown instance; the ignored point is as it was.
        assert_eq!(
            seg.class_ids[..17],
            [[CLASS_IGNORED].as_slice(), &[CLASS_UNKNOWN; 16]].concat()
        );
        assert_eq!(seg.instance_ids[..17], [[0].as_slice(), &[2; 16]].concat());
        assert_eq!(seg.instance_ids[17..], [3, 3, 3, 3, 3, 1, 1, 1, 1]);
        // Its box now spans the joined points (x 0 ..= 1.5); its score is kept.
        let grown = &seg.instances[1];
        assert!((grown.bbox.size[0] - 1.5).abs() < 1e-4, "{:?}", grown.bbox);
        assert!(
            (grown.centroid[0] - 0.75).abs() < 1e-4,
            "{:?}",
            grown.centroid
        );
        assert_eq!(grown.score, before.instances[2].score);
        // The far thing is untouched.
        assert_eq!(
            seg.instances[0],
            Instance {
                id: 1,
                ..before.instances[1].clone()
            }
        );
    }

    #[test]
    fn a_thing_stays_where_the_unknown_instance_is_too_small_or_too_far() {
        // 6 < 0.7 × 10: no join.
        let (mut seg, pts, idx) = scene(5);
        let before = seg.clone();
        let r = rule(0.7, 0.0, 0.15);
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 0);
        assert_eq!(seg, before);
        // A gap under the 0.1 m between them: no join either.
        let r = rule(0.5, 0.0, 0.09);
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 0);
        assert_eq!(seg, before);
    }

    #[test]
    fn a_thing_joins_only_where_enough_of_its_points_touch() {
        // Of the thing's 10 points, only the last (x 0.9) lies within 0.15 m of the unknown
        // instance (x 1.0): a contact of 0.1.
        for (min_contact, joined) in [(0.1, 1), (0.2, 0)] {
            let (mut seg, pts, idx) = scene(5);
            let r = rule(0.5, min_contact, 0.15);
            assert_eq!(absorb(&mut seg, &pts, &idx, &r), joined, "{min_contact}");
        }
    }

    #[test]
    fn a_thing_joins_the_largest_unknown_instance_it_touches() {
        // With a 0.3 m gap the thing reaches only the 6-point instance; with 1.0 m both, and
        // the 20-point one is the larger: the thing joins it, and the 6-point one stays.
        let (mut seg, pts, idx) = scene(20);
        let r = rule(1.0, 0.0, 1.0);
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 1);
        assert_eq!(
            listed(&seg),
            [(1, 0, 4), (2, CLASS_UNKNOWN, 6), (3, CLASS_UNKNOWN, 30)]
        );
        assert_eq!(seg.instance_ids[1..11], [3; 10]);
        // Without an unknown instance nothing can join.
        let (mut seg, pts, idx) = scene(20);
        for o in 11..37 {
            (seg.class_ids[o], seg.instance_ids[o]) = (CLASS_UNKNOWN, 0);
        }
        seg.instances.truncate(2);
        let before = seg.clone();
        assert_eq!(absorb(&mut seg, &pts, &idx, &r), 0);
        assert_eq!(seg, before);
    }
}
