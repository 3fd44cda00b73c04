//! The model configuration: one type that holds every fact about the model's geometry, classes
//! and inference defaults. It travels inside the weights file, and every stage reads it from there.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// BEV feature maps are at 1/4 of the input resolution (the paper's fused FPN scale).
pub const FEATURE_STRIDE: usize = 4;
/// The backbone halves the resolution four times (1/2, 1/4, 1/8, 1/16), so the grid must divide by 16.
pub const GRID_MULTIPLE: usize = 16;
/// Regression outputs per thing class and BEV pixel: (α, dx, dy, log w, log l, sin 2θ, cos 2θ).
pub const DET_OUTPUTS: usize = 7;

/// Whether a class is a countable object (thing) or amorphous region (stuff).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClassKind {
    Thing,
    Stuff,
}

/// One known class: its name, the integer label id it has in label files, and its kind.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassInfo {
    pub name: String,
    pub label_id: u32,
    pub kind: ClassKind,
}

/// The region of interest around the sensor, in metres, in the newest sweep's sensor frame.
/// A point is inside when `min <= v < max` on every axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Roi {
    pub x: [f32; 2],
    pub y: [f32; 2],
    pub z: [f32; 2],
}

impl Roi {
    pub fn contains(&self, p: [f32; 3]) -> bool {
        p[0] >= self.x[0]
            && p[0] < self.x[1]
            && p[1] >= self.y[0]
            && p[1] < self.y[1]
            && p[2] >= self.z[0]
            && p[2] < self.z[1]
    }
}

/// Widths and depths of the residual FPN backbone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// Channels of the stride-2 stem convolution (1/2 scale).
    pub stem_width: usize,
    /// Channels of the three stages at 1/4, 1/8 and 1/16 scale.
    pub stage_widths: [usize; 3],
    /// Residual blocks per stage (the first block of each stage has stride 2).
    pub stage_blocks: [usize; 3],
    /// C: channels of the fused 1/4-scale feature map that feeds both heads.
    pub fpn_width: usize,
    /// Channels of the 3×3 convolutions of the detection and embedding heads.
    pub head_width: usize,
    /// Number of 3×3 convolutions in each head (the paper uses four).
    pub head_layers: usize,
}

/// Inference parameters: defaults stored with the model, overridable per session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InferenceConfig {
    /// τ: anchors with a score below this are dropped.
    pub score_threshold: f32,
    /// Per known-thing class (in class-list order), a τ that replaces `score_threshold` for
    /// that class's anchors; empty: `score_threshold` for every class. `osis tune` picks them
    /// on a validation split: a rare class's scores run lower than a common one's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub class_score_thresholds: Vec<f32>,
    /// At most this many anchors (highest scores first) enter NMS.
    pub max_anchors: usize,
    /// Class-agnostic NMS: an anchor whose rotated BEV box overlaps a kept one by more than this IoU is dropped.
    pub nms_iou_threshold: f32,
    /// k: each point is scored against the prototypes of its k nearest thing anchors (plus all stuff).
    pub k_nearest: usize,
    /// The box gate (not in the paper, whose boxes serve only as supervision): where set, a
    /// point competes only with those of its k nearest thing anchors whose BEV box, grown by
    /// this margin (m) on every side, holds it. None: all k, as in the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thing_box_margin: Option<f32>,
    /// The ground gate (not in the paper): where set, a point that the association puts on a
    /// ground class but that lies higher above its ground cell than the gate allows competes
    /// again without the ground classes. None: as in the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_gate: Option<GroundGate>,
    /// Ground removal (not in the paper): where set, the unknown points that lie less than this
    /// height (m) above the floor of their [`GROUND_CELL`] square (its second-lowest point,
    /// see [`crate::ground::floor_per_square`]) are ground, not an
    /// object: DBSCAN does not cluster them, and each then joins a cluster only as a border
    /// point would (see [`crate::cluster::Dbscan::run_with_borders`]), or stays an unknown
    /// point without an instance. None: every unknown point is clustered, as in the paper
    /// (whose data has every kind of ground as a known stuff class).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_removal: Option<f32>,
    /// The noise attach (not in the paper): where set, an unknown point that DBSCAN leaves as
    /// noise joins the cluster of its nearest clustered point in 3D, where that lies within
    /// this radius (m); see [`crate::attach`]. None: noise stays noise, as in the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_attach: Option<f32>,
    /// Fragment absorption (not in the paper): where set, a known-thing instance that touches
    /// a larger unknown instance joins it (see [`Absorption`]). None: as in the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub absorption: Option<Absorption>,
    /// β of eq. (2): weight of the 3D distance against the embedding distance in DBSCAN.
    pub beta: f32,
    /// DBSCAN radius in the combined space of eq. (2).
    pub dbscan_eps: f32,
    /// DBSCAN: a point is core when at least this many points (itself included) lie within eps.
    pub dbscan_min_points: usize,
    /// Unknown clusters with fewer points than this are not reported as instances.
    pub min_unknown_points: usize,
}

