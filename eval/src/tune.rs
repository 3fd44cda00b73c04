//! Per-class detection thresholds picked on validation data: the model runs over every split
//! at each τ of a grid (one τ for all classes), and each known-thing class takes the τ at
//! which its PQ, pooled over the splits, is highest. A rare class's scores run lower than a
//! common class's, so one τ for all is a poor compromise.
//!
//! A class's own PQ does not see what its false detections cost the others: a detection on an
//! unknown object takes that object's points from U. The joint refinement starts from the
//! per-class picks and moves one class's τ at a time over the grid, keeping a move where it
//! raises the sum over the splits of UQ + known-thing PQ + stuff PQ, until a pass moves none.

use std::path::Path;
use std::sync::Arc;

use osis::config::{Absorption, ClassKind, GroundGate};
use osis::dataset::Dataset;
use osis::{Error, Model, Result};
use serde::Serialize;

use crate::metrics::{Counts, Summary};
use crate::{evaluate, predict, Method, Overrides};

/// What [`tune_thresholds`] found.
#[derive(Clone, Debug, Serialize)]
pub struct TuneReport {
    /// The thing classes, in the model's order.
    pub classes: Vec<String>,
    #[serde(serialize_with = "shortest")]
    pub grid: Vec<f32>,
    /// `pq[g][c]`: class c's PQ (%) at τ = `grid[g]`, pooled over the splits.
    pub pq: Vec<Vec<f64>>,
    /// Class c's instances in the splits, as TP + FN at the grid's first τ (the evaluator
    /// does not count an unmatched segment under `min_points`); a class with none keeps the
    /// model's τ.
    pub instances: Vec<u64>,
    /// The τ picked per class.
    #[serde(serialize_with = "shortest")]
    pub picked: Vec<f32>,
    /// How many of the nearest thing anchors each point was scored against.
    pub k_nearest: usize,
    /// The box gate's margin while tuning (None: no gate).
    #[serde(serialize_with = "shortest_opt")]
    pub thing_box_margin: Option<f32>,
    /// The ground gate while tuning (None: no gate).
    #[serde(serialize_with = "shortest_gate")]
    pub ground_gate: Option<GroundGate>,
    /// The ground removal's height while tuning (None: none).
    #[serde(serialize_with = "shortest_opt")]
    pub ground_removal: Option<f32>,
    /// The noise attach's radius while tuning (None: none).
    #[serde(serialize_with = "shortest_opt")]
    pub noise_attach: Option<f32>,
    /// The fragment absorption while tuning (None: none).
    #[serde(serialize_with = "shortest_absorption")]
    pub absorption: Option<Absorption>,
    /// The joint refinement's path, if it ran: the per-class picks first, then every move it
    /// kept. `picked` is its last τ.
    pub joint: Option<Vec<JointStep>>,
}

/// One point of the joint refinement: per-class τ and what they scored.
#[derive(Clone, Debug, Serialize)]
pub struct JointStep {
    #[serde(serialize_with = "shortest")]
    pub thresholds: Vec<f32>,
    /// Per split, UQ + known-thing PQ + stuff PQ (%); `sum` adds them up.
    pub splits: Vec<f64>,
    pub sum: f64,
}

/// An f32 as the f64 of its shortest decimal form (0.9995, not 0.9994999766349792), which is
/// how it stays short in the record (a JSON value holds f64s).
fn short(x: f32) -> f64 {
    x.to_string()
        .parse()
        .expect("a float's decimal form parses")
}

/// f32s as their shortest decimal forms.
fn shortest<S: serde::Serializer>(v: &[f32], s: S) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::SerializeSeq;
    let mut seq = s.serialize_seq(Some(v.len()))?;
    for &x in v {
        seq.serialize_element(&short(x))?;
    }
    seq.end()
}

/// An optional f32 as its shortest decimal form.
fn shortest_opt<S: serde::Serializer>(
    v: &Option<f32>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    v.map(short).serialize(s)
}

/// A ground gate with its height in its shortest decimal form.
fn shortest_gate<S: serde::Serializer>(
    g: &Option<GroundGate>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    g.as_ref()
        .map(|g| {
            serde_json::json!({
                "classes": g.classes,
                "max_height": short(g.max_height),
                "thing_clearance": g.thing_clearance.map(short),
                "unknown_clearance": g.unknown_clearance.map(short),
            })
        })
        .serialize(s)
}

fn shortest_absorption<S: serde::Serializer>(
    a: &Option<Absorption>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    a.map(|a| {
        serde_json::json!({
            "min_ratio": short(a.min_ratio),
            "min_contact": short(a.min_contact),
            "max_gap": short(a.max_gap),
        })
    })
    .serialize(s)
}

/// The OSIS method's predictions of `ds` under `overrides`, written to `out`, and their scores.
fn osis_on(
    model: &Arc<Model>,
    ds: &Dataset,
    overrides: &Overrides,
    out: &Path,
    min_points: u64,
    range: Option<f32>,
) -> Result<Summary> {
    let osis = Method::Osis { beta: None };
    predict(ds, Some(model.clone()), &osis, overrides, out)?;
    evaluate(ds, out, min_points, range)
}

