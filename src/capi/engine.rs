//! Models, engines and their options across the C boundary.

use std::ffi::{c_char, CStr, CString};
use std::sync::Arc;

use super::result::osis_result;
use super::{boundary, boundary_value, fail, null_arg, set_last_error};
use super::{OSIS_ERR_POISONED, OSIS_OK};
use crate::config::{Absorption, AbsorptionParts, GroundGate, InferenceConfig};
use crate::engine::{Model, Session};
use crate::error::Error;

/// Options of an engine. Fill with `osis_options_default`, then change what you need; a
/// negative value means "the model's default". Passing NULL means all defaults.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct osis_options {
    /// `sizeof(osis_options)`, set by `osis_options_default`; lets the struct grow compatibly.
    pub struct_size: usize,
    /// τ: anchors scoring below it are dropped, in [0, 1]. Set, it applies to every class (the
    /// model's per-class thresholds, if it has any, are replaced).
    pub score_threshold: f32,
    /// IoU above which NMS drops the weaker of two thing anchors, in [0, 1].
    pub nms_iou_threshold: f32,
    /// At most this many anchors enter NMS (≥ 1).
    pub max_anchors: i32,
    /// k: points are scored against their k nearest thing prototypes (≥ 1).
    pub k_nearest: i32,
    /// β of the DBSCAN distance, in [0, 1]: weight of 3D distance against embedding distance.
    pub beta: f32,
    /// DBSCAN radius (> 0).
    pub dbscan_eps: f32,
    /// DBSCAN core-point count, the point itself included (≥ 1).
    pub dbscan_min_points: i32,
    /// Unknown clusters with fewer points are not reported as instances (≥ 0).
    pub min_unknown_points: i32,
    /// Threads of the engine's own for `osis_segment` (≥ 1). Negative or 0: the process-wide
    /// pool (one thread per core, or `RAYON_NUM_THREADS`), shared by every engine without a
    /// pool of its own, so that engines segmenting in parallel do not oversubscribe the cores.
    pub threads: i32,
    /// The box gate (not in the paper): a point competes only with those of its k nearest thing
    /// anchors whose BEV box, grown by this margin (m, ≥ 0) on every side, holds it.
    /// `INFINITY`: no gate, as in the paper. Negative: the model's setting. A double, so that
    /// the struct grew past the previous one's tail padding: `struct_size` tells them apart.
    pub thing_box_margin: f64,
    /// The ground gate (not in the paper): a point the association puts on one of the model's
    /// ground classes (its config's `ground_gate.classes`) but that lies more than this height
    /// (m, ≥ 0) above the floor of such points in its 2 m ground cell (their second-lowest)
    /// competes again without them. `INFINITY`: no gate, as in the paper. Negative: the model's setting. A height on
    /// a model without a ground gate is refused (the classes are the model's to name).
    pub ground_height: f64,
    /// The ground removal (not in the paper): unknown points less than this height (m, ≥ 0)
    /// above the floor of their 2 m ground cell (its second-lowest point) are ground; DBSCAN
    /// does not cluster
    /// them, and each joins a cluster only as a border point would (or none). 0: every unknown
    /// point is clustered, as in the paper. Negative: the model's setting.
    pub ground_removal: f64,
    /// The ground gate's thing clearance (not in the paper): a point the association puts on
    /// a thing but that lies less than this height (m, ≥ 0) above the ground gate's floor of
    /// its 2 m ground cell (in a cell without one, the lowest floor of the 8 cells around it)
    /// competes again without the things. 0: none. Negative: the model's setting. A
    /// clearance on a model without a ground gate is refused.
    pub thing_clearance: f64,
    /// The same for U (not in the paper): a point the association puts on U but that lies
    /// less than this height (m, ≥ 0) above the ground gate's floor competes again without U
    /// and the things, and goes to a stuff class. 0: none. Negative: the model's setting.
    /// Refused on a model without a ground gate.
    pub unknown_clearance: f64,
    /// The fragment absorption (not in the paper): a known-thing instance with a point within
    /// `absorb_gap` of a point of an unknown instance that has at least this many times its
    /// points (≥ 0) joins it, as a fragment of an unknown object. `INFINITY`: none, as in the
    /// paper. Negative: the model's setting. On a model without an absorption of its own, give
    /// `absorb_gap` too.
    pub absorb_ratio: f64,
    /// The fragment absorption's gap (m, 3D, > 0): how close to the unknown instance a point
    /// of the thing must come to touch it. Negative: the model's setting. Refused where there
    /// is no absorption (the model has none and `absorb_ratio` sets none, or `absorb_ratio` is
    /// `INFINITY`).
    pub absorb_gap: f64,
    /// The fragment absorption's contact: the share of the thing's points (in [0, 1]) that
    /// must touch the unknown instance. Negative: the model's setting (0 where `absorb_ratio`
    /// sets an absorption on a model without one). Refused where there is no absorption.
    pub absorb_contact: f64,
    /// The noise attach (not in the paper): an unknown point that DBSCAN leaves as noise joins
    /// the cluster of its nearest clustered point in 3D, where that lies within this radius
    /// (m, > 0). 0: none, as in the paper. Negative: the model's setting. The last field so
    /// far: a struct from an older header, which ends before a field, is still accepted (the
    /// fields it lacks take their defaults).
    pub noise_attach: f64,
}

