//! Evaluation of open-set instance segmentation: the paper's metrics ([`metrics`]) and the
//! methods compared by them ([`Method`]): OSIS itself, the BottomUp baseline, and a purely
//! geometric pipeline (ground removal + Euclidean clustering, as PCL / Autoware do).

pub mod metrics;
pub mod tune;

use std::path::Path;
use std::sync::Arc;

use osis::attach::NoiseAttach;
use osis::config::{Absorption, GroundGate, InferenceConfig};
use osis::dataset::{Dataset, Group};
use osis::ground::{Floor, GroundGrid};
use osis::io::{pack_label, write_labels};
use osis::rng::SplitMix64;
use osis::{dbscan, Dbscan, Error, Model, Result, Session, CLASS_IGNORED, CLASS_UNKNOWN};

/// How predictions are made.
#[derive(Clone, Debug, PartialEq)]
pub enum Method {
    /// The full method, with the model's (or overridden) β.
    Osis { beta: Option<f32> },
    /// The model's closed-set semantics, then DBSCAN on xyz only for the unknown points.
    BottomUp,
    /// Ground removal, then Euclidean clustering of everything else; no model.
    Euclid(EuclidParams),
    /// The paper's oracle study: ground truth removes the known points, then DBSCAN clusters the
    /// rest on the given features (points, embeddings or both).
    Oracle(OracleFeatures),
}

/// Features of the oracle study's DBSCAN.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OracleFeatures {
    Points,
    Embedding,
    /// β of the model (or --beta).
    Both(Option<f32>),
}

impl Method {
    pub fn parse(name: &str, beta: Option<f32>) -> Result<Self> {
        match name {
            "osis" => Ok(Method::Osis { beta }),
            "bottomup" => Ok(Method::BottomUp),
            "euclid" => Ok(Method::Euclid(EuclidParams::default())),
            "oracle-points" => Ok(Method::Oracle(OracleFeatures::Points)),
            "oracle-embedding" => Ok(Method::Oracle(OracleFeatures::Embedding)),
            "oracle-both" => Ok(Method::Oracle(OracleFeatures::Both(beta))),
            other => Err(Error::InvalidArgument(format!(
                "unknown method `{other}`; methods: osis, bottomup, euclid, oracle-points, oracle-embedding, oracle-both"
            ))),
        }
    }

    pub fn needs_model(&self) -> bool {
        !matches!(self, Method::Euclid(_))
    }
}

/// Parameters of the geometric baseline (Autoware euclidean_cluster-like defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct EuclidParams {
    /// Points within this distance of the fitted ground plane are ground (m).
    pub ground_threshold: f32,
    /// Points closer than this are in the same cluster (m).
    pub cluster_tolerance: f32,
    /// Clusters with fewer points are dropped.
    pub min_cluster: usize,
    /// RANSAC iterations of the ground fit.
    pub iterations: usize,
}

impl Default for EuclidParams {
    fn default() -> Self {
        Self {
            ground_threshold: 0.2,
            cluster_tolerance: 0.5,
            min_cluster: 10,
            iterations: 200,
        }
    }
}

