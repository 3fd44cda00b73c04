"""Python binding of the OSIS C library (ctypes): numpy arrays in, numpy arrays out.

    import numpy as np, osis
    engine = osis.Engine("w.safetensors", k_nearest=4)
    pts = np.fromfile("000008.bin", dtype=np.float32).reshape(-1, 4)
    engine.push_sweep(pts, timestamp_ns=0)
    result = engine.segment()
    result.class_ids, result.instance_ids, result.instances, result.timings

The shared library is found through $OSIS_LIBRARY, then $CARGO_TARGET_DIR/release (an absolute
CARGO_TARGET_DIR), then the repository's target/release, then the system's library path.
"""

import ctypes
import ctypes.util
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CLASS_UNKNOWN = -1
CLASS_IGNORED = -2


def _find_library():
    env = os.environ.get("OSIS_LIBRARY")
    if env:
        return env
    target = os.environ.get("CARGO_TARGET_DIR")
    if target and os.path.isabs(target):
        cand = Path(target) / "release" / "libosis.so"
        if cand.exists():
            return str(cand)
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent / "target" / "release" / "libosis.so"
        if cand.exists():
            return str(cand)
    found = ctypes.util.find_library("osis")
    if found:
        return found
    raise OSError("libosis.so not found: set OSIS_LIBRARY or build with `cargo build --release`")


_lib = ctypes.CDLL(_find_library())

_c_float_p = ctypes.POINTER(ctypes.c_float)
_c_double_p = ctypes.POINTER(ctypes.c_double)


class _Options(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("score_threshold", ctypes.c_float),
        ("nms_iou_threshold", ctypes.c_float),
        ("max_anchors", ctypes.c_int32),
        ("k_nearest", ctypes.c_int32),
        ("beta", ctypes.c_float),
        ("dbscan_eps", ctypes.c_float),
        ("dbscan_min_points", ctypes.c_int32),
        ("min_unknown_points", ctypes.c_int32),
        ("threads", ctypes.c_int32),
        ("thing_box_margin", ctypes.c_double),
        ("ground_height", ctypes.c_double),
        ("ground_removal", ctypes.c_double),
        ("thing_clearance", ctypes.c_double),
        ("unknown_clearance", ctypes.c_double),
        ("absorb_ratio", ctypes.c_double),
        ("absorb_gap", ctypes.c_double),
        ("absorb_contact", ctypes.c_double),
        ("noise_attach", ctypes.c_double),
    ]


class _Instance(ctypes.Structure):
    _fields_ = [
        ("id", ctypes.c_uint32),
        ("class_id", ctypes.c_int32),
        ("is_unknown", ctypes.c_int32),
        ("num_points", ctypes.c_uint32),
        ("score", ctypes.c_float),
        ("centroid", ctypes.c_float * 3),
        ("box_center", ctypes.c_float * 3),
        ("box_size", ctypes.c_float * 3),
        ("box_yaw", ctypes.c_float),
    ]


class _Timings(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in
                ("voxelize_ms", "network_ms", "decode_ms", "associate_ms", "cluster_ms", "total_ms")]


def _sig(name, restype, *argtypes):
    f = getattr(_lib, name)
    f.restype = restype
    f.argtypes = list(argtypes)
    return f


_vp = ctypes.c_void_p
_i32 = ctypes.c_int32
_sz = ctypes.c_size_t
_last_error = _sig("osis_last_error_message", ctypes.c_char_p)
_status_name = _sig("osis_status_name", ctypes.c_char_p, _i32)
_version_string = _sig("osis_version_string", ctypes.c_char_p)
_options_default = _sig("osis_options_default", None, ctypes.POINTER(_Options))
_model_load = _sig("osis_model_load", _i32, ctypes.c_char_p, ctypes.POINTER(_vp))
_model_load_mem = _sig("osis_model_load_from_memory", _i32, ctypes.c_char_p, _sz, ctypes.POINTER(_vp))
_model_free = _sig("osis_model_free", None, _vp)
_create_with_model = _sig("osis_create_with_model", _i32, _vp, ctypes.POINTER(_Options), ctypes.POINTER(_vp))
_free = _sig("osis_free", None, _vp)
_push_sweep = _sig("osis_push_sweep", _i32, _vp, _c_float_p, _sz, _sz, ctypes.c_int64, _c_double_p)
_segment = _sig("osis_segment", _i32, _vp, ctypes.POINTER(_vp))
_reset = _sig("osis_reset", _i32, _vp)
_num_sweeps = _sig("osis_num_sweeps", _sz, _vp)
_num_classes = _sig("osis_num_classes", _sz, _vp)
_class_name = _sig("osis_class_name", ctypes.c_char_p, _vp, _i32)
_r_num_points = _sig("osis_result_num_points", _sz, _vp)
_r_class_ids = _sig("osis_result_class_ids", ctypes.POINTER(ctypes.c_int32), _vp)
_r_instance_ids = _sig("osis_result_instance_ids", ctypes.POINTER(ctypes.c_uint32), _vp)
_r_num_instances = _sig("osis_result_num_instances", _sz, _vp)
_r_get_instance = _sig("osis_result_get_instance", _i32, _vp, _sz, ctypes.POINTER(_Instance))
_r_get_timings = _sig("osis_result_get_timings", _i32, _vp, ctypes.POINTER(_Timings))
_r_free = _sig("osis_result_free", None, _vp)
_dbscan = _sig("osis_dbscan", _i32, _c_float_p, _sz, _sz, ctypes.c_float, ctypes.c_uint32,
               ctypes.POINTER(ctypes.c_int32))