/// Size of the first published options struct (the fields before `threads`).
const OPTIONS_V0_1_SIZE: usize = std::mem::offset_of!(osis_options, threads);

/// Shared model state behind `osis_model` and every engine created from it.
struct ModelHandle {
    model: Arc<Model>,
    class_names: Vec<CString>,
}

/// A loaded model (immutable weights). May be shared by any number of engines on any threads.
pub struct osis_model {
    inner: Arc<ModelHandle>,
}

/// One sensor stream: its sweep history and options. Use from one thread at a time.
pub struct osis_engine {
    session: Session,
    model: Arc<ModelHandle>,
    poisoned: bool,
}

impl ModelHandle {
    fn new(model: Model) -> Arc<Self> {
        let class_names = model
            .config()
            .classes
            .iter()
            .map(|c| CString::new(c.name.replace('\0', " ")).expect("NULs removed"))
            .collect();
        Arc::new(Self {
            model: Arc::new(model),
            class_names,
        })
    }
}

/// Every field at "the model's default" (negative), `struct_size` this library's.
const DEFAULT_OPTIONS: osis_options = osis_options {
    struct_size: std::mem::size_of::<osis_options>(),
    score_threshold: -1.0,
    nms_iou_threshold: -1.0,
    max_anchors: -1,
    k_nearest: -1,
    beta: -1.0,
    dbscan_eps: -1.0,
    dbscan_min_points: -1,
    min_unknown_points: -1,
    threads: -1,
    thing_box_margin: -1.0,
    ground_height: -1.0,
    ground_removal: -1.0,
    thing_clearance: -1.0,
    unknown_clearance: -1.0,
    absorb_ratio: -1.0,
    absorb_gap: -1.0,
    absorb_contact: -1.0,
    noise_attach: -1.0,
};

/// Size of the options struct before `thing_box_margin` (the one with `threads` last).
#[cfg(test)]
const OPTIONS_V0_2_SIZE: usize = std::mem::offset_of!(osis_options, thing_box_margin);
/// Size of the options struct before `ground_height` (the one with `thing_box_margin` last).
#[cfg(test)]
const OPTIONS_V0_3_SIZE: usize = std::mem::offset_of!(osis_options, ground_height);
/// Size of the options struct before `ground_removal` (the one with `ground_height` last).
#[cfg(test)]
const OPTIONS_V0_4_SIZE: usize = std::mem::offset_of!(osis_options, ground_removal);
/// Size of the options struct before `thing_clearance` (the one with `ground_removal` last).
#[cfg(test)]
const OPTIONS_V0_5_SIZE: usize = std::mem::offset_of!(osis_options, thing_clearance);
/// Size of the options struct before `unknown_clearance` (the one with `thing_clearance` last).
#[cfg(test)]
const OPTIONS_V0_6_SIZE: usize = std::mem::offset_of!(osis_options, unknown_clearance);
/// Size of the options struct before `absorb_ratio` (the one with `unknown_clearance` last).
#[cfg(test)]
const OPTIONS_V0_7_SIZE: usize = std::mem::offset_of!(osis_options, absorb_ratio);
/// Size of the options struct before `noise_attach` (the one with `absorb_contact` last).
#[cfg(test)]
const OPTIONS_V0_8_SIZE: usize = std::mem::offset_of!(osis_options, noise_attach);

/// Fill `out` with the defaults (every field "use the model's default"). NULL is a no-op.
#[no_mangle]
pub unsafe extern "C" fn osis_options_default(out: *mut osis_options) {
    if out.is_null() {
        return;
    }
    // SAFETY: `out` is non-null and points to an osis_options (caller's contract).
    unsafe { out.write(DEFAULT_OPTIONS) };
}

/// What the options ask of an engine: inference parameters and threads (0: the shared pool).
#[derive(Debug)]
struct EngineOptions {
    inference: InferenceConfig,
    threads: usize,
}

