//! One training sample: the BEV input of a sweep with its history (built by the same code as
//! inference), augmented, with detection targets on the feature grid and per-point association
//! targets. Only known-class labels are used: every point that is not a known thing or stuff is
//! an "unknown" target, and unknown objects' instance ids are never read.

use std::collections::HashMap;

use osis::bev;
use osis::config::{ClassKind, ModelConfig};
use osis::dataset::{Dataset, Group};
use osis::rng::SplitMix64;
use osis::sweep::Pose;
use osis::{Error, Result};

/// What a point should associate with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointTarget {
    /// The prototype of this object (index into `Sample::objects`).
    Thing(usize),
    /// The prototype of this stuff class (index among the stuff classes).
    Stuff(usize),
    /// The learned score U.
    Unknown,
}

/// A known-thing object in the (augmented) newest sensor frame.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    /// Thing class index.
    pub class: usize,
    pub center: [f32; 2],
    pub length: f32,
    pub width: f32,
    pub yaw: f32,
}

/// A positive detection pixel: class, feature pixel, regression targets.
#[derive(Clone, Copy, Debug)]
pub struct Positive {
    pub class: usize,
    pub pixel: usize,
    /// dx, dy (m), log w, log l, sin 2θ, cos 2θ.
    pub target: [f32; 6],
    /// Heading of the object (for the IoU loss frame).
    pub yaw: f32,
}

pub struct Sample {
    pub input: Vec<f32>,
    pub points: Vec<[f32; 3]>,
    pub targets: Vec<PointTarget>,
    /// Per point: a U target beside stuff or a known thing (within one feature pixel of a stuff
    /// point, or HARD_MARGIN of a known box), where the closed-set decision goes wrong most: on a
    /// val split, 19 % of the unknown objects' points went to road and 13 % to known things.
    pub hard: Vec<bool>,
    pub objects: Vec<Object>,
    pub positives: Vec<Positive>,
    /// Per thing class and feature pixel: true where the pixel is a negative (not positive and
    /// not in the ignore band around an object).
    pub negatives: Vec<Vec<bool>>,
}

/// Augmentation drawn per sample.
#[derive(Clone, Copy, Debug)]
pub struct Augment {
    pub yaw: f32,
    pub flip: bool,
    pub scale: f32,
    pub dropout: f32,
}

/// Largest augmentation rotation about z (rad). A full turn makes the small default network
/// learn every heading from few streets: on one sweep its detection loss stayed at chance with
/// ±π and fell with a fixed turn; ±π/4 (as PointPillars) keeps headings varied but learnable.
const MAX_YAW: f64 = std::f64::consts::FRAC_PI_4;

impl Augment {
    pub fn none() -> Self {
        Self {
            yaw: 0.0,
            flip: false,
            scale: 1.0,
            dropout: 0.0,
        }
    }

    pub fn random(rng: &mut SplitMix64) -> Self {
        Self {
            yaw: rng.range(-MAX_YAW, MAX_YAW) as f32,
            flip: rng.chance(0.5),
            scale: rng.range(0.95, 1.05) as f32,
            dropout: rng.range(0.0, 0.1) as f32,
        }
    }

    fn point(&self, p: [f32; 3]) -> [f32; 3] {
        let y = if self.flip { -p[1] } else { p[1] };
        let (s, c) = self.yaw.sin_cos();
        [
            self.scale * (c * p[0] - s * y),
            self.scale * (s * p[0] + c * y),
            self.scale * p[2],
        ]
    }

    fn heading(&self, yaw: f32) -> f32 {
        (if self.flip { -yaw } else { yaw }) + self.yaw
    }
}

/// Radius (m) within which a feature pixel centre is a positive for an object; beyond it, a
/// band (and the object's box) where pixels are neither positive nor negative.
pub fn positive_radius(o: &Object) -> f32 {
    (0.5 * o.length.min(o.width)).max(0.8)
}
const IGNORE_BAND: f32 = 1.0;
/// Points (newest sweep) an object needs to be a detection positive. Fewer (far, occluded):
/// its pixels are ignored, neither positive nor negative — no feature can tell it is there.
const MIN_POSITIVE_POINTS: usize = 10;
/// Margin around an object's box within which no pixel is a negative.
const BOX_MARGIN: f32 = 0.5;

