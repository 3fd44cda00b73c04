//! The C ABI: a thin shell over [`crate::engine`]. Every exported function checks its pointers,
//! catches panics (a panic marks the engine poisoned), and reports failures as a status code plus
//! a thread-local message. No logic lives here beyond converting between C and Rust.
//!
//! The header `include/osis.h` is generated from this module by cbindgen (see `tests/header.rs`).

#![allow(non_camel_case_types)]
// The exported functions check every pointer they dereference; clippy cannot see that.
#![allow(clippy::missing_safety_doc, clippy::not_unsafe_ptr_arg_deref)]

mod engine;
mod result;

pub use engine::*;
pub use result::*;

use std::cell::RefCell;
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};

use crate::error::Error;

/// Success.
pub const OSIS_OK: i32 = 0;
/// A required pointer argument was NULL.
pub const OSIS_ERR_NULL_ARGUMENT: i32 = 1;
/// An argument was out of range or inconsistent (an index, an option value, eps ≤ 0, ...).
pub const OSIS_ERR_INVALID_ARGUMENT: i32 = 2;
/// A file could not be read.
pub const OSIS_ERR_IO: i32 = 3;
/// The weights are missing pieces, corrupt, of another format version, or do not match their config.
pub const OSIS_ERR_BAD_WEIGHTS: i32 = 4;
/// A sweep was refused (no points, stride < 3, non-increasing timestamp, non-rigid pose).
pub const OSIS_ERR_BAD_SWEEP: i32 = 5;
/// `osis_segment` was called before any sweep was pushed.
pub const OSIS_ERR_NO_SWEEP: i32 = 6;
/// A bug or a failure inside the library (a caught panic, a tensor error).
pub const OSIS_ERR_INTERNAL: i32 = 7;
/// The engine hit an internal error earlier and refuses further work; free it and create another.
pub const OSIS_ERR_POISONED: i32 = 8;

/// Class id of a point that no known prototype claimed.
pub const OSIS_CLASS_UNKNOWN: i32 = -1;
/// Class id of a point that was not segmented (outside the region, or not finite).
pub const OSIS_CLASS_IGNORED: i32 = -2;

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

pub(crate) fn set_last_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).expect("NULs removed");
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// The status code of a Rust error, with its message stored for this thread.
pub(crate) fn fail(e: &Error) -> i32 {
    set_last_error(&e.to_string());
    match e {
        Error::InvalidArgument(_) => OSIS_ERR_INVALID_ARGUMENT,
        Error::Io { .. } | Error::BadFile { .. } => OSIS_ERR_IO,
        Error::BadWeights(_) | Error::BadConfig(_) => OSIS_ERR_BAD_WEIGHTS,
        Error::BadSweep(_) => OSIS_ERR_BAD_SWEEP,
        Error::NoSweep => OSIS_ERR_NO_SWEEP,
        Error::Internal(_) => OSIS_ERR_INTERNAL,
    }
}

pub(crate) fn null_arg(name: &str) -> i32 {
    set_last_error(&format!("argument `{name}` is NULL"));
    OSIS_ERR_NULL_ARGUMENT
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Run `f`, turning an error into its code and a panic into `OSIS_ERR_INTERNAL`; `on_panic`
/// runs after a panic was caught (to poison the handle involved).
pub(crate) fn boundary(f: impl FnOnce() -> i32, on_panic: impl FnOnce()) -> i32 {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(code) => code,
        Err(p) => {
            on_panic();
            set_last_error(&format!(
                "internal error (a bug in osis, please report it): {}",
                panic_message(p.as_ref())
            ));
            OSIS_ERR_INTERNAL
        }
    }
}

/// Run `f` for a value-returning accessor; a panic gives `fallback`.
pub(crate) fn boundary_value<T>(f: impl FnOnce() -> T, fallback: T) -> T {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or(fallback)
}