/// The geometric baseline on one sweep: for each point, `Some(true)` for ground, and a cluster
/// label (−1 = none) for the rest.
pub fn euclid(points: &[[f32; 3]], p: &EuclidParams) -> (Vec<bool>, Vec<i32>) {
    // RANSAC plane among the low points; the plane must be near horizontal.
    let low: Vec<usize> = (0..points.len()).filter(|&i| points[i][2] < -1.0).collect();
    let mut rng = SplitMix64::new(0x6E0);
    let mut best: Option<([f32; 3], f32, usize)> = None;
    if low.len() >= 3 {
        for _ in 0..p.iterations {
            let [a, b, c] = [0, 1, 2].map(|_| points[low[rng.below(low.len())]]);
            let (u, v) = (
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
            );
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len < 1e-6 || (n[2] / len).abs() < 0.95 {
                continue;
            }
            let n = [n[0] / len, n[1] / len, n[2] / len];
            let d = -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2]);
            let inliers = low
                .iter()
                .filter(|&&i| {
                    (n[0] * points[i][0] + n[1] * points[i][1] + n[2] * points[i][2] + d).abs()
                        < p.ground_threshold
                })
                .count();
            if best.is_none_or(|b| inliers > b.2) {
                best = Some((n, d, inliers));
            }
        }
    }
    let ground: Vec<bool> = match best {
        Some((n, d, _)) => points
            .iter()
            .map(|q| (n[0] * q[0] + n[1] * q[1] + n[2] * q[2] + d).abs() < p.ground_threshold)
            .collect(),
        None => vec![false; points.len()],
    };
    let rest: Vec<usize> = (0..points.len()).filter(|&i| !ground[i]).collect();
    let features: Vec<f32> = rest.iter().flat_map(|&i| points[i]).collect();
    let labels =
        dbscan(&features, 3, p.cluster_tolerance, 1).expect("finite points, valid parameters");
    let mut sizes = vec![0usize; labels.iter().map(|&l| l + 1).max().unwrap_or(0).max(0) as usize];
    for &l in &labels {
        sizes[l as usize] += 1;
    }
    // Renumber the clusters that are kept, 0.. in order.
    let mut renum = vec![-1i32; sizes.len()];
    let mut next = 0;
    for (c, &n) in sizes.iter().enumerate() {
        if n >= p.min_cluster {
            renum[c] = next;
            next += 1;
        }
    }
    let mut out = vec![-1; points.len()];
    for (k, &i) in rest.iter().enumerate() {
        out[i] = renum[labels[k] as usize];
    }
    (ground, out)
}

/// The oracle study on one sweep: ground-truth known points keep their ground-truth labels;
/// the other points the model segmented are clustered by DBSCAN on the chosen features (with
/// the session's ground removal, if it has one), and clusters of at least
/// `min_unknown_points` become unknown instances.
fn oracle(
    table: &osis::dataset::ClassTable,
    gt: &[u32],
    cloud: &osis::io::PointCloud,
    seg: &osis::Segmentation,
    inf: &osis::InferenceConfig,
    roi: &osis::config::Roi,
    features: OracleFeatures,
) -> Result<Vec<u32>> {
    let emb = seg
        .embeddings
        .as_ref()
        .expect("the session keeps embeddings");
    let f = emb.len() / gt.len().max(1);
    let beta = match features {
        OracleFeatures::Points => 1.0,
        OracleFeatures::Embedding => 0.0,
        OracleFeatures::Both(b) => b.unwrap_or(inf.beta),
    };
    let (sb, se) = (beta.sqrt(), (1.0 - beta).sqrt());
    // The model's ground removal as in a session: the floor under the region's points, and
    // the low ones only joining clusters.
    let grid = GroundGrid::of(roi);
    let mut floor = Floor::default();
    if inf.ground_removal.is_some() {
        let region: Vec<[f32; 3]> = cloud
            .xyz()
            .zip(&seg.class_ids)
            .filter(|(_, &c)| c != CLASS_IGNORED)
            .map(|(p, _)| p)
            .collect();
        floor.measure(&grid, &region);
    }
    let low = |p: &[f32; 3]| inf.ground_removal.is_some_and(|h| floor.near(&grid, p, h));
    let mut out = vec![0u32; gt.len()];
    let (mut rest, mut rest_low) = (Vec::new(), Vec::new());
    let (mut feats, mut feats_low) = (Vec::new(), Vec::new());
    for (i, (p, &g)) in cloud.xyz().zip(gt).enumerate() {
        let group = table.group(g & 0xFFFF);
        if matches!(group, Group::Thing | Group::Stuff) {
            out[i] = g;
        } else if group != Group::Void && seg.class_ids[i] != CLASS_IGNORED {
            let (rest, feats) = if low(&p) {
                (&mut rest_low, &mut feats_low)
            } else {
                (&mut rest, &mut feats)
            };
            rest.push(i);
            feats.extend(p.iter().map(|v| v * sb));
            feats.extend(emb[i * f..(i + 1) * f].iter().map(|v| v * se));
        }
    }
    rest.extend(rest_low);
    let mut labels = Dbscan::default()
        .run_with_borders(
            &feats,
            &feats_low,
            3 + f,
            inf.dbscan_eps,
            inf.dbscan_min_points,
        )?
        .to_vec();
    // And its noise attach.
    if let Some(radius) = inf.noise_attach {
        let xyz: Vec<[f32; 3]> = cloud.xyz().collect();
        NoiseAttach::default().run(&mut labels, |k| xyz[rest[k]], radius);
    }
    let mut sizes = std::collections::HashMap::new();
    for &l in &labels {
        *sizes.entry(l).or_insert(0usize) += 1;
    }
    for (k, &i) in rest.iter().enumerate() {
        let l = labels[k];
        if l >= 0 && sizes[&l] >= inf.min_unknown_points.max(1) {
            out[i] = pack_label(table.unknown_label_id, (l + 1) as u32)?;
        }
    }
    Ok(out)
}