/// Build sample `i` of sequence `seq` (with the T − 1 sweeps before it as history).
/// Margin around a known box within which a U-target point counts as hard (m).
const HARD_MARGIN: f32 = 1.0;

/// [`Sample::hard`]: only known labels decide (stuff points and known boxes).
fn hard_unknowns(
    cfg: &ModelConfig,
    points: &[[f32; 3]],
    targets: &[PointTarget],
    objects: &[Object],
) -> Vec<bool> {
    let (h, w) = cfg.feature_hw();
    let cell = cfg.feature_cell();
    let pixel = |x: f32, y: f32| -> Option<(usize, usize)> {
        let c = ((x - cfg.roi.x[0]) / cell).floor();
        let r = ((y - cfg.roi.y[0]) / cell).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h)
            .then_some((r as usize, c as usize))
    };
    let mut near = vec![false; h * w];
    for (p, t) in points.iter().zip(targets) {
        if let (PointTarget::Stuff(_), Some((r, c))) = (t, pixel(p[0], p[1])) {
            for rr in r.saturating_sub(1)..(r + 2).min(h) {
                for cc in c.saturating_sub(1)..(c + 2).min(w) {
                    near[rr * w + cc] = true;
                }
            }
        }
    }
    points
        .iter()
        .zip(targets)
        .map(|(p, t)| {
            let beside_stuff = || pixel(p[0], p[1]).is_some_and(|(r, c)| near[r * w + c]);
            let beside_thing = || {
                objects.iter().any(|o| {
                    let (sy, cy) = o.yaw.sin_cos();
                    let (ex, ey) = (p[0] - o.center[0], p[1] - o.center[1]);
                    (ex * cy + ey * sy).abs() < 0.5 * o.length + HARD_MARGIN
                        && (-ex * sy + ey * cy).abs() < 0.5 * o.width + HARD_MARGIN
                })
            };
            *t == PointTarget::Unknown && (beside_stuff() || beside_thing())
        })
        .collect()
}

