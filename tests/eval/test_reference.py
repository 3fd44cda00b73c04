"""`osis eval --json` and the independent numpy evaluator agree on the same prediction files.

EVAL_ROOT holds val/ (a Sim4D split) and one folder of predictions per method; OSIS is the
`osis` binary."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import reference_eval  # noqa: E402

ROOT = Path(os.environ["EVAL_ROOT"])
OSIS = os.environ["OSIS"]


def _perturbed():
    """Predictions made from the ground truth with errors of every kind: known things kept but
    some split in two, unknown instances as "unknown", points relabelled at random."""
    import numpy as np

    rng = np.random.default_rng(0)
    table = json.loads((ROOT / "val" / "classes.json").read_text())
    group = {l["id"]: l["group"] for l in table["labels"]}
    for lab in sorted((ROOT / "val" / "sequences").glob("*/labels/*.label")):
        gt = np.fromfile(lab, dtype=np.uint32)
        sem, inst = gt & 0xFFFF, gt >> 16
        g = np.array([group.get(int(x), "void") for x in sem])
        pred = np.where(np.isin(g, ["thing", "stuff"]), gt, 0).astype(np.uint32)
        unk = (g == "unknown") & (inst > 0)
        pred[unk] = 255 | (inst[unk] << 16)
        split = (inst % 3 == 0) & (rng.random(len(gt)) < 0.5) & (inst > 0)
        pred[split] = (pred[split] & 0xFFFF) | ((inst[split] + 1000) << 16)
        noise = rng.random(len(gt)) < 0.1
        pred[noise] = rng.choice(np.array([1, 2, 10, 255 | (7 << 16), 0], dtype=np.uint32), noise.sum())
        out = ROOT / "perturbed" / "sequences" / lab.parent.parent.name / "predictions"
        out.mkdir(parents=True, exist_ok=True)
        pred.tofile(out / lab.name)


if not (ROOT / "perturbed").exists():
    _perturbed()
KEYS = ["thing_PQ", "thing_SQ", "thing_RQ", "stuff_PQ", "stuff_SQ", "stuff_RQ", "unknown_UQ", "unknown_SQ", "unknown_RQ"]


@pytest.mark.parametrize("method", sorted(p.name for p in ROOT.iterdir() if p.name != "val"))
@pytest.mark.parametrize("min_points,rng", [(50, None), (1, 40.0)])
def test_same_numbers(method, min_points, rng):
    args = [OSIS, "eval", "--dataset", str(ROOT / "val"), "--predictions", str(ROOT / method), "--min-points", str(min_points), "--json"]
    if rng is not None:
        args += ["--range", str(rng)]
    ours = json.loads(subprocess.check_output(args))
    ref = reference_eval.main(ROOT / "val", ROOT / method, min_points, rng)
    for k in KEYS:
        # The table prints one decimal; require agreement far below that.
        assert abs(ours[k] - ref[k]) < 1e-6, (k, ours[k], ref[k])
    if method == "euclid":
        assert ours["unknown_UQ"] > 0, "the geometric baseline finds unknown objects"
    if method in ("oracle", "perturbed"):
        assert ours["thing_PQ"] > 50, "ground-truth known points score as known things"