/// Statistics of a prediction run.
#[derive(Debug, Default)]
pub struct PredictReport {
    pub sweeps: usize,
    pub seconds: f64,
}

/// Inference settings set over the model's own for a prediction run (methods that use the
/// model); `None` keeps the model's.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// One τ for every class (replaces the per-class ones).
    pub score_threshold: Option<f32>,
    /// One τ per thing class (over `score_threshold`, where both are given).
    pub class_score_thresholds: Option<Vec<f32>>,
    /// DBSCAN's radius over eq. (2).
    pub dbscan_eps: Option<f32>,
    /// DBSCAN's minimum neighbourhood of a core point.
    pub dbscan_min_points: Option<usize>,
    /// How many of the nearest thing anchors a point is scored against.
    pub k_nearest: Option<usize>,
    /// The rotated-box IoU above which NMS drops the lower-scored of two anchors.
    pub nms_iou_threshold: Option<f32>,
    /// The box gate's margin (Some(None): no gate).
    pub thing_box_margin: Option<Option<f32>>,
    /// The ground gate (Some(None): no gate).
    pub ground_gate: Option<Option<GroundGate>>,
    /// The ground removal's height (Some(None): none).
    pub ground_removal: Option<Option<f32>>,
    /// The noise attach's radius (Some(None): none).
    pub noise_attach: Option<Option<f32>>,
    /// The fragment absorption (Some(None): none).
    pub absorption: Option<Option<Absorption>>,
}

impl Overrides {
    /// `inf` with these settings over it.
    pub fn apply(&self, mut inf: InferenceConfig) -> InferenceConfig {
        if let Some(tau) = self.score_threshold {
            inf.set_score_threshold(tau);
        }
        if let Some(taus) = &self.class_score_thresholds {
            inf.class_score_thresholds = taus.clone();
        }
        if let Some(eps) = self.dbscan_eps {
            inf.dbscan_eps = eps;
        }
        if let Some(m) = self.dbscan_min_points {
            inf.dbscan_min_points = m;
        }
        if let Some(k) = self.k_nearest {
            inf.k_nearest = k;
        }
        if let Some(iou) = self.nms_iou_threshold {
            inf.nms_iou_threshold = iou;
        }
        if let Some(m) = self.thing_box_margin {
            inf.thing_box_margin = m;
        }
        if let Some(g) = &self.ground_gate {
            inf.ground_gate = g.clone();
        }
        if let Some(h) = self.ground_removal {
            inf.ground_removal = h;
        }
        if let Some(r) = self.noise_attach {
            inf.noise_attach = r;
        }
        if let Some(a) = self.absorption {
            inf.absorption = a;
        }
        inf
    }
}

