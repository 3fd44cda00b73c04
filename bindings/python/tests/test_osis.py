"""The Python binding against the real library: arrays in and out, errors with codes."""

import os
from pathlib import Path

import numpy as np
import pytest

import osis

REAL = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "real"
WEIGHTS = os.environ["OSIS_TEST_WEIGHTS"]  # a tiny-preset file from `osis init`


def kitti():
    return np.fromfile(REAL / "kitti_000008.bin", dtype=np.float32).reshape(-1, 4)


def test_segment_returns_one_label_per_point():
    engine = osis.Engine(WEIGHTS)
    pts = kitti()
    engine.push_sweep(pts, timestamp_ns=0)
    r = engine.segment()
    assert r.class_ids.shape == (len(pts),) and r.class_ids.dtype == np.int32
    assert r.instance_ids.shape == (len(pts),) and r.instance_ids.dtype == np.uint32
    inside = (np.abs(pts[:, 0]) < 16) & (np.abs(pts[:, 1]) < 16) & (pts[:, 2] >= -2.5) & (pts[:, 2] < 1.5)
    assert ((r.class_ids != osis.CLASS_IGNORED) == inside).all()
    for inst in r.instances:
        assert (r.instance_ids == inst.id).sum() == inst.num_points
    assert r.timings["total_ms"] > 0
    assert engine.class_names == ["vehicle", "pedestrian", "motorbike", "road"]


def test_history_with_poses_and_shared_model():
    model = osis.Model(WEIGHTS)
    a, b = osis.Engine(model=model), osis.Engine(model=model)
    pts = kitti()
    pose = np.eye(4)
    for t in range(3):
        pose[0, 3] = 0.8 * t
        a.push_sweep(pts, timestamp_ns=t * 100_000_000, sensor_to_world=pose)
        b.push_sweep(pts, timestamp_ns=t * 100_000_000, sensor_to_world=pose)
    assert a.num_sweeps == 2  # the tiny preset keeps T = 2
    np.testing.assert_array_equal(a.segment().class_ids, b.segment().class_ids)


def test_bad_input_raises_with_code_and_engine_survives():
    engine = osis.Engine(WEIGHTS)
    pts = kitti()
    with pytest.raises(osis.OsisError) as e:
        engine.segment()
    assert e.value.name == "OSIS_ERR_NO_SWEEP"
    engine.push_sweep(pts, timestamp_ns=10)
    with pytest.raises(osis.OsisError) as e:
        engine.push_sweep(pts, timestamp_ns=10)
    assert e.value.name == "OSIS_ERR_BAD_SWEEP" and "strictly increase" in e.value.message
    with pytest.raises(osis.OsisError) as e:
        engine.push_sweep(pts[:, :2], timestamp_ns=20)
    assert "at least 3" in e.value.message
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(osis.OsisError) as e:
        engine.push_sweep(pts, timestamp_ns=20, sensor_to_world=shear)
    assert "orthonormal" in e.value.message
    assert engine.num_sweeps == 1
    assert len(engine.segment().class_ids) == len(pts)
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, beta=3.0)
    assert e.value.name == "OSIS_ERR_INVALID_ARGUMENT" and "beta" in e.value.message
    with pytest.raises(TypeError):
        osis.Engine(WEIGHTS, no_such_option=1)
    # The gates: a tiny model has no ground gate to set a height for; off is accepted.
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, ground_height=0.1)
    assert "ground_height" in e.value.message
    osis.Engine(WEIGHTS, ground_height=float("inf"), thing_box_margin=float("inf"))
    # The ground removal: a height, or 0 for none; an infinite one is refused by name.
    osis.Engine(WEIGHTS, ground_removal=0.25)
    osis.Engine(WEIGHTS, ground_removal=0.0)
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, ground_removal=float("inf"))
    assert "ground_removal" in e.value.message
    # The noise attach: a radius, or 0 for none; an infinite one is refused by name.
    osis.Engine(WEIGHTS, noise_attach=0.15)
    osis.Engine(WEIGHTS, noise_attach=0.0)
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, noise_attach=float("inf"))
    assert "noise_attach" in e.value.message
    # The thing clearance is the ground gate's: refused on a model without one; 0 is none.
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, thing_clearance=0.05)
    assert "thing_clearance" in e.value.message
    osis.Engine(WEIGHTS, thing_clearance=0.0)
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, unknown_clearance=0.02)
    assert "unknown_clearance" in e.value.message
    osis.Engine(WEIGHTS, unknown_clearance=0.0)
    # The fragment absorption: a tiny model has none, so a ratio needs a gap; off is accepted.
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, absorb_ratio=0.3)
    assert "absorb_gap" in e.value.message
    osis.Engine(WEIGHTS, absorb_ratio=0.3, absorb_gap=0.3)
    osis.Engine(WEIGHTS, absorb_ratio=float("inf"))
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, absorb_ratio=0.3, absorb_gap=0.0)
    assert "max_gap" in e.value.message
    with pytest.raises(osis.OsisError) as e:
        osis.Engine(WEIGHTS, absorb_contact=0.1)
    assert "absorb_contact" in e.value.message
    with pytest.raises(osis.OsisError) as e:
        osis.Model(data=b"not a weights file at all")
    assert e.value.name == "OSIS_ERR_BAD_WEIGHTS"


def test_the_options_struct_is_the_librarys():
    o = osis._default_options()
    assert o.struct_size == osis.ctypes.sizeof(osis._Options)
    assert (o.thing_box_margin, o.ground_height, o.ground_removal, o.thing_clearance,
            o.unknown_clearance, o.absorb_ratio, o.absorb_gap, o.absorb_contact,
            o.noise_attach) == (-1.0,) * 9


def test_dbscan_matches_a_numpy_reference():
    rng = np.random.default_rng(0)
    f = np.concatenate([rng.normal(c, 0.05, size=(60, 3)) for c in (0.0, 1.0, 2.0)]
                       + [rng.uniform(-1, 3, size=(40, 3))]).astype(np.float32)
    eps, minp = 0.12, 5
    got = osis.dbscan(f, eps, minp)
    d2 = ((f[:, None, :] - f[None, :, :]) ** 2).sum(-1)
    nb = d2 <= np.float32(eps) ** 2
    core = nb.sum(1) >= minp
    want = np.full(len(f), -1)
    label = 0
    for i in range(len(f)):
        if want[i] != -1 or not core[i]:
            continue
        stack = [i]
        while stack:
            p = stack.pop()
            if want[p] != -1:
                continue
            want[p] = label
            if core[p]:
                stack.extend(np.flatnonzero(nb[p] & (want == -1)))
        label += 1
    np.testing.assert_array_equal(got, want)
    assert (got == -1).any() and got.max() >= 2


def test_version():
    assert osis.version().count(".") == 2
