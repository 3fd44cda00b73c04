//! Panoptic quality for known classes and unknown quality for annotated unknown instances,
//! following `../shared/notes/evaluation-protocol.md` (the official SemanticKITTI evaluator's
//! conventions):
//!
//! - points whose ground truth is void are removed from both sides;
//! - a segment of a class is the points of one instance id within that class (a stuff class,
//!   whose points carry instance 0, is one segment per scan); instance id 0 of a thing class is
//!   one segment too, as in the official evaluator;
//! - a match needs IoU strictly above 0.5; unmatched segments count as FN / FP only with at
//!   least `min_points` points;
//! - counts are summed over the split; per class SQ = ΣIoU/TP, RQ = TP/(TP + ½FP + ½FN),
//!   PQ = SQ·RQ, then the mean over the classes of a group that occur (TP + FP + FN > 0);
//! - unknown: predictions labelled unknown with an instance id against annotated unknown
//!   instances; SQ = ΣIoU/TP, RQ = TP/(TP + FN) (recall, no precision), UQ = SQ·RQ, pooled over
//!   all unknown instances as in the paper, with a per-type breakdown.

use std::collections::{BTreeMap, HashMap};

use osis::dataset::{ClassTable, Group};
use osis::io::unpack_label;
use osis::{Error, Result};
use serde::Serialize;

/// Running counts of one class (or of the pooled unknown instances).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Counts {
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    pub iou_sum: f64,
}

/// Quality figures in percent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Quality {
    pub pq: f64,
    pub sq: f64,
    pub rq: f64,
}

impl Counts {
    fn sq(&self) -> f64 {
        if self.tp == 0 {
            0.0
        } else {
            self.iou_sum / self.tp as f64
        }
    }

    /// PQ/SQ/RQ with RQ = TP / (TP + ½FP + ½FN).
    pub fn panoptic(&self) -> Quality {
        let d = self.tp as f64 + 0.5 * self.fp as f64 + 0.5 * self.fn_ as f64;
        let rq = if d == 0.0 { 0.0 } else { self.tp as f64 / d };
        Quality {
            pq: 100.0 * self.sq() * rq,
            sq: 100.0 * self.sq(),
            rq: 100.0 * rq,
        }
    }

    /// UQ/SQ/RQ with RQ = TP / (TP + FN) (recall); `pq` holds UQ.
    pub fn recall(&self) -> Quality {
        let d = (self.tp + self.fn_) as f64;
        let rq = if d == 0.0 { 0.0 } else { self.tp as f64 / d };
        Quality {
            pq: 100.0 * self.sq() * rq,
            sq: 100.0 * self.sq(),
            rq: 100.0 * rq,
        }
    }

    fn occurs(&self) -> bool {
        self.tp + self.fp + self.fn_ > 0
    }
}

/// Accumulates a split, scan by scan.
pub struct Evaluator {
    table: ClassTable,
    min_points: u64,
    known: BTreeMap<u32, Counts>,
    unknown: Counts,
    unknown_by_type: BTreeMap<u32, Counts>,
    scans: usize,
}

#[derive(Debug, Default)]
struct Segments {
    size: HashMap<u32, u64>,
}

impl Evaluator {
    pub fn new(table: ClassTable, min_points: u64) -> Self {
        let known = table
            .labels
            .iter()
            .filter(|l| matches!(l.group, Group::Thing | Group::Stuff))
            .map(|l| (l.id, Counts::default()))
            .collect();
        Self {
            table,
            min_points,
            known,
            unknown: Counts::default(),
            unknown_by_type: BTreeMap::new(),
            scans: 0,
        }
    }