pub fn build(
    cfg: &ModelConfig,
    ds: &Dataset,
    seq: &str,
    i: usize,
    aug: Augment,
    rng: &mut SplitMix64,
) -> Result<Sample> {
    let poses = ds.poses(seq)?;
    let newest = Pose::from_row_major(&poses[i])?;
    let inv = newest.inverse();
    let label_class: HashMap<u32, usize> = cfg
        .classes
        .iter()
        .enumerate()
        .map(|(k, c)| (c.label_id, k))
        .collect();
    let num_things = cfg.num_things();
    let mut sweeps: Vec<Vec<[f32; 3]>> = Vec::new();
    let mut newest_frame = None;
    for t in 0..cfg.sweeps {
        let Some(j) = i.checked_sub(t) else { break };
        let f = ds.frame(seq, j)?;
        let to_newest = inv.compose(&Pose::from_row_major(&poses[j])?);
        let pts: Vec<[f32; 3]> = f
            .points
            .xyz()
            .map(|p| aug.point(to_newest.apply(p)))
            .collect();
        if t == 0 {
            newest_frame = Some(f);
        }
        sweeps.push(pts);
    }
    let frame = newest_frame.expect("t = 0 exists");
    let labels = frame
        .labels
        .ok_or_else(|| Error::InvalidArgument(format!("{seq}/{i} has no labels")))?;
    let mut input = vec![0.0; bev::input_len(cfg)];
    let frames: Vec<(&[[f32; 3]], Pose)> = sweeps
        .iter()
        .map(|s| (s.as_slice(), Pose::IDENTITY))
        .collect();
    bev::voxelize(cfg, &frames, &mut input);

    // Known-thing objects from the boxes (instance → object index).
    let mut objects = Vec::new();
    let mut by_instance = HashMap::new();
    for b in &frame.boxes {
        if let Some(&k) = label_class.get(&b.label_id) {
            if cfg.classes[k].kind == ClassKind::Thing {
                let c = aug.point(b.center);
                by_instance.insert(b.instance_id, objects.len());
                objects.push(Object {
                    class: k,
                    center: [c[0], c[1]],
                    length: b.size[0] * aug.scale,
                    width: b.size[1] * aug.scale,
                    yaw: aug.heading(b.yaw),
                });
            }
        }
    }
    // Points of the newest sweep in the region, with their association targets.
    let mut points = Vec::new();
    let mut targets = Vec::new();
    for (p, &l) in sweeps[0].iter().zip(&labels) {
        if !cfg.roi.contains(*p) || (aug.dropout > 0.0 && rng.unit() < aug.dropout as f64) {
            continue;
        }
        let (sem, inst) = osis::io::unpack_label(l);
        let target = match (ds.classes.group(sem), label_class.get(&sem)) {
            (Group::Void, _) => continue,
            (Group::Thing, Some(&k)) if cfg.classes[k].kind == ClassKind::Thing => {
                match by_instance.get(&inst) {
                    Some(&o) => PointTarget::Thing(o),
                    None => continue,
                }
            }
            (Group::Stuff, Some(&k)) if cfg.classes[k].kind == ClassKind::Stuff => {
                PointTarget::Stuff(k - num_things)
            }
            _ => PointTarget::Unknown,
        };
        points.push(*p);
        targets.push(target);
    }
    let hard = hard_unknowns(cfg, &points, &targets, &objects);
    // Detection targets on the feature grid.
    let mut seen = vec![0usize; objects.len()];
    for t in &targets {
        if let PointTarget::Thing(o) = *t {
            seen[o] += 1;
        }
    }
    let (h, w) = cfg.feature_hw();
    let cell = cfg.feature_cell();
    let mut negatives = vec![vec![true; h * w]; num_things];
    let mut best: HashMap<(usize, usize), (f32, Positive)> = HashMap::new();
    for (o, &seen) in objects.iter().zip(&seen) {
        let r = positive_radius(o);
        let reach = r + IGNORE_BAND;
        let col = |x: f32| ((x - cfg.roi.x[0]) / cell - 0.5).round() as i64;
        let row = |y: f32| ((y - cfg.roi.y[0]) / cell - 0.5).round() as i64;
        // Pixels inside the box (dilated by BOX_MARGIN) are never negatives: they look like the
        // object, and hard-negative mining would pick exactly them.
        let (sy, cy) = o.yaw.sin_cos();
        let cover = reach.max(0.5 * o.length.hypot(o.width) + BOX_MARGIN);
        let span = (cover / cell).ceil() as i64 + 1;
        let (c0, r0) = (col(o.center[0]), row(o.center[1]));
        for rr in r0 - span..=r0 + span {
            for cc in c0 - span..=c0 + span {
                if rr < 0 || cc < 0 || rr >= h as i64 || cc >= w as i64 {
                    continue;
                }
                let pix = rr as usize * w + cc as usize;
                let px = cfg.roi.x[0] + (cc as f32 + 0.5) * cell;
                let py = cfg.roi.y[0] + (rr as f32 + 0.5) * cell;
                let (ex, ey) = (px - o.center[0], py - o.center[1]);
                let (along, across) = (ex * cy + ey * sy, -ex * sy + ey * cy);
                let inside = along.abs() < 0.5 * o.length + BOX_MARGIN
                    && across.abs() < 0.5 * o.width + BOX_MARGIN;
                let d = ex.hypot(ey);
                if d < reach || inside {
                    negatives[o.class][pix] = false;
                }
                if d < r
                    && seen >= MIN_POSITIVE_POINTS
                    && best.get(&(o.class, pix)).is_none_or(|(bd, _)| d < *bd)
                {
                    let target = [
                        o.center[0] - px,
                        o.center[1] - py,
                        o.width.ln(),
                        o.length.ln(),
                        (2.0 * o.yaw).sin(),
                        (2.0 * o.yaw).cos(),
                    ];
                    best.insert(
                        (o.class, pix),
                        (
                            d,
                            Positive {
                                class: o.class,
                                pixel: pix,
                                target,
                                yaw: o.yaw,
                            },
                        ),
                    );
                }
            }
        }
    }
    let mut positives: Vec<Positive> = best.into_values().map(|(_, p)| p).collect();
    positives.sort_by_key(|p| (p.class, p.pixel));
    Ok(Sample {
        input,
        points,
        targets,
        hard,
        objects,
        positives,
        negatives,
    })
}