/// The model's inference defaults with the options applied, validated.
fn apply_options(model: &Model, options: *const osis_options) -> Result<EngineOptions, Error> {
    let mut inf = model.config().inference.clone();
    if options.is_null() {
        return Ok(EngineOptions {
            inference: inf,
            threads: 0,
        });
    }
    // SAFETY: non-null; read struct_size first, before trusting the rest of the struct.
    let size = unsafe { std::ptr::addr_of!((*options).struct_size).read_unaligned() };
    let ours = std::mem::size_of::<osis_options>();
    if !(OPTIONS_V0_1_SIZE..=ours).contains(&size) {
        return Err(Error::InvalidArgument(format!(
            "options.struct_size is {size}, this library takes {OPTIONS_V0_1_SIZE} (the first options struct) to {ours} (fill the options with osis_options_default)"
        )));
    }
    // Fields past the caller's struct_size (an older header) keep their defaults.
    let mut o = DEFAULT_OPTIONS;
    // SAFETY: the caller's struct has `size` readable bytes, and size ≤ sizeof(ours).
    unsafe {
        std::ptr::copy_nonoverlapping(
            options.cast::<u8>(),
            std::ptr::addr_of_mut!(o).cast::<u8>(),
            size,
        )
    };
    // Negative means "default"; otherwise the count must be at least `min`.
    let count = |v: i32, name: &str, min: usize| -> Result<Option<usize>, Error> {
        match v {
            v if v < 0 => Ok(None),
            v if (v as usize) < min => Err(Error::InvalidArgument(format!(
                "options.{name} must be at least {min} (or negative for the model's default)"
            ))),
            v => Ok(Some(v as usize)),
        }
    };
    // Negative means "default"; NaN is kept, so that validation names the field.
    let real = |v: f32| (v.is_nan() || v >= 0.0).then_some(v);
    if let Some(v) = real(o.score_threshold) {
        inf.set_score_threshold(v);
    }
    if let Some(v) = real(o.nms_iou_threshold) {
        inf.nms_iou_threshold = v;
    }
    if let Some(v) = count(o.max_anchors, "max_anchors", 1)? {
        inf.max_anchors = v;
    }
    if let Some(v) = count(o.k_nearest, "k_nearest", 1)? {
        inf.k_nearest = v;
    }
    if let Some(v) = real(o.beta) {
        inf.beta = v;
    }
    if let Some(v) = real(o.dbscan_eps) {
        inf.dbscan_eps = v;
    }
    if let Some(v) = count(o.dbscan_min_points, "dbscan_min_points", 1)? {
        inf.dbscan_min_points = v;
    }
    if let Some(v) = count(o.min_unknown_points, "min_unknown_points", 0)? {
        inf.min_unknown_points = v;
    }
    // As `real`, in double precision; a margin too large for a float is refused as infinite.
    let v = o.thing_box_margin;
    if v.is_nan() || v >= 0.0 {
        inf.thing_box_margin = (v != f64::INFINITY).then_some(v as f32);
    }
    let v = o.ground_height;
    if v == f64::INFINITY {
        inf.ground_gate = None;
    } else if v.is_nan() || v >= 0.0 {
        match &mut inf.ground_gate {
            Some(g) => g.max_height = v as f32,
            None => {
                return Err(Error::InvalidArgument(format!(
                    "options.ground_height is {v}, but the model has no ground gate: its config names the ground classes (INFINITY or negative here)"
                )))
            }
        }
    }
    // As `real`, with 0 for none; a height too large for a float is refused as infinite.
    let v = o.ground_removal;
    if v.is_nan() || v >= 0.0 {
        inf.ground_removal = (v != 0.0).then_some(v as f32);
    }
    // The noise attach: as the ground removal.
    let v = o.noise_attach;
    if v.is_nan() || v >= 0.0 {
        inf.noise_attach = (v != 0.0).then_some(v as f32);
    }
    // The gate's clearances: a height, 0 for none, negative for the model's; refused without
    // a gate of the model's.
    type Field = fn(&mut GroundGate) -> &mut Option<f32>;
    let clearances: [(f64, &str, Field); 2] = [
        (o.thing_clearance, "thing_clearance", |g| {
            &mut g.thing_clearance
        }),
        (o.unknown_clearance, "unknown_clearance", |g| {
            &mut g.unknown_clearance
        }),
    ];
    for (v, name, field) in clearances {
        if !(v.is_nan() || v >= 0.0) {
            continue;
        }
        match &mut inf.ground_gate {
            Some(g) => *field(g) = (v != 0.0).then_some(v as f32),
            None if v != 0.0 => {
                return Err(Error::InvalidArgument(format!(
                    "options.{name} is {v}, but the model has no ground gate: its config names the ground classes (0 or negative here)"
                )))
            }
            None => {}
        }
    }
    // The absorption: a ratio (INFINITY: none), a gap and a contact, each negative for the
    // model's; NaN is kept, so that validation names the field.
    let given = |v: f64| (v.is_nan() || v >= 0.0).then_some(v);
    let (ratio, gap, contact) = (o.absorb_ratio, o.absorb_gap, o.absorb_contact);
    let ratio_given = match ratio {
        f64::INFINITY => Some(None),
        v => given(v).map(|v| Some(v as f32)),
    };
    let (gap_given, contact_given) = (given(gap), given(contact));
    inf.absorption = Absorption::over(
        inf.absorption,
        ratio_given,
        gap_given.map(|v| v as f32),
        contact_given.map(|v| v as f32),
    )
    .map_err(|why| {
        Error::InvalidArgument(match why {
            AbsorptionParts::NoGap => format!(
                "options.absorb_ratio is {ratio}, but the model has no fragment absorption: give absorb_gap too"
            ),
            AbsorptionParts::NoRatio | AbsorptionParts::PartsWhileOff => {
                let (name, v) = match gap_given {
                    Some(v) => ("absorb_gap", v),
                    None => ("absorb_contact", contact),
                };
                format!(
                    "options.{name} is {v}, but there is no fragment absorption to apply it to (the model has none, or absorb_ratio is INFINITY)"
                )
            }
        })
    })?;
    inf.validate().map_err(|e| {
        Error::InvalidArgument(format!(
            "options: {}",
            e.to_string().trim_start_matches("invalid argument: ")
        ))
    })?;
    const MAX_THREADS: i32 = 1024;
    if o.threads > MAX_THREADS {
        return Err(Error::InvalidArgument(format!(
            "options.threads is {}, at most {MAX_THREADS} (or ≤ 0 for the shared pool)",
            o.threads
        )));
    }
    Ok(EngineOptions {
        inference: inf,
        threads: o.threads.max(0) as usize,
    })
}