    /// Add one scan: packed ground-truth and predicted labels of the same points.
    pub fn add_scan(&mut self, gt: &[u32], pred: &[u32]) -> Result<()> {
        if gt.len() != pred.len() {
            return Err(Error::InvalidArgument(format!(
                "{} predicted labels for {} ground-truth points",
                pred.len(),
                gt.len()
            )));
        }
        self.scans += 1;
        let unknown_id = self.table.unknown_label_id;
        // Known classes: segments keyed by (class, instance).
        let mut gt_seg: HashMap<(u32, u32), u64> = HashMap::new();
        let mut pred_seg: HashMap<(u32, u32), u64> = HashMap::new();
        let mut inter: HashMap<(u32, u32, u32), u64> = HashMap::new();
        // Unknown: ground truth keyed by the full 32-bit label, predictions by instance.
        let mut gt_unk: HashMap<u32, u64> = HashMap::new();
        let mut pred_unk = Segments::default();
        let mut inter_unk: HashMap<(u32, u32), u64> = HashMap::new();
        for (&g, &p) in gt.iter().zip(pred) {
            let (gs, gi) = unpack_label(g);
            let group = self.table.group(gs);
            if group == Group::Void {
                continue;
            }
            let (ps, pi) = unpack_label(p);
            let g_known = self.known.contains_key(&gs);
            let p_known = self.known.contains_key(&ps);
            if g_known {
                *gt_seg.entry((gs, gi)).or_default() += 1;
            }
            if p_known {
                *pred_seg.entry((ps, pi)).or_default() += 1;
            }
            if g_known && gs == ps {
                *inter.entry((gs, pi, gi)).or_default() += 1;
            }
            let g_unk = group == Group::Unknown && gi > 0;
            let p_unk = ps == unknown_id && pi > 0;
            if g_unk {
                *gt_unk.entry(g).or_default() += 1;
            }
            if p_unk {
                *pred_unk.size.entry(pi).or_default() += 1;
            }
            if g_unk && p_unk {
                *inter_unk.entry((pi, g)).or_default() += 1;
            }
        }
        // Known classes: IoU > 0.5 matches are unique.
        let mut matched_gt: HashMap<(u32, u32), bool> = HashMap::new();
        let mut matched_pred: HashMap<(u32, u32), bool> = HashMap::new();
        for (&(c, pi, gi), &n) in &inter {
            let (gp, pp) = (gt_seg[&(c, gi)], pred_seg[&(c, pi)]);
            let iou = n as f64 / (gp + pp - n) as f64;
            if iou > 0.5 {
                let k = self.known.get_mut(&c).expect("known class");
                k.tp += 1;
                k.iou_sum += iou;
                matched_gt.insert((c, gi), true);
                matched_pred.insert((c, pi), true);
            }
        }
        for (key, &n) in &gt_seg {
            if n >= self.min_points && !matched_gt.contains_key(key) {
                self.known.get_mut(&key.0).expect("known class").fn_ += 1;
            }
        }
        for (key, &n) in &pred_seg {
            if n >= self.min_points && !matched_pred.contains_key(key) {
                self.known.get_mut(&key.0).expect("known class").fp += 1;
            }
        }
        // Unknown instances: recall only.
        let mut matched_unk: HashMap<u32, f64> = HashMap::new();
        for (&(pi, g), &n) in &inter_unk {
            let iou = n as f64 / (gt_unk[&g] + pred_unk.size[&pi] - n) as f64;
            if iou > 0.5 {
                matched_unk.insert(g, iou);
            }
        }
        for (&g, &n) in &gt_unk {
            let ty = self.unknown_by_type.entry(unpack_label(g).0).or_default();
            match matched_unk.get(&g) {
                Some(&iou) => {
                    self.unknown.tp += 1;
                    self.unknown.iou_sum += iou;
                    ty.tp += 1;
                    ty.iou_sum += iou;
                }
                None if n >= self.min_points => {
                    self.unknown.fn_ += 1;
                    ty.fn_ += 1;
                }
                None => {}
            }
        }
        Ok(())
    }

