//! Segmentation results across the C boundary: a library-owned object read through accessors.

use super::{boundary_value, null_arg, set_last_error};
use super::{OSIS_ERR_INVALID_ARGUMENT, OSIS_OK};
use crate::result::Segmentation;

/// The segmentation of one sweep. Owned by the caller; free with `osis_result_free`. Arrays
/// returned by its accessors stay valid until then.
pub struct osis_result {
    seg: Segmentation,
}

impl osis_result {
    pub(crate) fn boxed(seg: Segmentation) -> *mut osis_result {
        Box::into_raw(Box::new(osis_result { seg }))
    }
}

/// One instance of a result.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct osis_instance {
    /// The id used in `osis_result_instance_ids` (≥ 1).
    pub id: u32,
    /// Known class index, or OSIS_CLASS_UNKNOWN.
    pub class_id: i32,
    /// 1 for an unknown object (a DBSCAN cluster), 0 for a known thing.
    pub is_unknown: i32,
    pub num_points: u32,
    /// Known thing: the anchor's confidence; unknown: the mean probability of "unknown" over its points.
    pub score: f32,
    /// Mean of its points (m, sensor frame of the newest sweep).
    pub centroid: [f32; 3],
    /// Box centre (m).
    pub box_center: [f32; 3],
    /// Box length (along yaw), width, height (m).
    pub box_size: [f32; 3],
    /// Box heading about +z (rad).
    pub box_yaw: f32,
}

/// Milliseconds spent in each stage of the `osis_segment` call that made a result.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct osis_timings {
    pub voxelize_ms: f64,
    pub network_ms: f64,
    pub decode_ms: f64,
    pub associate_ms: f64,
    pub cluster_ms: f64,
    pub total_ms: f64,
}

fn get<'a>(r: *const osis_result) -> Option<&'a Segmentation> {
    // SAFETY: NULL or a live result (caller's contract).
    unsafe { r.as_ref() }.map(|r| &r.seg)
}

/// Number of points of the segmented sweep (the newest pushed, all of them, in input order); 0 for NULL.
#[no_mangle]
pub unsafe extern "C" fn osis_result_num_points(r: *const osis_result) -> usize {
    get(r).map_or(0, |s| s.num_points())
}

/// Per point, in input order: the known class index, OSIS_CLASS_UNKNOWN or OSIS_CLASS_IGNORED.
/// `osis_result_num_points` values; NULL for a NULL result.
#[no_mangle]
pub unsafe extern "C" fn osis_result_class_ids(r: *const osis_result) -> *const i32 {
    get(r).map_or(std::ptr::null(), |s| s.class_ids.as_ptr())
}

/// Per point, in input order: 0 for none, else the id of one of the result's instances.
#[no_mangle]
pub unsafe extern "C" fn osis_result_instance_ids(r: *const osis_result) -> *const u32 {
    get(r).map_or(std::ptr::null(), |s| s.instance_ids.as_ptr())
}

/// Number of instances (known things and unknown objects); 0 for NULL.
#[no_mangle]
pub unsafe extern "C" fn osis_result_num_instances(r: *const osis_result) -> usize {
    get(r).map_or(0, |s| s.instances.len())
}

/// Copy instance `index` (0 ≤ index < osis_result_num_instances) into `*out`.
#[no_mangle]
pub unsafe extern "C" fn osis_result_get_instance(
    r: *const osis_result,
    index: usize,
    out: *mut osis_instance,
) -> i32 {
    let Some(s) = get(r) else {
        return null_arg("result");
    };
    if out.is_null() {
        return null_arg("out");
    }
    let Some(i) = s.instances.get(index) else {
        set_last_error(&format!(
            "instance index {index} is out of range: the result has {} instances",
            s.instances.len()
        ));
        return OSIS_ERR_INVALID_ARGUMENT;
    };
    let v = osis_instance {
        id: i.id,
        class_id: i.class_id,
        is_unknown: i.is_unknown as i32,
        num_points: i.num_points,
        score: i.score,
        centroid: i.centroid,
        box_center: i.bbox.center,
        box_size: i.bbox.size,
        box_yaw: i.bbox.yaw,
    };
    // SAFETY: out is non-null.
    unsafe { out.write(v) };
    OSIS_OK
}

/// Copy the stage timings into `*out`.
#[no_mangle]
pub unsafe extern "C" fn osis_result_get_timings(
    r: *const osis_result,
    out: *mut osis_timings,
) -> i32 {
    let Some(s) = get(r) else {
        return null_arg("result");
    };
    if out.is_null() {
        return null_arg("out");
    }
    let t = s.timings;
    let v = osis_timings {
        voxelize_ms: t.voxelize_ms,
        network_ms: t.network_ms,
        decode_ms: t.decode_ms,
        associate_ms: t.associate_ms,
        cluster_ms: t.cluster_ms,
        total_ms: t.total_ms,
    };
    // SAFETY: out is non-null.
    unsafe { out.write(v) };
    OSIS_OK
}

/// Free a result. NULL is a no-op.
#[no_mangle]
pub unsafe extern "C" fn osis_result_free(r: *mut osis_result) {
    if !r.is_null() {
        // SAFETY: a pointer from osis_segment, freed once.
        boundary_value(|| drop(unsafe { Box::from_raw(r) }), ());
    }
}