/// Which known-thing classes have a box centred in the region of sweep `i` (read from its box
/// file only: cheap enough to survey a whole split before training).
pub fn thing_presence(cfg: &ModelConfig, ds: &Dataset, seq: &str, i: usize) -> Result<Vec<bool>> {
    let boxes = osis::dataset::read_boxes(ds.boxes_path(seq, i))?;
    let mut present = vec![false; cfg.num_things()];
    for b in boxes {
        let k = cfg.classes.iter().position(|c| c.label_id == b.label_id);
        if let Some(k) = k.filter(|&k| cfg.classes[k].kind == ClassKind::Thing) {
            present[k] |= cfg.roi.contains(b.center);
        }
    }
    Ok(present)
}

/// Repeat-factor sampling (Gupta et al., LVIS, 2019): class c, present in a share f_c of the
/// sweeps, gets r_c = max(1, sqrt(threshold / f_c)); a sweep is drawn in proportion to the
/// largest r_c of the classes it shows (1 when it shows none). `threshold` 0 draws uniformly.
pub fn repeat_factors(presence: &[Vec<bool>], threshold: f64) -> Vec<f64> {
    let n = presence.len().max(1) as f64;
    let classes = presence.first().map_or(0, |p| p.len());
    let r: Vec<f64> = (0..classes)
        .map(|c| {
            let f = presence.iter().filter(|p| p[c]).count() as f64 / n;
            if f > 0.0 {
                (threshold / f).sqrt().max(1.0)
            } else {
                1.0
            }
        })
        .collect();
    presence
        .iter()
        .map(|p| {
            p.iter()
                .zip(&r)
                .filter(|(&on, _)| on)
                .map(|(_, &rc)| rc)
                .fold(1.0, f64::max)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hard_unknowns_are_the_u_points_beside_stuff_or_a_known_box() {
        let cfg = ModelConfig::tiny(); // 32 × 32 m from −16, 2 m feature pixels
        let car = Object {
            class: 0,
            center: [8.0, 8.0],
            length: 4.0,
            width: 2.0,
            yaw: 0.0,
        };
        let points = [
            [-9.0, -9.0, -1.5], // road
            [-8.2, -9.5, -1.2], // U, one pixel over from the road point
            [0.0, 0.0, 0.0],    // U, far from both
            [10.6, 8.0, 0.0],   // U, 0.6 m past the box's end
            [13.0, 8.0, 0.0],   // U, 3 m past it
            [8.0, 8.0, 0.0],    // the car itself
        ];
        let targets = [
            PointTarget::Stuff(0),
            PointTarget::Unknown,
            PointTarget::Unknown,
            PointTarget::Unknown,
            PointTarget::Unknown,
            PointTarget::Thing(0),
        ];
        let hard = hard_unknowns(&cfg, &points, &targets, &[car]);
        assert_eq!(hard, [false, true, false, true, false, false]);
    }

    #[test]
    fn repeat_factors_lift_sweeps_with_a_rare_class() {
        // Class 0 in every sweep, class 1 in one of four.
        let presence = vec![
            vec![true, false],
            vec![true, true],
            vec![true, false],
            vec![true, false],
        ];
        let r = repeat_factors(&presence, 1.0);
        assert_eq!(r, vec![1.0, 2.0, 1.0, 1.0]); // sqrt(1 / 0.25) = 2
        assert_eq!(repeat_factors(&presence, 0.0), vec![1.0; 4]);
        // A threshold below every share changes nothing; a sweep with no class stays at 1.
        assert_eq!(repeat_factors(&presence, 0.2), vec![1.0; 4]);
        assert_eq!(repeat_factors(&[vec![false, false]], 4.0), vec![1.0]);
    }
}