/// Run `method` over every sequence of `ds` (sweeps in order, with their poses) and write
/// `out/sequences/NN/predictions/NNNNNN.label`, with `overrides` over the model's inference
/// settings (methods that use the model).
pub fn predict(
    ds: &Dataset,
    model: Option<Arc<Model>>,
    method: &Method,
    overrides: &Overrides,
    out: &Path,
) -> Result<PredictReport> {
    let start = std::time::Instant::now();
    let unknown_id = ds.classes.unknown_label_id;
    let stuff_id = ds
        .classes
        .labels
        .iter()
        .find(|l| l.group == Group::Stuff)
        .map(|l| l.id);
    let mut report = PredictReport::default();
    for seq in &ds.sequences {
        let dir = out.join("sequences").join(seq).join("predictions");
        std::fs::create_dir_all(&dir).map_err(|e| Error::Io {
            path: dir.clone(),
            source: e,
        })?;
        let poses = ds.poses(seq)?;
        let mut session = match (&model, method) {
            (Some(m), _) if method.needs_model() => {
                let mut s = Session::new(m.clone());
                let mut inf = overrides.apply(s.inference().clone());
                match method {
                    Method::Osis { beta: Some(b) } => inf.beta = *b,
                    Method::BottomUp => inf.beta = 1.0,
                    _ => {}
                }
                s.set_inference(inf)?;
                s.set_keep_embeddings(matches!(method, Method::Oracle(_)));
                Some(s)
            }
            (None, _) if method.needs_model() => {
                return Err(Error::InvalidArgument(format!(
                    "method {method:?} needs --weights"
                )));
            }
            _ => None,
        };
        for (i, pose) in poses.iter().enumerate() {
            let frame = ds.frame(seq, i)?;
            // Model methods: push the sweep (10 Hz timestamps) and segment it.
            let seg = match &mut session {
                Some(s) => {
                    s.push_sweep(
                        &frame.points.data,
                        frame.points.stride,
                        i as i64 * 100_000_000,
                        Some(pose),
                    )?;
                    Some(s.segment()?)
                }
                None => None,
            };
            let labels: Vec<u32> = match (&session, seg, method) {
                (Some(s), Some(seg), Method::Oracle(features)) => {
                    let gt = frame.labels.as_ref().ok_or_else(|| {
                        Error::InvalidArgument(format!("the oracle needs labels ({seq}/{i})"))
                    })?;
                    oracle(
                        &ds.classes,
                        gt,
                        &frame.points,
                        &seg,
                        s.inference(),
                        &s.model().config().roi,
                        *features,
                    )?
                }
                (Some(s), Some(seg), _) => {
                    let cfg = s.model().config();
                    seg.class_ids
                        .iter()
                        .zip(&seg.instance_ids)
                        .map(|(&c, &inst)| {
                            let sem = match c {
                                CLASS_UNKNOWN => unknown_id,
                                CLASS_IGNORED => 0,
                                k => cfg.classes[k as usize].label_id,
                            };
                            pack_label(sem, inst)
                        })
                        .collect::<Result<_>>()?
                }
                (None, _, Method::Euclid(p)) => {
                    let pts: Vec<[f32; 3]> = frame.points.xyz().collect();
                    let (ground, clusters) = euclid(&pts, p);
                    ground
                        .iter()
                        .zip(&clusters)
                        .map(|(&g, &c)| match (g, c) {
                            (true, _) => pack_label(stuff_id.unwrap_or(0), 0),
                            (false, c) if c >= 0 => pack_label(unknown_id, (c + 1) as u32),
                            _ => Ok(0),
                        })
                        .collect::<Result<_>>()?
                }
                _ => unreachable!("model methods have a session and a segmentation"),
            };
            write_labels(dir.join(format!("{i:06}.label")), &labels)?;
            report.sweeps += 1;
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Evaluate the predictions in `pred_root` against `ds`. With `range`, points outside
/// |x|, |y| < range (sensor frame) are treated as void, so that a model with a smaller region
/// is scored on the region it covers.
pub fn evaluate(
    ds: &Dataset,
    pred_root: &Path,
    min_points: u64,
    range: Option<f32>,
) -> Result<metrics::Summary> {
    let mut ev = metrics::Evaluator::new(ds.classes.clone(), min_points);
    for seq in &ds.sequences {
        for i in 0..ds.num_frames(seq)? {
            let frame = ds.frame(seq, i)?;
            let gt = frame.labels.ok_or_else(|| {
                Error::InvalidArgument(format!("sequence {seq} sweep {i} has no labels"))
            })?;
            let path = pred_root
                .join("sequences")
                .join(seq)
                .join("predictions")
                .join(format!("{i:06}.label"));
            let pred = osis::io::read_labels(&path, Some(gt.len()))?;
            let gt: Vec<u32> = match range {
                Some(r) => frame
                    .points
                    .xyz()
                    .zip(&gt)
                    .map(|(p, &g)| {
                        if p[0].abs() < r && p[1].abs() < r {
                            g
                        } else {
                            0
                        }
                    })
                    .collect(),
                None => gt,
            };
            ev.add_scan(&gt, &pred)?;
        }
    }
    Ok(ev.summary())
}

#[cfg(test)]
mod tests {
    use super::metrics::Evaluator;
    use super::*;
    use osis::dataset::{ClassTable, LabelInfo};

    fn table() -> ClassTable {
        let l = |id, name: &str, group| LabelInfo {
            id,
            name: name.into(),
            group,
        };
        ClassTable {
            unknown_label_id: 255,
            labels: vec![
                l(0, "unlabelled", Group::Void),
                l(1, "vehicle", Group::Thing),
                l(2, "pedestrian", Group::Thing),
                l(10, "road", Group::Stuff),
                l(50, "building", Group::Background),
                l(100, "cone", Group::Unknown),
            ],
        }
    }

    fn lab(sem: u32, inst: u32) -> u32 {
        sem | (inst << 16)
    }

    /// A scan: 10 road points, vehicle #1 of 6 points, vehicle #2 of 4, a cone (#3) of 5, 3
    /// building points, 2 void points.
    fn scene() -> Vec<u32> {
        let mut v = vec![lab(10, 0); 10];
        v.extend(vec![lab(1, 1); 6]);
        v.extend(vec![lab(1, 2); 4]);
        v.extend(vec![lab(100, 3); 5]);
        v.extend(vec![lab(50, 0); 3]);
        v.extend(vec![lab(0, 0); 2]);
        v
    }

    /// The perfect prediction: known classes as they are, the cone as "unknown" instance 9.
    fn perfect() -> Vec<u32> {
        scene()
            .into_iter()
            .map(|g| {
                if g & 0xFFFF == 100 {
                    lab(255, 9)
                } else if g & 0xFFFF == 50 {
                    lab(255, 0)
                } else {
                    g
                }
            })
            .collect()
    }

    /// The vehicle class's result for one scan of `scene()` predicted as `pred`.
    fn vehicle(pred: &[u32], min_points: u64) -> metrics::ClassResult {
        let mut e = Evaluator::new(table(), min_points);
        e.add_scan(&scene(), pred).unwrap();
        e.summary()
            .classes
            .into_iter()
            .find(|c| c.name == "vehicle")
            .unwrap()
    }

    #[test]
    fn overrides_replace_only_what_they_set() {
        let mut base = osis::ModelConfig::default_preset().inference;
        base.class_score_thresholds = vec![0.9, 0.8, 0.2];
        let kept = Overrides::default().apply(base.clone());
        assert_eq!(
            (
                kept.dbscan_eps,
                kept.dbscan_min_points,
                kept.k_nearest,
                kept.nms_iou_threshold,
                kept.thing_box_margin,
                kept.ground_removal,
                &kept.ground_gate,
                &kept.class_score_thresholds
            ),
            (
                base.dbscan_eps,
                base.dbscan_min_points,
                base.k_nearest,
                base.nms_iou_threshold,
                base.thing_box_margin,
                base.ground_removal,
                &base.ground_gate,
                &base.class_score_thresholds
            )
        );
        let o = Overrides {
            score_threshold: Some(0.7),
            dbscan_eps: Some(0.3),
            dbscan_min_points: Some(9),
            k_nearest: Some(2),
            nms_iou_threshold: Some(0.3),
            thing_box_margin: Some(Some(0.5)),
            ground_gate: Some(Some(GroundGate {
                classes: vec!["road".into()],
                max_height: 0.1,
                thing_clearance: Some(0.05),
                unknown_clearance: None,
            })),
            ground_removal: Some(Some(0.25)),
            noise_attach: Some(Some(0.2)),
            absorption: Some(Some(Absorption {
                min_ratio: 0.05,
                min_contact: 0.1,
                max_gap: 0.3,
            })),
            class_score_thresholds: None,
        };
        let inf = o.apply(base.clone());
        // One τ for all replaces the per-class ones; per-class ones given go over it.
        assert!(inf.class_score_thresholds.is_empty());
        let per_class = Overrides {
            class_score_thresholds: Some(vec![0.5, 0.6, 0.1]),
            ..o.clone()
        }
        .apply(base.clone());
        assert_eq!(per_class.thresholds(3), [0.5, 0.6, 0.1]);
        assert_eq!(inf.ground_gate.as_ref().map(|g| g.max_height), Some(0.1));
        assert_eq!(inf.ground_removal, Some(0.25));
        assert_eq!(inf.noise_attach, Some(0.2));
        assert_eq!(inf.absorption, o.absorption.unwrap());
        assert_eq!(
            (
                inf.score_threshold,
                inf.dbscan_eps,
                inf.dbscan_min_points,
                inf.k_nearest,
                inf.nms_iou_threshold,
                inf.thing_box_margin
            ),
            (0.7, 0.3, 9, 2, 0.3, Some(0.5))
        );
        // The gate can be switched off as well as on.
        let off = Overrides {
            thing_box_margin: Some(None),
            ..Overrides::default()
        };
        assert_eq!(off.apply(inf.clone()).thing_box_margin, None);
        let off = Overrides {
            ground_gate: Some(None),
            ..Overrides::default()
        };
        assert_eq!(off.apply(inf.clone()).ground_gate, None);
        let off = Overrides {
            ground_removal: Some(None),
            ..Overrides::default()
        };
        assert_eq!(off.apply(inf.clone()).ground_removal, None);
        let off = Overrides {
            noise_attach: Some(None),
            ..Overrides::default()
        };
        assert_eq!(off.apply(inf.clone()).noise_attach, None);
        let off = Overrides {
            absorption: Some(None),
            ..Overrides::default()
        };
        assert_eq!(off.apply(inf.clone()).absorption, None);
        // One τ for all replaces the per-class ones; the rest stays.
        assert!(inf.class_score_thresholds.is_empty());
        assert_eq!(inf.beta, base.beta);
        // A bad value is refused when the session takes the settings, by name.
        for (bad, name) in [
            (
                Overrides {
                    dbscan_eps: Some(-1.0),
                    ..Overrides::default()
                },
                "dbscan_eps",
            ),
            (
                Overrides {
                    k_nearest: Some(0),
                    ..Overrides::default()
                },
                "k_nearest",
            ),
            (
                Overrides {
                    nms_iou_threshold: Some(1.5),
                    ..Overrides::default()
                },
                "nms_iou_threshold",
            ),
            (
                Overrides {
                    thing_box_margin: Some(Some(f32::NAN)),
                    ..Overrides::default()
                },
                "thing_box_margin",
            ),
            (
                Overrides {
                    ground_gate: Some(Some(GroundGate {
                        classes: vec!["road".into()],
                        max_height: f32::INFINITY,
                        thing_clearance: None,
                        unknown_clearance: None,
                    })),
                    ..Overrides::default()
                },
                "ground_gate.max_height",
            ),
            (
                Overrides {
                    ground_removal: Some(Some(-0.1)),
                    ..Overrides::default()
                },
                "ground_removal",
            ),
            (
                Overrides {
                    noise_attach: Some(Some(0.0)),
                    ..Overrides::default()
                },
                "noise_attach",
            ),
        ] {
            let e = bad.apply(base.clone()).validate().unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
        }
    }

    #[test]
    fn a_perfect_prediction_scores_100() {
        let mut e = Evaluator::new(table(), 1);
        e.add_scan(&scene(), &perfect()).unwrap();
        let s = e.summary();
        assert_eq!(
            (s.thing_pq, s.stuff_pq, s.unknown_uq),
            (100.0, 100.0, 100.0)
        );
        assert_eq!(s.unknown_counts.tp, 1);
    }

    #[test]
    fn an_instance_split_in_two_just_below_and_above_half() {
        // Vehicle #1 (6 points) predicted as 3 + 3: IoU of either half is 3/6 = 0.5, not > 0.5.
        let mut pred = perfect();
        for p in pred.iter_mut().skip(10).take(3) {
            *p = lab(1, 7);
        }
        let v = vehicle(&pred, 1);
        // #2 matched; both halves FP; #1 FN.
        assert_eq!((v.counts.tp, v.counts.fp, v.counts.fn_), (1, 2, 1));
        // Split 4 + 2: the 4-point part has IoU 4/6 > 0.5 and matches.
        let mut pred = perfect();
        for p in pred.iter_mut().skip(10).take(2) {
            *p = lab(1, 7);
        }
        let v = vehicle(&pred, 1);
        assert_eq!((v.counts.tp, v.counts.fp, v.counts.fn_), (2, 1, 0));
        assert!((v.counts.iou_sum - (1.0 + 4.0 / 6.0)).abs() < 1e-12);
        let q = v.quality;
        let rq = 2.0 / (2.0 + 0.5);
        assert!(
            (q.rq - 100.0 * rq).abs() < 1e-9
                && (q.pq - 100.0 * rq * (1.0 + 4.0 / 6.0) / 2.0).abs() < 1e-9
        );
    }

    #[test]
    fn void_points_are_removed_from_both_sides() {
        // Predicting the void points as part of the cone must not change its IoU.
        let mut pred = perfect();
        let n = pred.len();
        pred[n - 2] = lab(255, 9);
        pred[n - 1] = lab(255, 9);
        let mut e = Evaluator::new(table(), 1);
        e.add_scan(&scene(), &pred).unwrap();
        assert_eq!(e.summary().unknown_uq, 100.0);
    }

    #[test]
    fn small_segments_count_only_when_matched() {
        // Miss vehicle #2 (4 points) entirely: FN with min_points 1, ignored with min_points 5;
        // a spurious 3-point vehicle is FP only below min_points 4.
        let mut pred = perfect();
        for p in pred.iter_mut().skip(16).take(4) {
            *p = lab(10, 0);
        }
        pred[0] = lab(1, 8);
        pred[1] = lab(1, 8);
        pred[2] = lab(1, 8);
        for (minp, want) in [(1, (1, 1, 1)), (5, (1, 0, 0))] {
            let v = vehicle(&pred, minp);
            assert_eq!(
                (v.counts.tp, v.counts.fp, v.counts.fn_),
                want,
                "min_points {minp}"
            );
        }
    }

    #[test]
    fn stuff_is_one_segment_and_unknown_is_recall_only() {
        // Road predicted as two instance ids: one segment of 6 (IoU 0.6) matches, the other is FP.
        let mut pred = perfect();
        for p in pred.iter_mut().take(4) {
            *p = lab(10, 5);
        }
        // Extra unknown predictions on the building are neither rewarded nor punished.
        let n = pred.len();
        for p in pred.iter_mut().skip(n - 5).take(3) {
            *p = lab(255, 4);
        }
        let mut e = Evaluator::new(table(), 1);
        e.add_scan(&scene(), &pred).unwrap();
        let s = e.summary();
        let road = s.classes.iter().find(|c| c.name == "road").unwrap();
        assert_eq!((road.counts.tp, road.counts.fp, road.counts.fn_), (1, 1, 0));
        assert!((road.counts.iou_sum - 0.6).abs() < 1e-12);
        assert_eq!((s.unknown_uq, s.unknown_counts.fp), (100.0, 0));
        assert!(e.add_scan(&scene(), &pred[1..]).is_err());
    }

    #[test]
    fn euclid_separates_ground_and_objects() {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push([i as f32 * 0.5 - 10.0, j as f32 * 0.5 - 10.0, -1.73]);
            }
        }
        let n_ground = pts.len();
        for k in 0..30 {
            pts.push([
                3.0 + 0.05 * (k % 5) as f32,
                2.0,
                -1.2 + 0.05 * (k / 5) as f32,
            ]);
            pts.push([
                -4.0,
                -3.0 + 0.05 * (k % 5) as f32,
                -1.2 + 0.05 * (k / 5) as f32,
            ]);
        }
        let (ground, clusters) = euclid(&pts, &EuclidParams::default());
        assert!(ground[..n_ground].iter().all(|&g| g));
        assert!(ground[n_ground..].iter().all(|&g| !g));
        let a = clusters[n_ground];
        let b = clusters[n_ground + 1];
        assert!(a >= 0 && b >= 0 && a != b);
        assert!(clusters[n_ground..].iter().step_by(2).all(|&c| c == a));
    }
}