/// Which stuff classes lie on the ground, and how far above it they may reach.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundGate {
    /// Names of the stuff classes that lie on the ground (road; sidewalk, parking or terrain
    /// where a model has them, never building or vegetation).
    pub classes: Vec<String>,
    /// How high (m) above the floor of the points that the association put on a ground class
    /// in its ground cell (a [`GROUND_CELL`] square of the BEV plane; the floor is their
    /// second-lowest, see [`crate::ground::floor_per_square`]) a point may go to one.
    pub max_height: f32,
    /// Where set, how high (m) above that floor a point must lie to go to a thing: one
    /// put on a thing closer to the ground competes again without the things. In a cell
    /// without a floor (fewer than two ground points: a car can hide most of its cell's road),
    /// the lowest floor of the 8 cells around it counts. None: things reach down to the
    /// ground.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thing_clearance: Option<f32>,
    /// Where set, the same for U: a point put on U that lies less than this (m) above the floor
    /// competes again without U and the things, and goes to a stuff class. None: U reaches
    /// down to the ground.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unknown_clearance: Option<f32>,
}

/// When a known-thing instance is taken for a fragment of an unknown object: the wheel of a
/// tractor detected as a motorbike, the front of a deer detected as a pedestrian. Such a
/// detection claims part of the object, and U gets the rest: neither piece then matches the
/// object. A thing instance joins an unknown instance (the largest such one) that has at
/// least `min_ratio` times its points, where at least `min_contact` of its points lie within
/// `max_gap` of that instance: its points become unknown points of the object. The contact
/// tells a cut through one object (a whole cross-section touches) from a car parked beside a
/// cone (a few points touch).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Absorption {
    /// How many times the thing instance's points the unknown instance must have (≥ 0).
    pub min_ratio: f32,
    /// The share of the thing instance's points (in [0, 1]) that must lie within `max_gap`
    /// of the unknown instance.
    pub min_contact: f32,
    /// How close (m, 3D) a point must come to count as touching (> 0).
    pub max_gap: f32,
}

/// Why parts of an [`Absorption`] given over a model's make none (see [`Absorption::over`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AbsorptionParts {
    /// A gap or contact given with the absorption turned off.
    PartsWhileOff,
    /// A gap or contact given, but neither a ratio nor the model's absorption to go with it.
    NoRatio,
    /// A ratio given on a model without an absorption, but no gap.
    NoGap,
}

impl Absorption {
    /// What `ratio` (Some(None): none), `gap` and `contact`, each given or not, make over
    /// `own`, the model's: a part given replaces the model's; without one of the model's, a
    /// ratio needs a gap and the contact is 0 unless given. Nothing given: `own`. The values
    /// themselves are checked by [`InferenceConfig::validate`].
    pub fn over(
        own: Option<Self>,
        ratio: Option<Option<f32>>,
        gap: Option<f32>,
        contact: Option<f32>,
    ) -> std::result::Result<Option<Self>, AbsorptionParts> {
        match ratio {
            Some(None) if gap.is_some() || contact.is_some() => Err(AbsorptionParts::PartsWhileOff),
            Some(None) => Ok(None),
            None if gap.is_none() && contact.is_none() => Ok(own),
            _ => Ok(Some(Self {
                min_ratio: ratio
                    .flatten()
                    .or(own.map(|a| a.min_ratio))
                    .ok_or(AbsorptionParts::NoRatio)?,
                min_contact: contact.or(own.map(|a| a.min_contact)).unwrap_or(0.0),
                max_gap: gap
                    .or(own.map(|a| a.max_gap))
                    .ok_or(AbsorptionParts::NoGap)?,
            })),
        }
    }
}

