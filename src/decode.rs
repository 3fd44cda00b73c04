//! Decoding the network's maps: anchors (score ≥ τ) with their object centres and boxes,
//! class-agnostic NMS on rotated BEV boxes, thing prototypes sampled bilinearly at each kept
//! anchor's object centre, and each point's embedding sampled trilinearly from the point branch.

use rayon::prelude::*;

use crate::config::{ModelConfig, DET_OUTPUTS};
#[cfg(target_arch = "x86_64")]
use crate::interp::grid_coord8;
use crate::interp::{axis_weights_clamped, grid_coord};
#[cfg(target_arch = "x86_64")]
use crate::lanes::xyz8;

/// log-size outputs are clamped to this range before `exp` (boxes of 7 mm to 148 m).
const LOG_SIZE_RANGE: (f32, f32) = (-5.0, 5.0);

/// One detected anchor of a thing class, in metres in the newest sensor frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Anchor {
    /// Class index (into the config's class list; things come first).
    pub class: usize,
    /// Anchor confidence, sigmoid(α).
    pub score: f32,
    /// Object centre: pixel centre + (dx, dy).
    pub center: [f32; 2],
    /// Box length (along `yaw`) and width.
    pub length: f32,
    pub width: f32,
    /// Heading in (−π/2, π/2]: a box is symmetric under a half turn.
    pub yaw: f32,
}

impl Anchor {
    /// The four BEV corners, counter-clockwise.
    pub fn corners(&self) -> [[f32; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let [cx, cy] = self.center;
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
            .map(|(a, b)| [cx + a * c - b * s, cy + a * s + b * c])
    }
}

/// A Gaussian prototype of eq. (1): mean μ and log variance log σ².
#[derive(Clone, Debug, PartialEq)]
pub struct Prototype {
    pub mu: Vec<f32>,
    pub log_var: f32,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// All anchors of class c with score ≥ `taus[c]`, best first, at most `max_anchors` of them.
/// `det` is the detection map (7·things, h, w) in row-major order.
pub fn anchors(cfg: &ModelConfig, det: &[f32], taus: &[f32], max_anchors: usize) -> Vec<Anchor> {
    let (h, w) = cfg.feature_hw();
    let hw = h * w;
    let cell = cfg.feature_cell();
    let things = cfg.num_things();
    debug_assert_eq!(det.len(), DET_OUTPUTS * things * hw);
    assert_eq!(taus.len(), things, "one threshold per thing class");
    // logit thresholds, so that sigmoid is only evaluated for the survivors
    let logit = |tau: f32| {
        if tau <= 0.0 {
            f32::NEG_INFINITY
        } else if tau >= 1.0 {
            f32::INFINITY
        } else {
            (tau / (1.0 - tau)).ln()
        }
    };
    let mut out: Vec<Anchor> = (0..things)
        .into_par_iter()
        .flat_map_iter(|class| {
            let logit_tau = logit(taus[class]);
            let ch = move |j: usize| &det[(class * DET_OUTPUTS + j) * hw..][..hw];
            let alpha = ch(0);
            (0..hw).filter_map(move |pix| {
                let a = alpha[pix];
                if a < logit_tau || !a.is_finite() {
                    return None;
                }
                let (r, c) = (pix / w, pix % w);
                let px = cfg.roi.x[0] + (c as f32 + 0.5) * cell;
                let py = cfg.roi.y[0] + (r as f32 + 0.5) * cell;
                let size = |j: usize| ch(j)[pix].clamp(LOG_SIZE_RANGE.0, LOG_SIZE_RANGE.1).exp();
                Some(Anchor {
                    class,
                    score: sigmoid(a),
                    center: [px + ch(1)[pix], py + ch(2)[pix]],
                    width: size(3),
                    length: size(4),
                    yaw: 0.5 * ch(5)[pix].atan2(ch(6)[pix]),
                })
            })
        })
        .collect();
    out.retain(|a| a.center.iter().all(|v| v.is_finite()) && a.yaw.is_finite());
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out.truncate(max_anchors);
    out
}

fn polygon_area(p: &[[f32; 2]]) -> f32 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f32>()
        .abs()
        * 0.5
}

/// Vertices a clipped polygon can have: each of the 4 clips at most doubles the subject's 4
/// (a convex one gains one at most, but rounding can bend it).
const MAX_VERTICES: usize = 64;

/// The area of convex polygon `subject` clipped by convex counter-clockwise polygon `clip`
/// (Sutherland–Hodgman), in two buffers on the stack that take turns.
fn clipped_area(subject: &[[f32; 2]; 4], clip: &[[f32; 2]; 4]) -> f32 {
    let mut bufs = [[[0f32; 2]; MAX_VERTICES]; 2];
    bufs[0][..4].copy_from_slice(subject);
    let (mut n, mut current) = (4, 0);
    for i in 0..4 {
        if n == 0 {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % 4]);
        let side = |p: [f32; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        let [first, second] = &mut bufs;
        let (input, out) = if current == 0 {
            (&*first, second)
        } else {
            (&*second, first)
        };
        let mut m = 0;
        let mut push = |p: [f32; 2]| {
            out[m] = p;
            m += 1;
        };
        let mut prev = input[n - 1];
        for &cur in &input[..n] {
            let (sp, sc) = (side(prev), side(cur));
            if sc >= 0.0 {
                if sp < 0.0 {
                    push(intersect(prev, cur, sp, sc));
                }
                push(cur);
            } else if sp >= 0.0 {
                push(intersect(prev, cur, sp, sc));
            }
            prev = cur;
        }
        (n, current) = (m, 1 - current);
    }
    polygon_area(&bufs[current][..n])
}

fn intersect(p: [f32; 2], q: [f32; 2], sp: f32, sq: f32) -> [f32; 2] {
    let t = sp / (sp - sq);
    [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]
}

/// What the IoU needs of an anchor's box, worked out once.
#[derive(Clone, Copy)]
struct Footprint {
    center: [f32; 2],
    corners: [[f32; 2]; 4],
    /// Half the diagonal: no box farther than the two reaches overlaps it.
    reach: f32,
    area: f32,
}

impl Footprint {
    fn of(a: &Anchor) -> Self {
        Self {
            center: a.center,
            corners: a.corners(),
            reach: 0.5 * a.length.hypot(a.width),
            area: a.length * a.width,
        }
    }

