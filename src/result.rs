//! What `segment` returns: per point class and instance, the instance list, and stage timings.

/// Class id of a point associated with no known prototype (open-set "unknown").
pub const CLASS_UNKNOWN: i32 = -1;
/// Class id of a point that was not segmented: outside the region of interest, or not finite.
pub const CLASS_IGNORED: i32 = -2;

/// An oriented 3D box: centre, (length along yaw, width, height), yaw about +z.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Box3 {
    pub center: [f32; 3],
    pub size: [f32; 3],
    pub yaw: f32,
}

/// One instance: a known thing (from a detected anchor) or an unknown object (a DBSCAN cluster).
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    /// Instance id as written into `instance_ids` (≥ 1).
    pub id: u32,
    /// Known class index, or [`CLASS_UNKNOWN`].
    pub class_id: i32,
    pub is_unknown: bool,
    pub num_points: u32,
    /// Known thing: its anchor's confidence. Unknown: the mean probability of U over its points.
    pub score: f32,
    pub centroid: [f32; 3],
    /// Known thing: the detected box (height from its points). Unknown: a box fitted to its
    /// points along their principal horizontal axis.
    pub bbox: Box3,
}

/// Milliseconds spent in each stage of one `segment` call.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Timings {
    /// Ego-motion compensation and voxelization of the history.
    pub voxelize_ms: f64,
    /// The network forward pass, outputs copied out.
    pub network_ms: f64,
    /// Anchors, NMS, prototypes and point embeddings.
    pub decode_ms: f64,
    /// Closed-set association of points to prototypes (with the ground removal's floor,
    /// measured beside it).
    pub associate_ms: f64,
    /// DBSCAN of the unknown points, the instance list and the fragment absorption.
    pub cluster_ms: f64,
    pub total_ms: f64,
}

/// The open-set segmentation of the newest sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct Segmentation {
    /// Per point of the newest sweep, in input order: class index, [`CLASS_UNKNOWN`] or [`CLASS_IGNORED`].
    pub class_ids: Vec<i32>,
    /// Per point: 0 for none (stuff, noise, ignored), else the id of an [`Instance`].
    pub instance_ids: Vec<u32>,
    pub instances: Vec<Instance>,
    pub timings: Timings,
    /// Number of thing anchors that survived τ (before NMS) and NMS.
    pub num_anchors: usize,
    pub num_prototypes: usize,
    /// Per point, its embedding φ (F values, input order; zeros for ignored points), when the
    /// session was asked for them (`Session::set_keep_embeddings`).
    pub embeddings: Option<Vec<f32>>,
}

impl Segmentation {
    pub fn num_points(&self) -> usize {
        self.class_ids.len()
    }
}

/// The centroid of `members` (indices into `pts`), and their lowest and highest z.
pub(crate) fn centroid_and_height(pts: &[[f32; 3]], members: &[u32]) -> ([f32; 3], f32, f32) {
    let n = members.len() as f64;
    let mut c = [0f64; 3];
    let (mut zmin, mut zmax) = (f32::INFINITY, f32::NEG_INFINITY);
    for p in members.iter().map(|&i| pts[i as usize]) {
        for k in 0..3 {
            c[k] += p[k] as f64;
        }
        zmin = zmin.min(p[2]);
        zmax = zmax.max(p[2]);
    }
    (c.map(|v| (v / n) as f32), zmin, zmax)
}

/// A box around points, aligned with the principal axis of their horizontal spread; `spread`
/// is their [`centroid_and_height`].
pub(crate) fn fit_box(pts: &[[f32; 3]], members: &[u32], spread: ([f32; 3], f32, f32)) -> Box3 {
    let (c, zmin, zmax) = spread;
    let (mut sxx, mut syy, mut sxy) = (0f64, 0f64, 0f64);
    for p in members.iter().map(|&i| pts[i as usize]) {
        let (dx, dy) = ((p[0] - c[0]) as f64, (p[1] - c[1]) as f64);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    let yaw = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (s, co) = (yaw.sin() as f32, yaw.cos() as f32);
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in members.iter().map(|&i| pts[i as usize]) {
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        let (a, b) = (dx * co + dy * s, -dx * s + dy * co);
        lo = [lo[0].min(a), lo[1].min(b)];
        hi = [hi[0].max(a), hi[1].max(b)];
    }
    let (ma, mb) = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]));
    Box3 {
        center: [
            c[0] + ma * co - mb * s,
            c[1] + ma * s + mb * co,
            0.5 * (zmin + zmax),
        ],
        size: [hi[0] - lo[0], hi[1] - lo[1], zmax - zmin],
        yaw: yaw as f32,
    }
}
