"""An independent evaluator, written from ../shared/notes/evaluation-protocol.md alone (numpy),
to check `osis eval` on the same files.

usage: reference_eval.py DATASET PREDICTIONS MIN_POINTS [RANGE]  → prints one JSON object"""

import json
import sys
from pathlib import Path

import numpy as np


def main(dataset, predictions, min_points, rng=None):
    dataset, predictions = Path(dataset), Path(predictions)
    table = json.loads((dataset / "classes.json").read_text())
    group = {l["id"]: l["group"] for l in table["labels"]}
    unknown_id = table["unknown_label_id"]
    known = sorted(i for i, g in group.items() if g in ("thing", "stuff"))
    tp = {c: 0 for c in known}
    fp = dict(tp)
    fn = dict(tp)
    iou = {c: 0.0 for c in known}
    u_tp, u_fn, u_iou = 0, 0, 0.0
    for seq in sorted((dataset / "sequences").iterdir()):
        for lab in sorted((seq / "labels").glob("*.label")):
            gt = np.fromfile(lab, dtype=np.uint32)
            pr = np.fromfile(predictions / "sequences" / seq.name / "predictions" / lab.name, dtype=np.uint32)
            assert gt.shape == pr.shape
            if rng is not None:
                pts = np.fromfile(seq / "velodyne" / (lab.stem + ".bin"), dtype=np.float32).reshape(-1, 4)
                gt = np.where((np.abs(pts[:, 0]) < rng) & (np.abs(pts[:, 1]) < rng), gt, 0)
            gs, gi = gt & 0xFFFF, gt >> 16
            void = np.array([group.get(int(s), "void") == "void" for s in gs]) if len(gs) else np.zeros(0, bool)
            keep = ~void
            gt, pr, gs, gi = gt[keep], pr[keep], gs[keep], gi[keep]
            ps, pi = pr & 0xFFFF, pr >> 16
            for c in known:
                gm, pm = gs == c, ps == c
                g_ids, g_n = np.unique(gi[gm], return_counts=True)
                p_ids, p_n = np.unique(pi[pm], return_counts=True)
                g_size, p_size = dict(zip(g_ids.tolist(), g_n.tolist())), dict(zip(p_ids.tolist(), p_n.tolist()))
                both = gm & pm
                pairs, n = np.unique(np.stack([pi[both], gi[both]]), axis=1, return_counts=True) if both.any() else (np.zeros((2, 0), int), [])
                mg, mp = set(), set()
                for (p, g), k in zip(pairs.T.tolist(), list(n)):
                    v = k / (g_size[g] + p_size[p] - k)
                    if v > 0.5:
                        tp[c] += 1
                        iou[c] += v
                        mg.add(g)
                        mp.add(p)
                fn[c] += sum(1 for g, k in g_size.items() if g not in mg and k >= min_points)
                fp[c] += sum(1 for p, k in p_size.items() if p not in mp and k >= min_points)
            g_unk = np.array([group.get(int(s)) == "unknown" for s in gs]) & (gi > 0)
            p_unk = (ps == unknown_id) & (pi > 0)
            g_ids, g_n = np.unique(gt[g_unk], return_counts=True)
            p_ids, p_n = np.unique(pi[p_unk], return_counts=True)
            p_size = dict(zip(p_ids.tolist(), p_n.tolist()))
            for g, k in zip(g_ids.tolist(), g_n.tolist()):
                both = (gt == g) & p_unk
                best = 0.0
                if both.any():
                    ids, cnt = np.unique(pi[both], return_counts=True)
                    for p, m in zip(ids.tolist(), cnt.tolist()):
                        best = max(best, m / (k + p_size[p] - m))
                if best > 0.5:
                    u_tp += 1
                    u_iou += best
                elif k >= min_points:
                    u_fn += 1

    def pq(c):
        d = tp[c] + 0.5 * fp[c] + 0.5 * fn[c]
        sq = iou[c] / tp[c] if tp[c] else 0.0
        rq = tp[c] / d if d else 0.0
        return 100 * sq * rq, 100 * sq, 100 * rq

    out = {}
    for name, g in (("thing", "thing"), ("stuff", "stuff")):
        cls = [c for c in known if group[c] == g and tp[c] + fp[c] + fn[c] > 0]
        vals = np.array([pq(c) for c in cls]) if cls else np.zeros((1, 3))
        out[f"{name}_PQ"], out[f"{name}_SQ"], out[f"{name}_RQ"] = vals.mean(axis=0).tolist()
    sq = u_iou / u_tp if u_tp else 0.0
    rq = u_tp / (u_tp + u_fn) if u_tp + u_fn else 0.0
    out.update(unknown_UQ=100 * sq * rq, unknown_SQ=100 * sq, unknown_RQ=100 * rq)
    return out


if __name__ == "__main__":
    a = sys.argv
    print(json.dumps(main(a[1], a[2], int(a[3]), float(a[4]) if len(a) > 4 else None)))