unsafe fn path_arg(path: *const c_char) -> std::path::PathBuf {
    use std::os::unix::ffi::OsStrExt;
    // SAFETY: the caller passes a NUL-terminated string.
    let bytes = unsafe { CStr::from_ptr(path) }.to_bytes();
    std::path::PathBuf::from(std::ffi::OsStr::from_bytes(bytes))
}

/// Store a new model handle in `*out`; `load` builds the model.
unsafe fn model_out(out: *mut *mut osis_model, load: impl FnOnce() -> Result<Model, Error>) -> i32 {
    if out.is_null() {
        return null_arg("out_model");
    }
    match load() {
        Ok(m) => {
            let h = Box::new(osis_model {
                inner: ModelHandle::new(m),
            });
            // SAFETY: out is non-null.
            unsafe { out.write(Box::into_raw(h)) };
            OSIS_OK
        }
        Err(e) => fail(&e),
    }
}

/// Load a weights file (safetensors). On success `*out_model` owns a model; free it with
/// `osis_model_free` (engines created from it keep it alive on their own).
#[no_mangle]
pub unsafe extern "C" fn osis_model_load(
    weights_path: *const c_char,
    out_model: *mut *mut osis_model,
) -> i32 {
    boundary(
        || {
            if weights_path.is_null() {
                return null_arg("weights_path");
            }
            // SAFETY: checked non-null, NUL-terminated by contract.
            let path = unsafe { path_arg(weights_path) };
            unsafe { model_out(out_model, || Model::load(&path)) }
        },
        || {},
    )
}

/// Load a model from a safetensors buffer of `size` bytes; the buffer is only read during the call.
#[no_mangle]
pub unsafe extern "C" fn osis_model_load_from_memory(
    data: *const u8,
    size: usize,
    out_model: *mut *mut osis_model,
) -> i32 {
    boundary(
        || {
            if data.is_null() {
                return null_arg("data");
            }
            // SAFETY: the caller passes `size` readable bytes.
            let bytes = unsafe { std::slice::from_raw_parts(data, size) };
            unsafe { model_out(out_model, || Model::from_bytes(bytes)) }
        },
        || {},
    )
}

/// Free a model handle. NULL is a no-op. Engines created from it stay valid.
#[no_mangle]
pub unsafe extern "C" fn osis_model_free(model: *mut osis_model) {
    if !model.is_null() {
        // SAFETY: a pointer from osis_model_load*, freed once (caller's contract).
        boundary_value(|| drop(unsafe { Box::from_raw(model) }), ());
    }
}

unsafe fn engine_out(
    out: *mut *mut osis_engine,
    model: Arc<ModelHandle>,
    options: *const osis_options,
) -> i32 {
    if out.is_null() {
        return null_arg("out_engine");
    }
    let opts = match apply_options(&model.model, options) {
        Ok(o) => o,
        Err(e) => return fail(&e),
    };
    let mut session = Session::new(model.model.clone());
    if let Err(e) = session
        .set_inference(opts.inference)
        .and_then(|()| session.set_threads(opts.threads))
    {
        return fail(&e);
    }
    let e = Box::new(osis_engine {
        session,
        model,
        poisoned: false,
    });
    // SAFETY: out is non-null.
    unsafe { out.write(Box::into_raw(e)) };
    OSIS_OK
}

/// Create an engine from a weights file. `options` may be NULL (defaults). On success
/// `*out_engine` owns the engine; free it with `osis_free`.
#[no_mangle]
pub unsafe extern "C" fn osis_create(
    weights_path: *const c_char,
    options: *const osis_options,
    out_engine: *mut *mut osis_engine,
) -> i32 {
    boundary(
        || {
            if weights_path.is_null() {
                return null_arg("weights_path");
            }
            if out_engine.is_null() {
                return null_arg("out_engine");
            }
            // SAFETY: checked non-null.
            let path = unsafe { path_arg(weights_path) };
            match Model::load(&path) {
                Ok(m) => unsafe { engine_out(out_engine, ModelHandle::new(m), options) },
                Err(e) => fail(&e),
            }
        },
        || {},
    )
}