/// Pick a τ per thing class of `model` on `datasets` (predictions go under `work`), with the
/// settings of `fixed` over the model's (its τ, if any, is replaced by the grid's). Each class
/// takes its best PQ on the grid (the higher τ on a tie); a class absent from every split
/// keeps the model's τ. With `joint`, the picks are then refined as the module says (a move
/// must raise the sum; ties keep the τ before), and `heard` hears of every τ it scores and
/// whether it kept it.
#[allow(clippy::too_many_arguments)]
pub fn tune_thresholds(
    model: Arc<Model>,
    datasets: &[Dataset],
    grid: &[f32],
    min_points: u64,
    range: Option<f32>,
    fixed: &Overrides,
    work: &Path,
    joint: bool,
    mut heard: impl FnMut(&JointStep, bool),
) -> Result<TuneReport> {
    if grid.is_empty() || grid.iter().any(|t| !(0.0..=1.0).contains(t)) {
        return Err(Error::InvalidArgument(format!(
            "the τ grid must be one or more values in [0, 1], got {grid:?}"
        )));
    }
    if datasets.is_empty() {
        return Err(Error::InvalidArgument(
            "no validation split to tune on".into(),
        ));
    }
    let cfg = model.config().clone();
    let tuned = fixed.apply(cfg.inference.clone());
    let things: Vec<_> = cfg
        .classes
        .iter()
        .filter(|c| c.kind == ClassKind::Thing)
        .collect();
    let mut pq = Vec::with_capacity(grid.len());
    let mut instances = vec![0; things.len()];
    for (g, &tau) in grid.iter().enumerate() {
        let mut pooled = vec![Counts::default(); things.len()];
        for (d, ds) in datasets.iter().enumerate() {
            let overrides = Overrides {
                score_threshold: Some(tau),
                ..fixed.clone()
            };
            let out = work.join(format!("tau{g}-split{d}"));
            let summary = osis_on(&model, ds, &overrides, &out, min_points, range)?;
            for (acc, class) in pooled.iter_mut().zip(&things) {
                if let Some(r) = summary.classes.iter().find(|r| r.id == class.label_id) {
                    acc.tp += r.counts.tp;
                    acc.fp += r.counts.fp;
                    acc.fn_ += r.counts.fn_;
                    acc.iou_sum += r.counts.iou_sum;
                }
            }
        }
        if g == 0 {
            // TP + FN is the number of ground-truth instances, whatever τ.
            instances = pooled.iter().map(|c| c.tp + c.fn_).collect();
        }
        pq.push(pooled.iter().map(|c| c.panoptic().pq).collect::<Vec<_>>());
    }
    let default = cfg.inference.score_threshold;
    let mut picked: Vec<f32> = (0..things.len())
        .map(|c| {
            if instances[c] == 0 {
                return default;
            }
            let mut best = 0;
            for g in 1..grid.len() {
                let (a, b) = (pq[g][c], pq[best][c]);
                if a > b || (a == b && grid[g] > grid[best]) {
                    best = g;
                }
            }
            grid[best]
        })
        .collect();
    let joint = if joint {
        let score = |thresholds: &[f32]| -> Result<JointStep> {
            let mut splits = Vec::with_capacity(datasets.len());
            for (d, ds) in datasets.iter().enumerate() {
                let overrides = Overrides {
                    class_score_thresholds: Some(thresholds.to_vec()),
                    ..fixed.clone()
                };
                let out = work.join(format!("joint-split{d}"));
                let s = osis_on(&model, ds, &overrides, &out, min_points, range)?;
                splits.push(s.unknown_uq + s.thing_pq + s.stuff_pq);
            }
            Ok(JointStep {
                thresholds: thresholds.to_vec(),
                sum: splits.iter().sum(),
                splits,
            })
        };
        let mut path = vec![score(&picked)?];
        heard(&path[0], true);
        let mut tried = vec![picked.clone()];
        loop {
            let before = path.len();
            for c in (0..things.len()).filter(|&c| instances[c] > 0) {
                for &tau in grid {
                    let mut t = picked.clone();
                    t[c] = tau;
                    if tried.contains(&t) {
                        continue;
                    }
                    tried.push(t.clone());
                    let step = score(&t)?;
                    let kept = step.sum > path.last().expect("the start is scored").sum;
                    heard(&step, kept);
                    if kept {
                        picked = t;
                        path.push(step);
                    }
                }
            }
            if path.len() == before {
                break;
            }
        }
        Some(path)
    } else {
        None
    };
    Ok(TuneReport {
        classes: things.iter().map(|c| c.name.clone()).collect(),
        grid: grid.to_vec(),
        pq,
        instances,
        picked,
        k_nearest: tuned.k_nearest,
        thing_box_margin: tuned.thing_box_margin,
        ground_gate: tuned.ground_gate.clone(),
        ground_removal: tuned.ground_removal,
        noise_attach: tuned.noise_attach,
        absorption: tuned.absorption,
        joint,
    })
}