/// Message of the last failure on the calling thread ("" if none yet). Valid until the next
/// failing call on this thread; the library owns it.
#[no_mangle]
pub extern "C" fn osis_last_error_message() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// A short constant name for a status code ("OSIS_OK", "OSIS_ERR_BAD_SWEEP", ...; "unknown
/// status" for others). Never NULL.
#[no_mangle]
pub extern "C" fn osis_status_name(status: i32) -> *const c_char {
    let s: &'static [u8] = match status {
        OSIS_OK => b"OSIS_OK\0",
        OSIS_ERR_NULL_ARGUMENT => b"OSIS_ERR_NULL_ARGUMENT\0",
        OSIS_ERR_INVALID_ARGUMENT => b"OSIS_ERR_INVALID_ARGUMENT\0",
        OSIS_ERR_IO => b"OSIS_ERR_IO\0",
        OSIS_ERR_BAD_WEIGHTS => b"OSIS_ERR_BAD_WEIGHTS\0",
        OSIS_ERR_BAD_SWEEP => b"OSIS_ERR_BAD_SWEEP\0",
        OSIS_ERR_NO_SWEEP => b"OSIS_ERR_NO_SWEEP\0",
        OSIS_ERR_INTERNAL => b"OSIS_ERR_INTERNAL\0",
        OSIS_ERR_POISONED => b"OSIS_ERR_POISONED\0",
        _ => b"unknown status\0",
    };
    s.as_ptr().cast()
}

/// The library version, "MAJOR.MINOR.PATCH" (compare with `OSIS_VERSION_STRING`).
#[no_mangle]
pub extern "C" fn osis_version_string() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The library version packed as `(MAJOR << 16) | (MINOR << 8) | PATCH` (compare with
/// `OSIS_VERSION_NUMBER`).
#[no_mangle]
pub extern "C" fn osis_version_number() -> u32 {
    let v = |s: &str| {
        s.parse::<u32>()
            .expect("cargo version numbers are integers")
    };
    (v(env!("CARGO_PKG_VERSION_MAJOR")) << 16)
        | (v(env!("CARGO_PKG_VERSION_MINOR")) << 8)
        | v(env!("CARGO_PKG_VERSION_PATCH"))
}

/// Exact DBSCAN of `num_points` points of `dim` floats each (row-major; 1 ≤ dim ≤ 32): a point
/// is core when at least `min_points` points, itself included, lie within `eps` (distance ≤ eps).
/// Writes one label per point into `out_labels` (0, 1, ... or -1 for noise), numbered as
/// scikit-learn numbers them. `features` may be NULL when `num_points` is 0.
#[no_mangle]
pub unsafe extern "C" fn osis_dbscan(
    features: *const f32,
    num_points: usize,
    dim: usize,
    eps: f32,
    min_points: u32,
    out_labels: *mut i32,
) -> i32 {
    boundary(
        || {
            if num_points == 0 {
                return OSIS_OK;
            }
            if features.is_null() {
                return null_arg("features");
            }
            if out_labels.is_null() {
                return null_arg("out_labels");
            }
            let Some(len) = num_points.checked_mul(dim) else {
                return fail(&Error::InvalidArgument(format!(
                    "{num_points} points × {dim} dimensions overflows"
                )));
            };
            // SAFETY: the caller passes num_points·dim floats and num_points labels.
            let f = unsafe { std::slice::from_raw_parts(features, len) };
            match crate::cluster::dbscan(f, dim, eps, min_points as usize) {
                Ok(labels) => {
                    // SAFETY: out_labels holds num_points values (documented contract).
                    let out = unsafe { std::slice::from_raw_parts_mut(out_labels, num_points) };
                    out.copy_from_slice(&labels);
                    OSIS_OK
                }
                Err(e) => fail(&e),
            }
        },
        || {},
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::CStr;

    #[test]
    fn a_panic_becomes_internal_error_with_a_message() {
        let mut poisoned = false;
        let code = boundary(|| panic!("boom"), || poisoned = true);
        assert_eq!(code, OSIS_ERR_INTERNAL);
        assert!(poisoned);
        let m = unsafe { CStr::from_ptr(osis_last_error_message()) };
        assert!(m.to_str().unwrap().contains("boom"));
    }

    #[test]
    fn class_constants_are_the_cores() {
        assert_eq!(OSIS_CLASS_UNKNOWN, crate::result::CLASS_UNKNOWN);
        assert_eq!(OSIS_CLASS_IGNORED, crate::result::CLASS_IGNORED);
    }

    #[test]
    fn version_number_packs_major_minor_patch() {
        let s = unsafe { CStr::from_ptr(osis_version_string()) }
            .to_str()
            .unwrap();
        let p: Vec<u32> = s.split('.').map(|x| x.parse().unwrap()).collect();
        assert_eq!(osis_version_number(), (p[0] << 16) | (p[1] << 8) | p[2]);
    }
}