/// Create an engine from a safetensors buffer in memory (only read during the call).
#[no_mangle]
pub unsafe extern "C" fn osis_create_from_memory(
    data: *const u8,
    size: usize,
    options: *const osis_options,
    out_engine: *mut *mut osis_engine,
) -> i32 {
    boundary(
        || {
            if data.is_null() {
                return null_arg("data");
            }
            if out_engine.is_null() {
                return null_arg("out_engine");
            }
            // SAFETY: the caller passes `size` readable bytes.
            let bytes = unsafe { std::slice::from_raw_parts(data, size) };
            match Model::from_bytes(bytes) {
                Ok(m) => unsafe { engine_out(out_engine, ModelHandle::new(m), options) },
                Err(e) => fail(&e),
            }
        },
        || {},
    )
}

/// Create an engine on a loaded model (one model, one engine per LiDAR).
#[no_mangle]
pub unsafe extern "C" fn osis_create_with_model(
    model: *const osis_model,
    options: *const osis_options,
    out_engine: *mut *mut osis_engine,
) -> i32 {
    boundary(
        || {
            if model.is_null() {
                return null_arg("model");
            }
            // SAFETY: a live model handle (caller's contract).
            let m = unsafe { &*model }.inner.clone();
            unsafe { engine_out(out_engine, m, options) }
        },
        || {},
    )
}

/// Free an engine. NULL is a no-op.
#[no_mangle]
pub unsafe extern "C" fn osis_free(engine: *mut osis_engine) {
    if !engine.is_null() {
        // SAFETY: a pointer from osis_create*, freed once (caller's contract).
        boundary_value(|| drop(unsafe { Box::from_raw(engine) }), ());
    }
}

/// Run `f` on a live, unpoisoned engine; a panic inside poisons it.
fn with_engine(engine: *mut osis_engine, f: impl FnOnce(&mut osis_engine) -> i32) -> i32 {
    if engine.is_null() {
        return null_arg("engine");
    }
    // SAFETY: a live engine used by one thread at a time (documented contract).
    let e = unsafe { &mut *engine };
    if e.poisoned {
        set_last_error(
            "engine is poisoned by an earlier internal error; free it and create a new one",
        );
        return OSIS_ERR_POISONED;
    }
    boundary(
        || f(e),
        || {
            // SAFETY: as above; the panic left the closure's borrow behind.
            unsafe { (*engine).poisoned = true };
        },
    )
}

/// Add a sweep: `num_points` points of `point_stride` floats (x, y, z first, ≥ 3), a timestamp
/// strictly after the previous sweep's, and a rigid row-major 4×4 sensor-to-world pose (16
/// doubles; NULL = identity). Points with NaN/Inf are dropped. The points are copied; nothing
/// the caller passed is kept. On error the engine is unchanged.
#[no_mangle]
pub unsafe extern "C" fn osis_push_sweep(
    engine: *mut osis_engine,
    points: *const f32,
    num_points: usize,
    point_stride: usize,
    timestamp_ns: i64,
    sensor_to_world: *const f64,
) -> i32 {
    with_engine(engine, |e| {
        if points.is_null() {
            return null_arg("points");
        }
        if num_points == 0 {
            return fail(&Error::BadSweep(
                "sweep has no points (num_points is 0)".into(),
            ));
        }
        if point_stride < 3 {
            return fail(&Error::BadSweep(format!(
                "point_stride is {point_stride} floats; it must be at least 3 (x, y, z first)"
            )));
        }
        let Some(len) = num_points.checked_mul(point_stride) else {
            return fail(&Error::BadSweep(
                "num_points × point_stride overflows".into(),
            ));
        };
        // SAFETY: the caller passes num_points·point_stride floats and, if non-null, 16 doubles.
        let pts = unsafe { std::slice::from_raw_parts(points, len) };
        let pose = (!sensor_to_world.is_null())
            .then(|| unsafe { &*(sensor_to_world as *const [f64; 16]) });
        match e.session.push_sweep(pts, point_stride, timestamp_ns, pose) {
            Ok(_) => OSIS_OK,
            Err(err) => fail(&err),
        }
    })
}

/// Segment the newest sweep. On success `*out_result` owns a result; free it with
/// `osis_result_free`. Results are independent of the engine (they may outlive it).
#[no_mangle]
pub unsafe extern "C" fn osis_segment(
    engine: *mut osis_engine,
    out_result: *mut *mut osis_result,
) -> i32 {
    with_engine(engine, |e| {
        if out_result.is_null() {
            return null_arg("out_result");
        }
        match e.session.segment() {
            Ok(seg) => {
                // SAFETY: out_result is non-null.
                unsafe { out_result.write(osis_result::boxed(seg)) };
                OSIS_OK
            }
            Err(err) => fail(&err),
        }
    })
}