/// The widest x or y span (m) of a region: its [`GROUND_CELL`] squares then number at most
/// 2.5·10^7, which the ground gate's marks hold (29 bits).
pub const MAX_ROI_SPAN: f32 = 10_000.0;

/// Edge (m) of the BEV squares over which the ground gate and the ground removal take the
/// ground's height: the one of 1, 2 and 4 m that scored best for the gate on `val`
/// (`docs/results.md`).
pub const GROUND_CELL: f32 = 2.0;

impl InferenceConfig {
    /// τ of each of `things` thing classes.
    pub fn thresholds(&self, things: usize) -> Vec<f32> {
        (0..things)
            .map(|c| {
                self.class_score_thresholds
                    .get(c)
                    .copied()
                    .unwrap_or(self.score_threshold)
            })
            .collect()
    }

    /// One τ for every class (a caller's override replaces the per-class ones too).
    pub fn set_score_threshold(&mut self, tau: f32) {
        self.score_threshold = tau;
        self.class_score_thresholds.clear();
    }

    /// [`Self::validate`], per-class thresholds (if any) for exactly the thing classes of
    /// `classes`, and a ground gate (if any) over stuff classes among them.
    pub fn validate_for(&self, classes: &[ClassInfo]) -> Result<()> {
        self.validate()?;
        if let Some(gate) = &self.ground_gate {
            for name in &gate.classes {
                if !classes
                    .iter()
                    .any(|c| c.kind == ClassKind::Stuff && &c.name == name)
                {
                    return Err(Error::InvalidArgument(format!(
                        "ground_gate names `{name}`, which is not a stuff class of the model"
                    )));
                }
            }
        }
        let things = classes
            .iter()
            .filter(|c| c.kind == ClassKind::Thing)
            .count();
        let n = self.class_score_thresholds.len();
        if n != 0 && n != things {
            return Err(Error::InvalidArgument(format!(
                "class_score_thresholds has {n} values; the model has {things} thing classes"
            )));
        }
        Ok(())
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(m));
        if !(0.0..=1.0).contains(&self.score_threshold) {
            return bad(format!(
                "score_threshold must be in [0, 1], got {}",
                self.score_threshold
            ));
        }
        if let Some((c, t)) = self
            .class_score_thresholds
            .iter()
            .enumerate()
            .find(|(_, t)| !(0.0..=1.0).contains(*t))
        {
            return bad(format!(
                "class_score_thresholds[{c}] must be in [0, 1], got {t}"
            ));
        }
        if self.max_anchors == 0 {
            return bad("max_anchors must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.nms_iou_threshold) {
            return bad(format!(
                "nms_iou_threshold must be in [0, 1], got {}",
                self.nms_iou_threshold
            ));
        }
        if self.k_nearest == 0 {
            return bad("k_nearest must be at least 1".into());
        }
        if let Some(m) = self
            .thing_box_margin
            .filter(|m| !(m.is_finite() && *m >= 0.0))
        {
            return bad(format!("thing_box_margin must be finite and ≥ 0, got {m}"));
        }
        if let Some(h) = self
            .ground_removal
            .filter(|h| !(h.is_finite() && *h >= 0.0))
        {
            return bad(format!("ground_removal must be finite and ≥ 0, got {h}"));
        }
        if let Some(r) = self.noise_attach.filter(|r| !(r.is_finite() && *r > 0.0)) {
            return bad(format!("noise_attach must be finite and > 0, got {r}"));
        }
        if let Some(a) = &self.absorption {
            if !(a.min_ratio.is_finite() && a.min_ratio >= 0.0) {
                return bad(format!(
                    "absorption.min_ratio must be finite and ≥ 0, got {}",
                    a.min_ratio
                ));
            }
            if !(0.0..=1.0).contains(&a.min_contact) {
                return bad(format!(
                    "absorption.min_contact must be in [0, 1], got {}",
                    a.min_contact
                ));
            }
            if !(a.max_gap.is_finite() && a.max_gap > 0.0) {
                return bad(format!(
                    "absorption.max_gap must be finite and > 0, got {}",
                    a.max_gap
                ));
            }
        }
        if let Some(g) = &self.ground_gate {
            if !(g.max_height.is_finite() && g.max_height >= 0.0) {
                return bad(format!(
                    "ground_gate.max_height must be finite and ≥ 0, got {}",
                    g.max_height
                ));
            }
            if g.classes.is_empty() {
                return bad("ground_gate needs at least one class".into());
            }
            if let Some(c) = g.thing_clearance.filter(|c| !(c.is_finite() && *c >= 0.0)) {
                return bad(format!(
                    "ground_gate.thing_clearance must be finite and ≥ 0, got {c}"
                ));
            }
            if let Some(c) = g
                .unknown_clearance
                .filter(|c| !(c.is_finite() && *c >= 0.0))
            {
                return bad(format!(
                    "ground_gate.unknown_clearance must be finite and ≥ 0, got {c}"
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.beta) {
            return bad(format!("beta must be in [0, 1], got {}", self.beta));
        }
        if !(self.dbscan_eps.is_finite() && self.dbscan_eps > 0.0) {
            return bad(format!(
                "dbscan_eps must be finite and > 0, got {}",
                self.dbscan_eps
            ));
        }
        if self.dbscan_min_points == 0 {
            return bad("dbscan_min_points must be at least 1".into());
        }
        Ok(())
    }
}

/// Everything that defines an OSIS model. Stored as JSON in the weights file's metadata.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name this config came from (informational).
    pub name: String,
    pub roi: Roi,
    /// Edge of a BEV cell in metres (x and y).
    pub voxel_size: f32,
    /// Z: number of height bins over `roi.z`; they become input channels.
    pub z_bins: usize,
    /// T: number of sweeps stacked along the channels (the newest plus T−1 past ones).
    pub sweeps: usize,
    pub backbone: BackboneConfig,
    /// F: dimension of the embedding space.
    pub embedding_dim: usize,
    /// Known classes, in class-index order: things and stuff, each with its label id.
    pub classes: Vec<ClassInfo>,
    /// The label id that predictions use for "unknown" in label files.
    pub unknown_label_id: u32,
    pub inference: InferenceConfig,
}

impl ModelConfig {
    /// The configurations the SDK knows by name.
    pub const PRESETS: [&'static str; 3] = ["default", "paper", "tiny"];

    /// Look a preset up by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "default" => Ok(Self::default_preset()),
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => Err(Error::InvalidArgument(format!(
                "unknown preset `{other}`; known presets: {}",
                Self::PRESETS.join(", ")
            ))),
        }
    }

    fn paper_classes() -> Vec<ClassInfo> {
        let c = |name: &str, label_id, kind| ClassInfo {
            name: name.into(),
            label_id,
            kind,
        };
        vec![
            c("vehicle", 1, ClassKind::Thing),
            c("pedestrian", 2, ClassKind::Thing),
            c("motorbike", 3, ClassKind::Thing),
            c("road", 10, ClassKind::Stuff),
        ]
    }

    /// The paper's geometry: 160 × 160 × 5 m at 0.15625 m, 5 sweeps → 160 × 1024 × 1024 input.
    pub fn paper() -> Self {
        ModelConfig {
            name: "paper".into(),
            roi: Roi {
                x: [-80.0, 80.0],
                y: [-80.0, 80.0],
                z: [-3.0, 2.0],
            },
            voxel_size: 0.15625,
            z_bins: 32,
            sweeps: 5,
            backbone: BackboneConfig {
                stem_width: 32,
                stage_widths: [64, 128, 256],
                stage_blocks: [2, 3, 3],
                fpn_width: 128,
                head_width: 128,
                head_layers: 4,
            },
            embedding_dim: 16,
            classes: Self::paper_classes(),
            unknown_label_id: 255,
            inference: InferenceConfig {
                class_score_thresholds: Vec::new(),
                score_threshold: 0.5,
                max_anchors: 1000,
                nms_iou_threshold: 0.1,
                k_nearest: 4,
                thing_box_margin: None,
                ground_gate: None,
                ground_removal: None,
                noise_attach: None,
                absorption: None,
                beta: 0.5,
                dbscan_eps: 0.5,
                dbscan_min_points: 5,
                min_unknown_points: 10,
            },
        }
    }

    /// What we ship and train on a 2-core CPU: 80 × 80 m at 0.25 m (320 × 320), 8 height bins,
    /// 3 sweeps (24 input channels), a narrow backbone. A 0.25 m cell keeps a pedestrian
    /// (0.5–0.7 m across) two to three cells wide at the input, and its centre within one
    /// 1 m feature pixel; the network is about 2.3 GFLOP, so the whole pipeline can approach
    /// 10 Hz on a CPU.
    pub fn default_preset() -> Self {
        ModelConfig {
            name: "default".into(),
            roi: Roi {
                x: [-40.0, 40.0],
                y: [-40.0, 40.0],
                z: [-2.5, 1.5],
            },
            voxel_size: 0.25,
            z_bins: 8,
            sweeps: 3,
            backbone: BackboneConfig {
                stem_width: 24,
                stage_widths: [32, 64, 96],
                stage_blocks: [1, 2, 2],
                fpn_width: 48,
                head_width: 32,
                head_layers: 4,
            },
            embedding_dim: 8,
            classes: Self::paper_classes(),
            unknown_label_id: 255,
            inference: InferenceConfig {
                class_score_thresholds: Vec::new(),
                score_threshold: 0.5,
                max_anchors: 500,
                nms_iou_threshold: 0.1,
                k_nearest: 4,
                thing_box_margin: None,
                ground_gate: None,
                ground_removal: None,
                noise_attach: None,
                absorption: None,
                beta: 0.5,
                dbscan_eps: 0.5,
                dbscan_min_points: 5,
                min_unknown_points: 10,
            },
        }
    }

    /// A very small model (32 × 32 m at 0.5 m) for fast tests of the whole pipeline.
    pub fn tiny() -> Self {
        ModelConfig {
            name: "tiny".into(),
            roi: Roi {
                x: [-16.0, 16.0],
                y: [-16.0, 16.0],
                z: [-2.5, 1.5],
            },
            voxel_size: 0.5,
            z_bins: 4,
            sweeps: 2,
            backbone: BackboneConfig {
                stem_width: 8,
                stage_widths: [8, 12, 16],
                stage_blocks: [1, 1, 1],
                fpn_width: 8,
                head_width: 8,
                head_layers: 4,
            },
            embedding_dim: 4,
            classes: Self::paper_classes(),
            unknown_label_id: 255,
            inference: InferenceConfig {
                class_score_thresholds: Vec::new(),
                score_threshold: 0.5,
                max_anchors: 200,
                nms_iou_threshold: 0.1,
                k_nearest: 4,
                thing_box_margin: None,
                ground_gate: None,
                ground_removal: None,
                noise_attach: None,
                absorption: None,
                beta: 0.5,
                dbscan_eps: 0.8,
                dbscan_min_points: 3,
                min_unknown_points: 3,
            },
        }
    }

    /// Parse a config from its JSON form and check it.
    pub fn from_json(json: &str) -> Result<Self> {
        let cfg: ModelConfig = serde_json::from_str(json)
            .map_err(|e| Error::BadConfig(format!("config JSON does not parse: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a ModelConfig always serialises")
    }

    /// Check every invariant the pipeline relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::BadConfig(m));
        if !(self.voxel_size.is_finite() && self.voxel_size > 0.0) {
            return bad(format!("voxel_size must be > 0, got {}", self.voxel_size));
        }
        for (axis, r) in [("x", self.roi.x), ("y", self.roi.y), ("z", self.roi.z)] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
                return bad(format!(
                    "roi.{axis} must be a finite range min < max, got {r:?}"
                ));
            }
        }
        for (axis, r) in [("x", self.roi.x), ("y", self.roi.y)] {
            if r[1] - r[0] > MAX_ROI_SPAN {
                return bad(format!(
                    "roi.{axis} spans {} m, more than {MAX_ROI_SPAN} m",
                    r[1] - r[0]
                ));
            }
            let cells = (r[1] - r[0]) / self.voxel_size;
            let n = cells.round();
            if (cells - n).abs() > 1e-3 || n < GRID_MULTIPLE as f32 {
                return bad(format!(
                    "roi.{axis} span {} m is not a whole number (>= {GRID_MULTIPLE}) of {} m cells",
                    r[1] - r[0],
                    self.voxel_size
                ));
            }
            if n as usize % GRID_MULTIPLE != 0 {
                return bad(format!(
                    "roi.{axis} has {n} cells; the backbone needs a multiple of {GRID_MULTIPLE}"
                ));
            }
        }
        if self.z_bins == 0 || self.sweeps == 0 || self.embedding_dim == 0 {
            return bad("z_bins, sweeps and embedding_dim must all be at least 1".into());
        }
        if 3 + self.embedding_dim > crate::cluster::MAX_DIM {
            return bad(format!(
                "embedding_dim {} is too large: DBSCAN clusters 3 + F ≤ {} dimensions",
                self.embedding_dim,
                crate::cluster::MAX_DIM
            ));
        }
        let b = &self.backbone;
        if b.stem_width == 0
            || b.stage_widths.contains(&0)
            || b.stage_blocks.contains(&0)
            || b.fpn_width == 0
            || b.head_width == 0
            || b.head_layers == 0
        {
            return bad("backbone widths, block counts and head layers must be at least 1".into());
        }
        if self.num_things() == 0 {
            return bad("the class list needs at least one thing class".into());
        }
        if self.num_stuff() == 0 {
            return bad("the class list needs at least one stuff class".into());
        }
        let things_first = self
            .classes
            .iter()
            .skip_while(|c| c.kind == ClassKind::Thing)
            .all(|c| c.kind == ClassKind::Stuff);
        if !things_first {
            return bad("thing classes must come before stuff classes in the class list".into());
        }
        let mut ids: Vec<u32> = self.classes.iter().map(|c| c.label_id).collect();
        ids.push(self.unknown_label_id);
        ids.sort_unstable();
        if ids.windows(2).any(|w| w[0] == w[1]) {
            return bad("class label ids (and the unknown label id) must be distinct".into());
        }
        if ids.iter().any(|&id| id > 0xFFFF) {
            return bad("label ids must fit in 16 bits (SemanticKITTI label files)".into());
        }
        self.inference
            .validate_for(&self.classes)
            .map_err(|e| Error::BadConfig(format!("inference defaults: {e}")))
    }

