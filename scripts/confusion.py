"""Where each ground-truth group's points went: the share of the points of known things,
known stuff, unknown objects and background that a prediction put on a known thing, on known
stuff or on U (unknown), within |x|, |y| < RANGE metres.

usage: python scripts/confusion.py DATASET PREDICTIONS [RANGE]   (numpy; e.g. the interpreter
of target/peers-venv, which benches/peers/run.sh installs)
"""
import glob
import json
import os
import sys

import numpy as np


def main():
    ds, pred = sys.argv[1], sys.argv[2]
    limit = float(sys.argv[3]) if len(sys.argv) > 3 else 40.0
    table = json.load(open(os.path.join(ds, "classes.json")))
    group = {c["id"]: c["group"] for c in table["labels"]}
    unknown_id = table["unknown_label_id"]
    gt_groups = ("thing", "stuff", "unknown", "background")
    counts = {g: {} for g in gt_groups}
    for lab in sorted(glob.glob(os.path.join(ds, "sequences", "*", "labels", "*.label"))):
        seq, name = lab.split(os.sep)[-3], os.path.basename(lab)
        gt = np.fromfile(lab, dtype=np.uint32) & 0xFFFF
        pr = np.fromfile(os.path.join(pred, "sequences", seq, "predictions", name), dtype=np.uint32) & 0xFFFF
        xyz = np.fromfile(lab.replace("labels", "velodyne")[: -len(".label")] + ".bin", dtype=np.float32)
        xyz = xyz.reshape(-1, 4)
        inside = (np.abs(xyz[:, 0]) < limit) & (np.abs(xyz[:, 1]) < limit)
        went = np.array(["U" if p == unknown_id else group.get(int(p), "other") for p in range(int(pr.max()) + 1)])
        for g in gt_groups:
            ids = [k for k, v in group.items() if v == g]
            sel = inside & np.isin(gt, ids)
            to, n = np.unique(went[pr[sel]], return_counts=True)
            for t, k in zip(to, n):
                counts[g][str(t)] = counts[g].get(str(t), 0) + int(k)
    for g in gt_groups:
        total = sum(counts[g].values())
        shares = ", ".join(f"{t} {100 * k / total:.1f} %" for t, k in sorted(counts[g].items()))
        print(f"{g:<11} {total:>9} points: {shares}")


if __name__ == "__main__":
    main()