/// Forget every sweep (e.g. after a jump in time or a relocalisation).
#[no_mangle]
pub unsafe extern "C" fn osis_reset(engine: *mut osis_engine) -> i32 {
    with_engine(engine, |e| {
        e.session.reset();
        OSIS_OK
    })
}

/// Number of sweeps in the engine's history (at most the model's T); 0 for NULL.
#[no_mangle]
pub unsafe extern "C" fn osis_num_sweeps(engine: *const osis_engine) -> usize {
    // SAFETY: NULL or a live engine.
    unsafe { engine.as_ref() }.map_or(0, |e| e.session.num_sweeps())
}

/// Number of known classes (things then stuff); 0 for NULL.
#[no_mangle]
pub unsafe extern "C" fn osis_num_classes(engine: *const osis_engine) -> usize {
    // SAFETY: NULL or a live engine.
    unsafe { engine.as_ref() }.map_or(0, |e| e.model.class_names.len())
}

/// Name of a class index, "unknown" for OSIS_CLASS_UNKNOWN, "ignored" for OSIS_CLASS_IGNORED,
/// NULL for anything else. Owned by the engine's model; valid while the engine lives.
#[no_mangle]
pub unsafe extern "C" fn osis_class_name(
    engine: *const osis_engine,
    class_id: i32,
) -> *const c_char {
    // SAFETY: NULL or a live engine.
    let Some(e) = (unsafe { engine.as_ref() }) else {
        return std::ptr::null();
    };
    match class_id {
        super::OSIS_CLASS_UNKNOWN => c"unknown".as_ptr(),
        super::OSIS_CLASS_IGNORED => c"ignored".as_ptr(),
        i if i >= 0 => e
            .model
            .class_names
            .get(i as usize)
            .map_or(std::ptr::null(), |n| n.as_ptr()),
        _ => std::ptr::null(),
    }
}