    pub fn num_things(&self) -> usize {
        self.classes
            .iter()
            .filter(|c| c.kind == ClassKind::Thing)
            .count()
    }

    pub fn num_stuff(&self) -> usize {
        self.classes.len() - self.num_things()
    }

    /// Input grid width (cells along x).
    pub fn grid_w(&self) -> usize {
        ((self.roi.x[1] - self.roi.x[0]) / self.voxel_size).round() as usize
    }

    /// Input grid height (cells along y).
    pub fn grid_h(&self) -> usize {
        ((self.roi.y[1] - self.roi.y[0]) / self.voxel_size).round() as usize
    }

    /// Height of one z bin in metres.
    pub fn z_step(&self) -> f32 {
        (self.roi.z[1] - self.roi.z[0]) / self.z_bins as f32
    }

    /// Channels of the network input: T sweeps × Z bins.
    pub fn input_channels(&self) -> usize {
        self.sweeps * self.z_bins
    }

    /// Edge of a feature-map pixel in metres.
    pub fn feature_cell(&self) -> f32 {
        self.voxel_size * FEATURE_STRIDE as f32
    }

    /// Feature-map size (height, width) at 1/4 scale.
    pub fn feature_hw(&self) -> (usize, usize) {
        (
            self.grid_h() / FEATURE_STRIDE,
            self.grid_w() / FEATURE_STRIDE,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_paper_matches_the_paper() {
        for name in ModelConfig::PRESETS {
            ModelConfig::preset(name).unwrap().validate().unwrap();
        }
        let p = ModelConfig::paper();
        assert_eq!(
            (p.input_channels(), p.grid_h(), p.grid_w()),
            (160, 1024, 1024)
        );
        assert!((p.z_step() - 0.15625).abs() < 1e-6);
        let names: Vec<_> = p.classes.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["vehicle", "pedestrian", "motorbike", "road"]);
    }

    #[test]
    fn json_round_trip() {
        let c = ModelConfig::default_preset();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn bad_configs_are_named() {
        let mut c = ModelConfig::default_preset();
        c.roi.x = [-40.0, 41.0];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("roi.x"), "{e}");
        c.roi.x = [-40.0, 40.0];
        c.roi.y = [-6000.0, 6000.0];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("roi.y spans 12000 m"), "{e}");
        let mut c = ModelConfig::default_preset();
        c.classes.retain(|c| c.kind == ClassKind::Stuff);
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("thing class"));
        assert!(ModelConfig::preset("nope")
            .unwrap_err()
            .to_string()
            .contains("known presets"));
    }

    #[test]
    fn a_ground_gate_names_stuff_classes_and_a_height() {
        let mut c = ModelConfig::default_preset();
        let gate = |classes: &[&str], max_height| GroundGate {
            classes: classes.iter().map(|c| c.to_string()).collect(),
            max_height,
            thing_clearance: None,
            unknown_clearance: None,
        };
        // Files written before the field existed have none.
        assert!(!c.to_json().contains("ground_gate"));
        c.inference.ground_gate = Some(gate(&["road"], 0.1));
        c.validate().unwrap();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        // A gate written before the clearance existed has none.
        assert!(!c.to_json().contains("thing_clearance"));
        let with_clearance = GroundGate {
            thing_clearance: Some(0.05),
            ..gate(&["road"], 0.1)
        };
        c.inference.ground_gate = Some(with_clearance.clone());
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        for (bad, want) in [
            (gate(&["vehicle"], 0.1), "`vehicle`"),
            (gate(&["lawn"], 0.1), "`lawn`"),
            (gate(&[], 0.1), "at least one class"),
            (gate(&["road"], -0.1), "max_height"),
            (gate(&["road"], f32::NAN), "max_height"),
            (
                GroundGate {
                    thing_clearance: Some(-0.01),
                    ..with_clearance.clone()
                },
                "thing_clearance",
            ),
            (
                GroundGate {
                    thing_clearance: Some(f32::INFINITY),
                    ..with_clearance.clone()
                },
                "thing_clearance",
            ),
            (
                GroundGate {
                    unknown_clearance: Some(f32::NAN),
                    ..with_clearance
                },
                "unknown_clearance",
            ),
        ] {
            c.inference.ground_gate = Some(bad);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
    }

    #[test]
    fn a_ground_removal_is_a_height() {
        let mut c = ModelConfig::default_preset();
        // Files written before the field existed have none.
        assert!(!c.to_json().contains("ground_removal"));
        c.inference.ground_removal = Some(0.25);
        c.validate().unwrap();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        for bad in [-0.1, f32::NAN, f32::INFINITY] {
            c.inference.ground_removal = Some(bad);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("ground_removal"), "{e}");
        }
    }

    #[test]
    fn a_noise_attach_is_a_radius() {
        let mut c = ModelConfig::default_preset();
        // Files written before the field existed have none.
        assert!(!c.to_json().contains("noise_attach"));
        c.inference.noise_attach = Some(0.2);
        c.validate().unwrap();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        for bad in [0.0, -0.1, f32::NAN, f32::INFINITY] {
            c.inference.noise_attach = Some(bad);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("noise_attach"), "{e}");
        }
    }

    #[test]
    fn an_absorption_is_a_ratio_a_contact_and_a_gap() {
        let mut c = ModelConfig::default_preset();
        // Files written before the field existed have none.
        assert!(!c.to_json().contains("absorption"));
        let good = Absorption {
            min_ratio: 0.2,
            min_contact: 0.1,
            max_gap: 0.3,
        };
        c.inference.absorption = Some(good);
        c.validate().unwrap();
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        c.inference.absorption = Some(Absorption {
            min_ratio: 0.0,
            ..good
        });
        c.validate().unwrap();
        for (bad, want) in [
            (-0.1, "min_ratio"),
            (f32::NAN, "min_ratio"),
            (f32::INFINITY, "min_ratio"),
        ] {
            c.inference.absorption = Some(Absorption {
                min_ratio: bad,
                ..good
            });
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
        for bad in [-0.1, 1.1, f32::NAN] {
            c.inference.absorption = Some(Absorption {
                min_contact: bad,
                ..good
            });
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("min_contact"), "{e}");
        }
        for bad in [0.0, -0.3, f32::NAN, f32::INFINITY] {
            c.inference.absorption = Some(Absorption {
                max_gap: bad,
                ..good
            });
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("max_gap"), "{e}");
        }
    }

    #[test]
    fn absorption_parts_go_over_the_models() {
        let own = Absorption {
            min_ratio: 0.3,
            min_contact: 0.1,
            max_gap: 0.3,
        };
        let over = Absorption::over;
        assert_eq!(over(Some(own), None, None, None), Ok(Some(own)));
        assert_eq!(over(None, None, None, None), Ok(None));
        assert_eq!(over(Some(own), Some(None), None, None), Ok(None));
        let ratio = Absorption {
            min_ratio: 0.05,
            ..own
        };
        assert_eq!(
            over(Some(own), Some(Some(0.05)), None, None),
            Ok(Some(ratio))
        );
        let gap = Absorption {
            max_gap: 0.2,
            ..own
        };
        assert_eq!(over(Some(own), None, Some(0.2), None), Ok(Some(gap)));
        // Without the model's: a ratio needs a gap, and the contact is 0 unless given.
        let fresh = Absorption {
            min_ratio: 0.05,
            min_contact: 0.0,
            max_gap: 0.2,
        };
        assert_eq!(
            over(None, Some(Some(0.05)), Some(0.2), None),
            Ok(Some(fresh))
        );
        let e = Err(AbsorptionParts::NoGap);
        assert_eq!(over(None, Some(Some(0.05)), None, Some(0.1)), e);
        let e = Err(AbsorptionParts::NoRatio);
        assert_eq!(over(None, None, Some(0.2), None), e);
        assert_eq!(over(None, None, None, Some(0.1)), e);
        let e = Err(AbsorptionParts::PartsWhileOff);
        assert_eq!(over(Some(own), Some(None), Some(0.2), None), e);
        assert_eq!(over(None, Some(None), None, Some(0.1)), e);
    }

    #[test]
    fn per_class_thresholds_replace_tau_and_are_checked() {
        let mut c = ModelConfig::default_preset();
        let things = c.num_things();
        assert_eq!(c.inference.thresholds(things), vec![0.5; things]);
        // Files written before the field existed have none: τ for every class.
        let old = c.to_json();
        assert!(!old.contains("class_score_thresholds"));
        c.inference.class_score_thresholds = vec![0.9, 0.8, 0.3];
        assert_eq!(c.inference.thresholds(3), vec![0.9, 0.8, 0.3]);
        assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
        c.inference.class_score_thresholds = vec![0.9, 0.8];
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("2 values") && e.contains("3 thing classes"),
            "{e}"
        );
        c.inference.class_score_thresholds = vec![0.9, 1.5, 0.3];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("class_score_thresholds[1]"), "{e}");
        // One τ set by a caller replaces the per-class ones.
        c.inference.set_score_threshold(0.7);
        assert_eq!(c.inference.thresholds(3), vec![0.7; 3]);
    }
}