class OsisError(Exception):
    """A failure of the library; `code` is the OSIS_ERR_* value, `name` its constant's name."""

    def __init__(self, code):
        self.code = code
        self.name = _status_name(code).decode()
        self.message = _last_error().decode(errors="replace")
        super().__init__(f"{self.name}: {self.message}")


def _check(status):
    if status != 0:
        raise OsisError(status)


def version():
    return _version_string().decode()


class Model:
    """Loaded weights, shareable by several engines (one per LiDAR)."""

    def __init__(self, weights=None, data=None):
        h = _vp()
        if (weights is None) == (data is None):
            raise ValueError("give exactly one of weights (a path) or data (bytes)")
        if weights is not None:
            _check(_model_load(os.fsencode(weights), ctypes.byref(h)))
        else:
            _check(_model_load_mem(bytes(data), len(data), ctypes.byref(h)))
        self._h = h

    def __del__(self):
        if getattr(self, "_h", None):
            _model_free(self._h)
            self._h = None


@dataclass
class Instance:
    id: int
    class_id: int
    is_unknown: bool
    num_points: int
    score: float
    centroid: tuple
    box_center: tuple
    box_size: tuple
    box_yaw: float


@dataclass
class Result:
    class_ids: np.ndarray     # int32 per point: class index, CLASS_UNKNOWN or CLASS_IGNORED
    instance_ids: np.ndarray  # uint32 per point: 0 = none
    instances: list
    timings: dict


def _default_options():
    """The library's default options, after checking that its struct is this binding's: the
    library writes its own size, so it fills a scratch buffer larger than any struct first."""
    scratch = (ctypes.c_char * 1024)()
    _options_default(ctypes.cast(scratch, ctypes.POINTER(_Options)))
    size = ctypes.c_size_t.from_buffer(scratch).value
    if size != ctypes.sizeof(_Options):
        raise RuntimeError(
            f"the library's osis_options is {size} bytes, this binding's {ctypes.sizeof(_Options)}: "
            "the binding and the library are from different versions"
        )
    return _Options.from_buffer_copy(scratch)


class Engine:
    """One sensor stream. Options (k_nearest=..., beta=..., ...) override the model's defaults."""

    def __init__(self, weights=None, model=None, **options):
        if (weights is None) == (model is None):
            raise ValueError("give exactly one of weights (a path) or model (an osis.Model)")
        self._model = model if model is not None else Model(weights)
        o = _default_options()
        for key, value in options.items():
            if key == "struct_size" or not hasattr(o, key):
                raise TypeError(f"unknown option {key!r}")
            setattr(o, key, value)
        h = _vp()
        _check(_create_with_model(self._model._h, ctypes.byref(o), ctypes.byref(h)))
        self._h = h

    def __del__(self):
        if getattr(self, "_h", None):
            _free(self._h)
            self._h = None

    def push_sweep(self, points, timestamp_ns, sensor_to_world=None):
        """points: (N, stride) float32 array, x, y, z first; sensor_to_world: 4×4 or None."""
        pts = np.ascontiguousarray(points, dtype=np.float32)
        if pts.ndim != 2:
            raise ValueError(f"points must be a 2-D (N, stride) array, got shape {pts.shape}")
        pose_p = None
        if sensor_to_world is not None:
            pose = np.ascontiguousarray(sensor_to_world, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"sensor_to_world must be 4×4, got shape {pose.shape}")
            pose_p = pose.ctypes.data_as(_c_double_p)
        _check(_push_sweep(self._h, pts.ctypes.data_as(_c_float_p), pts.shape[0], pts.shape[1],
                           int(timestamp_ns), pose_p))

    def segment(self):
        r = _vp()
        _check(_segment(self._h, ctypes.byref(r)))
        try:
            n = _r_num_points(r)
            cls = np.ctypeslib.as_array(_r_class_ids(r), shape=(n,)).copy()
            ids = np.ctypeslib.as_array(_r_instance_ids(r), shape=(n,)).copy()
            instances = []
            for i in range(_r_num_instances(r)):
                v = _Instance()
                _check(_r_get_instance(r, i, ctypes.byref(v)))
                instances.append(Instance(v.id, v.class_id, bool(v.is_unknown), v.num_points, v.score,
                                          tuple(v.centroid), tuple(v.box_center), tuple(v.box_size),
                                          v.box_yaw))
            t = _Timings()
            _check(_r_get_timings(r, ctypes.byref(t)))
            timings = {name: getattr(t, name) for name, _ in _Timings._fields_}
        finally:
            _r_free(r)
        return Result(cls, ids, instances, timings)

    def reset(self):
        _check(_reset(self._h))

    @property
    def num_sweeps(self):
        return _num_sweeps(self._h)

    @property
    def class_names(self):
        return [_class_name(self._h, i).decode() for i in range(_num_classes(self._h))]

    def class_name(self, class_id):
        n = _class_name(self._h, class_id)
        return n.decode() if n is not None else None


def dbscan(features, eps, min_points):
    """Exact DBSCAN of an (N, D) array; returns int32 labels, -1 for noise."""
    f = np.ascontiguousarray(features, dtype=np.float32)
    if f.ndim != 2:
        raise ValueError(f"features must be (N, D), got shape {f.shape}")
    labels = np.empty(f.shape[0], dtype=np.int32)
    _check(_dbscan(f.ctypes.data_as(_c_float_p), f.shape[0], f.shape[1], eps, min_points,
                   labels.ctypes.data_as(ctypes.POINTER(ctypes.c_int32))))
    return labels