/// The label id a class is written with in SemanticKITTI label files (the model's unknown label
/// id for OSIS_CLASS_UNKNOWN); -1 for an invalid id or NULL engine.
#[no_mangle]
pub unsafe extern "C" fn osis_class_label_id(engine: *const osis_engine, class_id: i32) -> i64 {
    // SAFETY: NULL or a live engine.
    let Some(e) = (unsafe { engine.as_ref() }) else {
        return -1;
    };
    let cfg = e.model.model.config();
    match class_id {
        super::OSIS_CLASS_UNKNOWN => cfg.unknown_label_id as i64,
        i if i >= 0 => cfg
            .classes
            .get(i as usize)
            .map_or(-1, |c| c.label_id as i64),
        _ => -1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::capi::*;

    #[test]
    fn a_panic_inside_an_engine_call_poisons_it() {
        let w = crate::weights::Weights::random(&crate::config::ModelConfig::tiny(), 1).unwrap();
        let bytes = w.to_bytes().unwrap();
        let mut e: *mut osis_engine = std::ptr::null_mut();
        unsafe {
            assert_eq!(
                osis_create_from_memory(bytes.as_ptr(), bytes.len(), std::ptr::null(), &mut e),
                OSIS_OK
            );
        }
        assert_eq!(with_engine(e, |_| panic!("injected")), OSIS_ERR_INTERNAL);
        let pts = [1.0f32, 2.0, -1.0];
        let code = unsafe { osis_push_sweep(e, pts.as_ptr(), 1, 3, 0, std::ptr::null()) };
        assert_eq!(code, OSIS_ERR_POISONED);
        unsafe { osis_free(e) };
    }

    #[test]
    fn option_values_are_checked_by_name() {
        // A model with a box gate of its own, so that "the model's setting" is told from "off".
        let mut cfg = crate::config::ModelConfig::tiny();
        cfg.inference.thing_box_margin = Some(0.25);
        cfg.inference.ground_gate = Some(crate::config::GroundGate {
            classes: vec!["road".into()],
            max_height: 0.1,
            thing_clearance: Some(0.05),
            unknown_clearance: Some(0.02),
        });
        cfg.inference.ground_removal = Some(0.25);
        cfg.inference.noise_attach = Some(0.15);
        let m = Model::from_weights(&crate::weights::Weights::random(&cfg, 1).unwrap()).unwrap();
        let mut o = std::mem::MaybeUninit::<osis_options>::uninit();
        unsafe { osis_options_default(o.as_mut_ptr()) };
        let mut o = unsafe { o.assume_init() };
        // Whether the options are refused with a message that names `what`.
        let refused = |m: &Model, o: &osis_options, what: &str| {
            apply_options(m, o).unwrap_err().to_string().contains(what)
        };
        let got = apply_options(&m, &o).unwrap();
        assert_eq!(
            (got.inference, got.threads),
            (m.config().inference.clone(), 0)
        );
        o.beta = 2.0;
        assert!(refused(&m, &o, "beta"));
        o.beta = 0.25;
        o.k_nearest = 0;
        assert!(refused(&m, &o, "k_nearest"));
        o.k_nearest = 2;
        assert_eq!(apply_options(&m, &o).unwrap().inference.k_nearest, 2);
        o.threads = 3;
        assert_eq!(apply_options(&m, &o).unwrap().threads, 3);
        o.threads = 5000;
        assert!(refused(&m, &o, "threads"));
        o.threads = 3;
        // The box gate: a margin, off (∞), or the model's (negative); NaN is refused by name.
        for (v, want) in [(0.5, Some(0.5)), (f64::INFINITY, None), (-1.0, Some(0.25))] {
            o.thing_box_margin = v;
            assert_eq!(
                apply_options(&m, &o).unwrap().inference.thing_box_margin,
                want,
                "{v}"
            );
        }
        for bad in [f64::NAN, 1e300] {
            o.thing_box_margin = bad;
            assert!(refused(&m, &o, "thing_box_margin"));
        }
        // The struct before the gate, which ended in 4 bytes of padding where the margin's
        // float would have gone: its size is not this one's, and the gate is the model's.
        assert!(OPTIONS_V0_2_SIZE < std::mem::size_of::<osis_options>());
        o.struct_size = OPTIONS_V0_2_SIZE;
        assert_eq!(
            apply_options(&m, &o).unwrap().inference.thing_box_margin,
            Some(0.25)
        );
        o.struct_size = std::mem::size_of::<osis_options>();
        // The ground gate: a height over the model's classes, off (∞), or the model's
        // (negative); NaN and a float's overflow are refused by name, and so is a height on a
        // model without a gate of its own.
        o.thing_box_margin = -1.0;
        let plain = Model::from_weights(
            &crate::weights::Weights::random(&crate::config::ModelConfig::tiny(), 1).unwrap(),
        )
        .unwrap();
        o.ground_height = 0.2;
        assert!(refused(&plain, &o, "no ground gate"));
        let height = |m: &Model, o: &osis_options| {
            apply_options(m, o)
                .unwrap()
                .inference
                .ground_gate
                .map(|g| (g.classes, g.max_height))
        };
        let road = || vec!["road".to_string()];
        for (v, want) in [(0.2, Some(0.2)), (f64::INFINITY, None), (-1.0, Some(0.1))] {
            o.ground_height = v;
            assert_eq!(height(&m, &o), want.map(|h| (road(), h)), "{v}");
        }
        o.ground_height = f64::INFINITY;
        assert_eq!(height(&plain, &o), None);
        for bad in [f64::NAN, 1e300] {
            o.ground_height = bad;
            assert!(refused(&m, &o, "ground_gate.max_height"));
        }
        // The struct before the ground gate: the model's gate.
        o.struct_size = OPTIONS_V0_3_SIZE;
        assert_eq!(height(&m, &o), Some((road(), 0.1)));
        o.struct_size = std::mem::size_of::<osis_options>();
        o.ground_height = -1.0;
        // The ground removal: a height, none (0), or the model's (negative); NaN, ∞ and a
        // float's overflow refused by name; the struct before it keeps the model's.
        let removal = |o: &osis_options| apply_options(&m, o).unwrap().inference.ground_removal;
        for (v, want) in [(0.3, Some(0.3)), (0.0, None), (-1.0, Some(0.25))] {
            o.ground_removal = v;
            assert_eq!(removal(&o), want, "{v}");
        }
        for bad in [f64::NAN, f64::INFINITY, 1e300] {
            o.ground_removal = bad;
            assert!(refused(&m, &o, "ground_removal"));
        }
        o.ground_removal = 0.0;
        o.struct_size = OPTIONS_V0_4_SIZE;
        assert_eq!(removal(&o), Some(0.25));
        o.struct_size = std::mem::size_of::<osis_options>();
        o.ground_removal = -1.0;
        // The noise attach: a radius, none (0), or the model's (negative); NaN, ∞ and a
        // float's overflow refused by name; the struct before it keeps the model's.
        let attach = |o: &osis_options| apply_options(&m, o).unwrap().inference.noise_attach;
        for (v, want) in [(0.3, Some(0.3)), (0.0, None), (-1.0, Some(0.15))] {
            o.noise_attach = v;
            assert_eq!(attach(&o), want, "{v}");
        }
        for bad in [f64::NAN, f64::INFINITY, 1e300] {
            o.noise_attach = bad;
            assert!(refused(&m, &o, "noise_attach"));
        }
        o.noise_attach = 0.0;
        o.struct_size = OPTIONS_V0_8_SIZE;
        assert_eq!(attach(&o), Some(0.15));
        o.struct_size = std::mem::size_of::<osis_options>();
        o.noise_attach = -1.0;
        // The gate's clearances: a height, none (0), or the model's (negative); refused by name
        // when bad, or on a model without a ground gate; the struct before each keeps the
        // model's.
        type Field = fn(&mut osis_options) -> &mut f64;
        type Got = fn(&GroundGate) -> Option<f32>;
        let clearances: [(&str, Field, Got, f32, usize); 2] = [
            (
                "thing_clearance",
                |o| &mut o.thing_clearance,
                |g| g.thing_clearance,
                0.05,
                OPTIONS_V0_5_SIZE,
            ),
            (
                "unknown_clearance",
                |o| &mut o.unknown_clearance,
                |g| g.unknown_clearance,
                0.02,
                OPTIONS_V0_6_SIZE,
            ),
        ];
        for (name, field, got, own, before) in clearances {
            let clearance = |m: &Model, o: &osis_options| {
                apply_options(m, o)
                    .unwrap()
                    .inference
                    .ground_gate
                    .and_then(|g| got(&g))
            };
            for (v, want) in [(0.1, Some(0.1)), (0.0, None), (-1.0, Some(own))] {
                *field(&mut o) = v;
                assert_eq!(clearance(&m, &o), want, "{name} {v}");
            }
            for bad in [f64::NAN, f64::INFINITY] {
                *field(&mut o) = bad;
                assert!(refused(&m, &o, name));
            }
            *field(&mut o) = own as f64;
            assert!(refused(&plain, &o, "no ground gate"));
            *field(&mut o) = 0.0;
            assert_eq!(clearance(&plain, &o), None);
            o.struct_size = before;
            assert_eq!(clearance(&m, &o), Some(own));
            o.struct_size = std::mem::size_of::<osis_options>();
            *field(&mut o) = -1.0;
        }
        // The absorption: a ratio and a gap, none (∞), or the model's (negative); a ratio on
        // a model without one needs a gap, and a gap needs an absorption; bad values refused
        // by name; the struct before the fields keeps the model's.
        let mut own = cfg.clone();
        own.inference.absorption = Some(Absorption {
            min_ratio: 0.3,
            min_contact: 0.1,
            max_gap: 0.3,
        });
        let with = Model::from_weights(&crate::weights::Weights::random(&own, 1).unwrap()).unwrap();
        let absorption =
            |m: &Model, o: &osis_options| apply_options(m, o).unwrap().inference.absorption;
        let a = |min_ratio, min_contact, max_gap| {
            Some(Absorption {
                min_ratio,
                min_contact,
                max_gap,
            })
        };
        assert_eq!(absorption(&with, &o), a(0.3, 0.1, 0.3));
        assert_eq!(absorption(&plain, &o), None);
        o.absorb_ratio = 0.5;
        assert_eq!(absorption(&with, &o), a(0.5, 0.1, 0.3));
        assert!(refused(&plain, &o, "give absorb_gap too"));
        o.absorb_gap = 0.2;
        assert_eq!(absorption(&with, &o), a(0.5, 0.1, 0.2));
        assert_eq!(absorption(&plain, &o), a(0.5, 0.0, 0.2));
        o.absorb_contact = 0.25;
        assert_eq!(absorption(&with, &o), a(0.5, 0.25, 0.2));
        assert_eq!(absorption(&plain, &o), a(0.5, 0.25, 0.2));
        o.absorb_ratio = -1.0;
        assert_eq!(absorption(&with, &o), a(0.3, 0.25, 0.2));
        assert!(refused(&plain, &o, "absorb_gap is 0.2"));
        o.absorb_gap = -1.0;
        assert!(refused(&plain, &o, "absorb_contact is 0.25"));
        o.absorb_ratio = f64::INFINITY;
        assert!(refused(&with, &o, "absorb_contact is 0.25"));
        o.absorb_contact = -1.0;
        assert_eq!(absorption(&with, &o), None);
        for (ratio, gap, contact, want) in [
            (f64::NAN, -1.0, -1.0, "min_ratio"),
            (1e300, -1.0, -1.0, "min_ratio"),
            (0.5, 0.0, -1.0, "max_gap"),
            (0.5, f64::NAN, -1.0, "max_gap"),
            (0.5, f64::INFINITY, -1.0, "max_gap"),
            (0.5, -1.0, 1.5, "min_contact"),
            (0.5, -1.0, f64::NAN, "min_contact"),
        ] {
            (o.absorb_ratio, o.absorb_gap, o.absorb_contact) = (ratio, gap, contact);
            assert!(refused(&with, &o, want), "{ratio} {gap} {contact}");
        }
        o.absorb_ratio = 0.0;
        o.struct_size = OPTIONS_V0_7_SIZE;
        assert_eq!(absorption(&with, &o), a(0.3, 0.1, 0.3));
        o.struct_size = std::mem::size_of::<osis_options>();
        (o.absorb_ratio, o.absorb_gap, o.absorb_contact) = (-1.0, -1.0, -1.0);
        // An older caller's struct ends before `threads`: accepted, threads left at the default.
        o.struct_size = OPTIONS_V0_1_SIZE;
        let got = apply_options(&m, &o).unwrap();
        assert_eq!((got.inference.k_nearest, got.threads), (2, 0));
        for bad in [8, std::mem::size_of::<osis_options>() + 4] {
            o.struct_size = bad;
            assert!(refused(&m, &o, "struct_size"));
        }
    }
}