    fn iou(&self, other: &Footprint) -> f32 {
        let (a, b) = (self, other);
        let d = (a.center[0] - b.center[0]).hypot(a.center[1] - b.center[1]);
        if d >= a.reach + b.reach {
            return 0.0;
        }
        let inter = clipped_area(&a.corners, &b.corners);
        let union = a.area + b.area - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }
}

/// Intersection over union of two rotated BEV boxes.
pub fn rotated_iou(a: &Anchor, b: &Anchor) -> f32 {
    Footprint::of(a).iou(&Footprint::of(b))
}

/// Greedy class-agnostic NMS over anchors sorted best first: one prototype per object. Each
/// box's corners are worked out once and the clipping allocates nothing: `paper`'s 1,000
/// candidates of random weights took 71–83 ms before.
pub fn nms(anchors: Vec<Anchor>, iou_threshold: f32) -> Vec<Anchor> {
    let mut kept: Vec<Anchor> = Vec::new();
    let mut footprints: Vec<Footprint> = Vec::new();
    for a in anchors {
        let f = Footprint::of(&a);
        if footprints.iter().all(|k| k.iou(&f) <= iou_threshold) {
            kept.push(a);
            footprints.push(f);
        }
    }
    kept
}

/// Bilinear sample of an (h, w, C) map at metric BEV position `xy`, into `out` (length C).
pub fn sample_bilinear(cfg: &ModelConfig, hwc: &[f32], c: usize, xy: [f32; 2], out: &mut [f32]) {
    let (h, w) = cfg.feature_hw();
    let cell = cfg.feature_cell();
    let xs = axis_weights_clamped(grid_coord(xy[0], cfg.roi.x[0], cell), w);
    let ys = axis_weights_clamped(grid_coord(xy[1], cfg.roi.y[0], cell), h);
    out.fill(0.0);
    for (yi, wy) in ys {
        for (xi, wx) in xs {
            let wgt = wy * wx;
            if wgt == 0.0 {
                continue;
            }
            let src = &hwc[(yi * w + xi) * c..][..c];
            for (o, s) in out.iter_mut().zip(src) {
                *o += wgt * s;
            }
        }
    }
}

/// The thing prototype of each anchor: Φ_thing (as (h, w, F+1)) sampled at its object centre.
pub fn thing_prototypes(
    cfg: &ModelConfig,
    thing_hwc: &[f32],
    anchors: &[Anchor],
) -> Vec<Prototype> {
    let f = cfg.embedding_dim;
    anchors
        .iter()
        .map(|a| {
            let mut v = vec![0.0; f + 1];
            sample_bilinear(cfg, thing_hwc, f + 1, a.center, &mut v);
            let log_var = v[f];
            v.truncate(f);
            Prototype { mu: v, log_var }
        })
        .collect()
}

/// Each point's embedding φ (N × F, row-major) into `out`: Φ_point, as (h, w, Z·F) with
/// channel `z·F + f`, sampled trilinearly at the point's (x, y, z).
pub fn point_embeddings(
    cfg: &ModelConfig,
    point_hwc: &[f32],
    points: &[[f32; 3]],
    out: &mut Vec<f32>,
) {
    let (h, w) = cfg.feature_hw();
    let f = cfg.embedding_dim;
    assert_eq!(point_hwc.len(), h * w * f * cfg.z_bins, "point map size");
    // Every value is written below: the last frame's are not cleared first (zeroing a Sim4D
    // sweep's 3.9 MB on one thread took 0.64 ms of a decode of 3.96, in one process with and
    // without it, frame by frame in turn).
    out.resize(points.len() * f, 0.0);
    // Chunks of points per task.
    const CHUNK: usize = 512;
    out.par_chunks_mut(f * CHUNK)
        .zip(points.par_chunks(CHUNK))
        .for_each(|(dst, pts)| {
            #[cfg(target_arch = "x86_64")]
            if f % 8 == 0 && std::arch::is_x86_feature_detected!("avx2") {
                let whole = pts.len() / 8 * 8;
                let (head, tail) = dst.split_at_mut(whole * f);
                // SAFETY: the CPU has AVX2; F is a whole number of 8-float blocks, and the
                // point map has its size (checked above).
                unsafe { embed_avx2(cfg, point_hwc, &pts[..whole], head) };
                embed_scalar(cfg, point_hwc, &pts[whole..], tail);
                return;
            }
            embed_scalar(cfg, point_hwc, pts, dst);
        });
}

/// [`point_embeddings`] of `pts` into `dst` point by point: channels in blocks of 8
/// accumulated over the 8 corners (all always in range; a weight may be 0).
fn embed_scalar(cfg: &ModelConfig, point_hwc: &[f32], pts: &[[f32; 3]], dst: &mut [f32]) {
    let (h, w) = cfg.feature_hw();
    let (f, z) = (cfg.embedding_dim, cfg.z_bins);
    let c = f * z;
    let (cell, z_step) = (cfg.feature_cell(), cfg.z_step());
    for (dst, p) in dst.chunks_exact_mut(f).zip(pts) {
        let xs = axis_weights_clamped(grid_coord(p[0], cfg.roi.x[0], cell), w);
        let ys = axis_weights_clamped(grid_coord(p[1], cfg.roi.y[0], cell), h);
        let zs = axis_weights_clamped(grid_coord(p[2], cfg.roi.z[0], z_step), z);
        let mut corners = [(0usize, 0f32); 8];
        let mut at = 0;
        for (yi, wy) in ys {
            for (xi, wx) in xs {
                for (zi, wz) in zs {
                    corners[at] = ((yi * w + xi) * c + zi * f, wy * wx * wz);
                    at += 1;
                }
            }
        }
        for (b, d) in dst.chunks_mut(8).enumerate() {
            let mut acc = [0f32; 8];
            for &(at, wgt) in &corners {
                let src = &point_hwc[at + 8 * b..][..d.len()];
                if let Ok(src) = <&[f32; 8]>::try_from(src) {
                    for k in 0..8 {
                        acc[k] += wgt * src[k];
                    }
                } else {
                    for (a, s) in acc.iter_mut().zip(src) {
                        *a += wgt * s;
                    }
                }
            }
            d.copy_from_slice(&acc[..d.len()]);
        }
    }
}

/// [`embed_scalar`] for blocks of 8 points: grid coordinates, clamps, floors, weights and
/// corner offsets for 8 points at a time in AVX2 registers, then each point's 8 corners
/// accumulated in 8-float blocks. The same operations in the same order as the scalar loop
/// (no FMA), so the same embeddings to the last bit.
///
/// # Safety
/// The CPU has AVX2; `pts.len()` is a multiple of 8, F of 8, and `point_hwc` holds h·w·Z·F
/// floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn embed_avx2(cfg: &ModelConfig, point_hwc: &[f32], pts: &[[f32; 3]], dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (h, w) = cfg.feature_hw();
    let (f, z) = (cfg.embedding_dim, cfg.z_bins);
    let c = f * z;
    let (cell, z_step) = (cfg.feature_cell(), cfg.z_step());
    let set = |x: f32| _mm256_set1_ps(x);
    // `axis_weights_clamped(grid_coord(p, origin, cell), n)` in 8 lanes.
    let axis = |p: __m256, origin: f32, cell: f32, n: usize| {
        let u = grid_coord8(p, origin, cell);
        // f32::clamp: below the low end, the low end; above the high end, the high end.
        let (lo, hi) = (set(0.0), set((n - 1) as f32));
        let u = _mm256_blendv_ps(u, lo, _mm256_cmp_ps::<_CMP_LT_OQ>(u, lo));
        let u = _mm256_blendv_ps(u, hi, _mm256_cmp_ps::<_CMP_GT_OQ>(u, hi));
        let i0 = _mm256_cvttps_epi32(u);
        let frac = _mm256_sub_ps(u, _mm256_cvtepi32_ps(i0));
        let i1 = _mm256_min_epi32(
            _mm256_add_epi32(i0, _mm256_set1_epi32(1)),
            _mm256_set1_epi32(n as i32 - 1),
        );
        ([i0, i1], [_mm256_sub_ps(set(1.0), frac), frac])
    };
    let (ww, cc, ff) = (
        _mm256_set1_epi32(w as i32),
        _mm256_set1_epi32(c as i32),
        _mm256_set1_epi32(f as i32),
    );
    let map = point_hwc.as_ptr();
    for (block, out) in pts.chunks_exact(8).zip(dst.chunks_exact_mut(8 * f)) {
        let [qx, qy, qz] = xyz8(block.try_into().expect("a block of 8"));
        let (xi, xw) = axis(qx, cfg.roi.x[0], cell, w);
        let (yi, yw) = axis(qy, cfg.roi.y[0], cell, h);
        let (zi, zw) = axis(qz, cfg.roi.z[0], z_step, z);
        // Corner (y, x, z), the scalar loop's order: offset (yi·w + xi)·c + zi·f, weight
        // (wy·wx)·wz.
        let mut offset = [[0i32; 8]; 8];
        let mut weight = [[0f32; 8]; 8];
        for a in 0..2 {
            for b in 0..2 {
                let pixel =
                    _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(yi[a], ww), xi[b]), cc);
                let wyx = _mm256_mul_ps(yw[a], xw[b]);
                for e in 0..2 {
                    let corner = a * 4 + b * 2 + e;
                    let at = _mm256_add_epi32(pixel, _mm256_mullo_epi32(zi[e], ff));
                    _mm256_storeu_si256(offset[corner].as_mut_ptr().cast(), at);
                    _mm256_storeu_ps(weight[corner].as_mut_ptr(), _mm256_mul_ps(wyx, zw[e]));
                }
            }
        }
        for (k, d) in out.chunks_exact_mut(f).enumerate() {
            for (bi, d) in d.chunks_exact_mut(8).enumerate() {
                let mut acc = _mm256_setzero_ps();
                for corner in 0..8 {
                    // SAFETY: the indices are clamped into the map, so each corner's F
                    // channels (and this block of 8 of them) lie inside it.
                    let src =
                        unsafe { _mm256_loadu_ps(map.add(offset[corner][k] as usize + 8 * bi)) };
                    acc = _mm256_add_ps(acc, _mm256_mul_ps(set(weight[corner][k]), src));
                }
                _mm256_storeu_ps(d.as_mut_ptr(), acc);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anchor(center: [f32; 2], length: f32, width: f32, yaw: f32, score: f32) -> Anchor {
        Anchor {
            class: 0,
            score,
            center,
            length,
            width,
            yaw,
        }
    }

    #[test]
    fn rotated_iou_by_hand() {
        let a = anchor([0.0, 0.0], 2.0, 2.0, 0.0, 1.0);
        assert!((rotated_iou(&a, &a) - 1.0).abs() < 1e-5);
        // Shifted by half its width: overlap 2×1 = 2, union 4 + 4 − 2 = 6.
        let b = anchor([1.0, 0.0], 2.0, 2.0, 0.0, 1.0);
        assert!((rotated_iou(&a, &b) - 2.0 / 6.0).abs() < 1e-5);
        // A square turned by 45° about the same centre: the octagon's area is 8(√2 − 1).
        let c = anchor([0.0, 0.0], 2.0, 2.0, std::f32::consts::FRAC_PI_4, 1.0);
        let inter = 8.0 * (2f32.sqrt() - 1.0);
        assert!((rotated_iou(&a, &c) - inter / (8.0 - inter)).abs() < 1e-4);
        let far = anchor([10.0, 0.0], 2.0, 2.0, 0.0, 1.0);
        assert_eq!(rotated_iou(&a, &far), 0.0);
    }

    /// Against the overlap counted on a fine grid of sample points (each tested against both
    /// boxes), for random pairs: overlapping, nested, apart, long and thin, at any yaw.
    #[test]
    fn rotated_iou_matches_a_count_of_the_overlap() {
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut r = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        let inside = |a: &Anchor, p: [f32; 2]| {
            let (s, c) = a.yaw.sin_cos();
            let (dx, dy) = (p[0] - a.center[0], p[1] - a.center[1]);
            (dx * c + dy * s).abs() <= 0.5 * a.length && (dy * c - dx * s).abs() <= 0.5 * a.width
        };
        let mut random_box = || {
            let center = [r(-1.0, 1.0), r(-1.0, 1.0)];
            anchor(center, r(0.5, 4.0), r(0.2, 2.0), r(-3.2, 3.2), 1.0)
        };
        for case in 0..60 {
            let (a, b) = (random_box(), random_box());
            // Both boxes lie within 3.5 m of the origin; 700 × 700 samples over ±3.5 m.
            let (n, half) = (700, 3.5f32);
            let step = 2.0 * half / n as f32;
            let mut both = 0usize;
            for i in 0..n {
                for j in 0..n {
                    let p = [
                        -half + (i as f32 + 0.5) * step,
                        -half + (j as f32 + 0.5) * step,
                    ];
                    both += usize::from(inside(&a, p) && inside(&b, p));
                }
            }
            let inter = both as f32 * step * step;
            let want = inter / (a.length * a.width + b.length * b.width - inter);
            let got = rotated_iou(&a, &b);
            assert!(
                (got - want).abs() < 0.01,
                "case {case}: {got} against {want}"
            );
            assert!(
                (rotated_iou(&b, &a) - got).abs() < 1e-5,
                "case {case}: not symmetric"
            );
        }
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes() {
        let boxes = vec![
            anchor([0.0, 0.0], 4.0, 2.0, 0.0, 0.9),
            anchor([0.2, 0.0], 4.0, 2.0, 0.05, 0.8),
            anchor([8.0, 0.0], 4.0, 2.0, 0.0, 0.7),
        ];
        let kept = nms(boxes, 0.1);
        assert_eq!(kept.len(), 2);
        assert_eq!(kept[0].score, 0.9);
        assert_eq!(kept[1].center, [8.0, 0.0]);
    }

    #[test]
    fn anchors_decode_offsets_sizes_and_yaw() {
        let cfg = ModelConfig::tiny();
        let (h, w) = cfg.feature_hw();
        let hw = h * w;
        let mut det = vec![-10.0f32; DET_OUTPUTS * cfg.num_things() * hw];
        let (class, r, c) = (1usize, 3usize, 5usize);
        let pix = r * w + c;
        let set =
            |det: &mut Vec<f32>, j: usize, v: f32| det[(class * DET_OUTPUTS + j) * hw + pix] = v;
        set(&mut det, 0, 2.0);
        set(&mut det, 1, 0.5);
        set(&mut det, 2, -0.25);
        set(&mut det, 3, 0.0);
        set(&mut det, 4, 2f32.ln());
        let theta = 0.3f32;
        set(&mut det, 5, (2.0 * theta).sin());
        set(&mut det, 6, (2.0 * theta).cos());
        let things = cfg.num_things();
        let a = anchors(&cfg, &det, &vec![0.5; things], 10);
        assert_eq!(a.len(), 1);
        // A per-class τ above the anchor's score (sigmoid(2) ≈ 0.88) drops it; another class's
        // does not.
        let mut taus = vec![0.5; things];
        taus[class] = 0.9;
        assert!(anchors(&cfg, &det, &taus, 10).is_empty());
        taus[class] = 0.85;
        taus[0] = 0.99;
        assert_eq!(anchors(&cfg, &det, &taus, 10).len(), 1);
        let a = &a[0];
        let cell = cfg.feature_cell();
        assert_eq!(a.class, 1);
        assert!((a.score - sigmoid(2.0)).abs() < 1e-6);
        assert!((a.center[0] - (cfg.roi.x[0] + 5.5 * cell + 0.5)).abs() < 1e-5);
        assert!((a.center[1] - (cfg.roi.y[0] + 3.5 * cell - 0.25)).abs() < 1e-5);
        assert!((a.width - 1.0).abs() < 1e-5 && (a.length - 2.0).abs() < 1e-5);
        assert!((a.yaw - theta).abs() < 1e-5);
    }

    #[test]
    fn point_embeddings_interpolate_trilinearly() {
        let cfg = ModelConfig::tiny();
        let (h, w) = cfg.feature_hw();
        let (f, z) = (cfg.embedding_dim, cfg.z_bins);
        // A map whose value is linear in (col, row, zbin): trilinear sampling must reproduce it.
        let mut hwc = vec![0.0; h * w * z * f];
        for r in 0..h {
            for c in 0..w {
                for zi in 0..z {
                    for k in 0..f {
                        hwc[((r * w + c) * z + zi) * f + k] =
                            c as f32 + 10.0 * r as f32 + 100.0 * zi as f32 + 1000.0 * k as f32;
                    }
                }
            }
        }
        let cell = cfg.feature_cell();
        let (u, v, wz) = (2.3f32, 4.6f32, 1.25f32);
        let p = [
            cfg.roi.x[0] + (u + 0.5) * cell,
            cfg.roi.y[0] + (v + 0.5) * cell,
            cfg.roi.z[0] + (wz + 0.5) * cfg.z_step(),
        ];
        let mut e = Vec::new();
        point_embeddings(&cfg, &hwc, &[p], &mut e);
        for (k, got) in e.iter().enumerate() {
            let want = u + 10.0 * v + 100.0 * wz + 1000.0 * k as f32;
            assert!((got - want).abs() < 1e-2, "{got} vs {want}");
        }
    }

    #[test]
    fn vector_point_embeddings_are_the_scalar_ones_to_the_bit() {
        // On a CPU without AVX2 both sides are the scalar loop. F = 8 (`default`), 16, and 12
        // (not whole 8-float blocks: the scalar loop throughout).
        for f in [8, 16, 12] {
            let mut cfg = ModelConfig::default_preset();
            cfg.embedding_dim = f;
            let (h, w) = cfg.feature_hw();
            let mut rng = crate::rng::SplitMix64::new(f as u64);
            let map: Vec<f32> = (0..h * w * cfg.z_bins * f)
                .map(|_| rng.range(-3.0, 3.0) as f32)
                .collect();
            let roi = cfg.roi;
            let span = |r: [f32; 2], t: f64| r[0] + (r[1] - r[0]) * t as f32;
            // Beyond the region on every side too, where the clamps hold the corners at the
            // edge; 1,003 points, so that chunks end part-way through a block of 8.
            let mut pts: Vec<[f32; 3]> = (0..1000)
                .map(|_| {
                    let t = |rng: &mut crate::rng::SplitMix64| rng.range(-0.1, 1.1);
                    [
                        span(roi.x, t(&mut rng)),
                        span(roi.y, t(&mut rng)),
                        span(roi.z, t(&mut rng)),
                    ]
                })
                .collect();
            pts.extend([
                [roi.x[0], roi.y[0], roi.z[0]],
                [roi.x[1], roi.y[1], roi.z[1]],
                [-0.0; 3],
            ]);
            // A buffer of the last frame's values (here NaN, and longer): each is overwritten.
            let mut got = vec![f32::NAN; (pts.len() + 5) * f];
            point_embeddings(&cfg, &map, &pts, &mut got);
            let mut want = vec![0.0; pts.len() * f];
            embed_scalar(&cfg, &map, &pts, &mut want);
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!((got.len(), differ), (want.len(), 0), "F = {f}");
        }
    }
}
