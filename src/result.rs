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
    /// Closed-set association of points to prototypes.
    pub associate_ms: f64,
    /// DBSCAN of the unknown points and the instance list.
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