    pub fn summary(&self) -> Summary {
        let name = |id: u32| {
            self.table
                .get(id)
                .map_or(format!("{id}"), |l| l.name.clone())
        };
        let mut classes = Vec::new();
        let mut mean = |group: Group| {
            let mut qs = Vec::new();
            for (&id, c) in &self.known {
                if self.table.group(id) == group {
                    let q = c.panoptic();
                    classes.push(ClassResult {
                        id,
                        name: name(id),
                        group: format!("{group:?}").to_lowercase(),
                        quality: q,
                        counts: *c,
                    });
                    if c.occurs() {
                        qs.push(q);
                    }
                }
            }
            let n = qs.len().max(1) as f64;
            Quality {
                pq: qs.iter().map(|q| q.pq).sum::<f64>() / n,
                sq: qs.iter().map(|q| q.sq).sum::<f64>() / n,
                rq: qs.iter().map(|q| q.rq).sum::<f64>() / n,
            }
        };
        let thing = mean(Group::Thing);
        let stuff = mean(Group::Stuff);
        let unknown = self.unknown.recall();
        let unknown_types = self
            .unknown_by_type
            .iter()
            .map(|(&id, c)| ClassResult {
                id,
                name: name(id),
                group: "unknown".into(),
                quality: c.recall(),
                counts: *c,
            })
            .collect();
        Summary {
            scans: self.scans,
            min_points: self.min_points,
            thing_pq: thing.pq,
            thing_sq: thing.sq,
            thing_rq: thing.rq,
            stuff_pq: stuff.pq,
            stuff_sq: stuff.sq,
            stuff_rq: stuff.rq,
            unknown_uq: unknown.pq,
            unknown_sq: unknown.sq,
            unknown_rq: unknown.rq,
            unknown_counts: self.unknown,
            classes,
            unknown_types,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct ClassResult {
    pub id: u32,
    pub name: String,
    pub group: String,
    #[serde(flatten)]
    pub quality: Quality,
    #[serde(flatten)]
    pub counts: Counts,
}

/// The figures of a split, in percent.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub scans: usize,
    pub min_points: u64,
    #[serde(rename = "thing_PQ")]
    pub thing_pq: f64,
    #[serde(rename = "thing_SQ")]
    pub thing_sq: f64,
    #[serde(rename = "thing_RQ")]
    pub thing_rq: f64,
    #[serde(rename = "stuff_PQ")]
    pub stuff_pq: f64,
    #[serde(rename = "stuff_SQ")]
    pub stuff_sq: f64,
    #[serde(rename = "stuff_RQ")]
    pub stuff_rq: f64,
    #[serde(rename = "unknown_UQ")]
    pub unknown_uq: f64,
    #[serde(rename = "unknown_SQ")]
    pub unknown_sq: f64,
    #[serde(rename = "unknown_RQ")]
    pub unknown_rq: f64,
    pub unknown_counts: Counts,
    /// Every known class.
    pub classes: Vec<ClassResult>,
    /// Unknown recall per ground-truth object type (informational).
    pub unknown_types: Vec<ClassResult>,
}

impl Summary {
    /// A table shaped like the paper's Table 1.
    pub fn table(&self, method: &str) -> String {
        let mut s = format!(
            "{:<10} | {:^20} | {:^20} | {:^20}\n{:<10} | {:>6} {:>6} {:>6} | {:>6} {:>6} {:>6} | {:>6} {:>6} {:>6}\n",
            "", "Unknown", "Known Thing", "Known Stuff", "method", "UQ", "RQ", "SQ", "PQ", "RQ", "SQ", "PQ", "RQ", "SQ"
        );
        s.push_str(&format!(
            "{:<10} | {:>6.1} {:>6.1} {:>6.1} | {:>6.1} {:>6.1} {:>6.1} | {:>6.1} {:>6.1} {:>6.1}\n",
            method, self.unknown_uq, self.unknown_rq, self.unknown_sq, self.thing_pq, self.thing_rq, self.thing_sq,
            self.stuff_pq, self.stuff_rq, self.stuff_sq
        ));
        s.push_str(&format!(
            "\n{:<32} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6}\n",
            "class", "PQ/UQ", "RQ", "SQ", "TP", "FP", "FN"
        ));
        for c in self.classes.iter().chain(&self.unknown_types) {
            s.push_str(&format!(
                "{:<32} {:>7.1} {:>6.1} {:>6.1} {:>6} {:>6} {:>6}\n",
                format!("{} ({})", c.name, c.group),
                c.quality.pq,
                c.quality.rq,
                c.quality.sq,
                c.counts.tp,
                c.counts.fp,
                c.counts.fn_
            ));
        }
        s.push_str(&format!(
            "({} scans, min_points {})\n",
            self.scans, self.min_points
        ));
        s
    }
}
