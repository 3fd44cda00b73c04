"""OSIS against its peers, side by side in one run on this machine.

* onnxruntime: the identical network, built here in ONNX from a safetensors file (batch-norm
  folded by this script, not by OSIS), checked output for output against OSIS on the same BEV
  input, then timed; and every convolution shape of the network, one ONNX Conv + Relu each.
* scikit-learn and Open3D: DBSCAN of the same 100k points with the same eps and min_points,
  labels compared with OSIS's.

OSIS's own numbers come from `osis bench` (run by this script). Both sides are timed in turn
`--rounds` times (OSIS, then the peer, then OSIS again, ...), and each side's best median over
the rounds counts: this machine changes speed from minute to minute, and one slow phase on one
side moved a ratio by a quarter. Prints one table of ratios and one JSON line. Run through
`benches/peers/run.sh`, which installs the peers from PyPI.
"""

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
# The release build of `osis`, wherever cargo builds (CARGO_TARGET_DIR or a cargo config).
TARGET = subprocess.run(["bash", str(ROOT / "scripts" / "target-dir.sh")], check=True, capture_output=True, text=True)
OSIS = Path(TARGET.stdout.strip()) / "release" / "osis"
BN_EPS = 1e-5


def run(cmd):
    out = subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True)
    return out.stdout


def json_lines(text):
    return [json.loads(l) for l in text.splitlines() if l.startswith("{")]


def read_safetensors(path):
    """Tensors (float32 numpy arrays) and metadata of a safetensors file, read by hand."""
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    data = raw[8 + n :]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            raise SystemExit(f"{path}: tensor {name} is {t['dtype']}, expected F32")
        a, b = t["data_offsets"]
        tensors[name] = np.frombuffer(data[a:b], dtype="<f4").reshape(t["shape"])
    return tensors, meta


class Graph:
    """The OSIS network as an ONNX graph, from the tensor names and the config alone."""

    def __init__(self, tensors):
        from onnx import helper, numpy_helper

        self.h, self.nh = helper, numpy_helper
        self.t = tensors
        self.nodes, self.inits = [], []
        self.count = 0

    def name(self, base):
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, base, array):
        n = self.name(base)
        self.inits.append(self.nh.from_array(np.ascontiguousarray(array, dtype=np.float32), n))
        return n

    def node(self, op, inputs, **attrs):
        out = self.name(op.lower())
        self.nodes.append(self.h.make_node(op, inputs, [out], **attrs))
        return out

    def conv(self, x, prefix, stride, relu, bn=True):
        if bn:
            w = self.t[f"{prefix}.conv.weight"]
            g, b = self.t[f"{prefix}.bn.weight"], self.t[f"{prefix}.bn.bias"]
            m, v = self.t[f"{prefix}.bn.running_mean"], self.t[f"{prefix}.bn.running_var"]
            scale = g / np.sqrt(v + BN_EPS)
            w, bias = w * scale[:, None, None, None], b - m * scale
        else:
            w, bias = self.t[f"{prefix}.weight"], self.t[f"{prefix}.bias"]
        k = w.shape[2]
        y = self.node(
            "Conv",
            [x, self.const(prefix + ".w", w), self.const(prefix + ".b", bias)],
            kernel_shape=[k, k],
            strides=[stride, stride],
            pads=[k // 2] * 4,
        )
        return self.node("Relu", [y]) if relu else y

    def resblock(self, x, prefix, stride):
        y = self.conv(x, prefix + ".a", stride, True)
        y = self.conv(y, prefix + ".b", 1, False)
        skip = self.conv(x, prefix + ".skip", stride, False) if f"{prefix}.skip.conv.weight" in self.t else x
        return self.node("Relu", [self.node("Add", [y, skip])])

    def upsample(self, x):
        scales = self.const("scales", np.array([1, 1, 2, 2], dtype=np.float32))
        return self.node("Resize", [x, "", scales], mode="nearest")

    def build(self, cfg):
        from onnx import TensorProto

        b = cfg["backbone"]
        c_in = cfg["sweeps"] * cfg["z_bins"]
        H = round((cfg["roi"]["y"][1] - cfg["roi"]["y"][0]) / cfg["voxel_size"])
        W = round((cfg["roi"]["x"][1] - cfg["roi"]["x"][0]) / cfg["voxel_size"])
        x = self.conv("input", "backbone.stem", 2, True)
        scales = []
        for s, blocks in enumerate(b["stage_blocks"]):
            for i in range(blocks):
                x = self.resblock(x, f"backbone.stage{s}.{i}", 2 if i == 0 else 1)
            scales.append(x)
        fused = self.conv(scales[2], "backbone.lateral2", 1, False, bn=False)
        for s in (1, 0):
            lat = self.conv(scales[s], f"backbone.lateral{s}", 1, False, bn=False)
            fused = self.node("Add", [lat, self.upsample(fused)])
        outs = {}
        for head in ("det_head", "emb_head"):
            y = fused
            for i in range(b["head_layers"]):
                y = self.conv(y, f"{head}.layers.{i}", 1, True)
            if head == "det_head":
                outs["detection"] = self.conv(y, "det_head.out", 1, False, bn=False)
            else:
                outs["point"] = self.conv(y, "emb_head.point", 1, False, bn=False)
                outs["thing"] = self.conv(y, "emb_head.thing", 1, False, bn=False)
        pooled = self.node("Flatten", [self.node("GlobalAveragePool", [fused])])
        sw, sb = self.t["emb_head.stuff.weight"], self.t["emb_head.stuff.bias"]
        stuff = self.node("Gemm", [pooled, self.const("stuff.w", sw), self.const("stuff.b", sb)], transB=1)
        f1 = cfg["embedding_dim"] + 1
        shape = self.nh.from_array(np.array([1, sw.shape[0] // f1, f1], dtype=np.int64), "stuff_shape")
        self.inits.append(shape)
        outs["stuff"] = self.node("Reshape", [stuff, "stuff_shape"])
        outputs = []
        for name, node in outs.items():
            self.nodes.append(self.h.make_node("Identity", [node], [name]))
            outputs.append(self.h.make_tensor_value_info(name, TensorProto.FLOAT, None))
        graph = self.h.make_graph(
            self.nodes,
            "osis",
            [self.h.make_tensor_value_info("input", TensorProto.FLOAT, [1, c_in, H, W])],
            outputs,
            self.inits,
        )
        return self.h.make_model(graph, opset_imports=[self.h.make_opsetid("", 17)]), (1, c_in, H, W)


def session(model_bytes, threads):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])


def bound(sess, inputs, outputs):
    """A call of `sess` on buffers bound once (IO binding): ORT reads the inputs in place and
    writes into the same output buffers every call, as OSIS's workspace does."""
    import onnxruntime as ort

    io = sess.io_binding()
    keep = []
    for name, value in inputs.items():
        v = ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(value))
        keep.append(v)
        io.bind_ortvalue_input(name, v)
    for name, shape in outputs.items():
        v = ort.OrtValue.ortvalue_from_shape_and_type(list(shape), np.float32)
        keep.append(v)
        io.bind_ortvalue_output(name, v)

    def call():
        sess.run_with_iobinding(io)
        return keep

    return call


def ort_ms(sess, inputs, outputs, iterations):
    """ORT's median time, the faster of a plain `run` (new outputs each call) and of IO binding
    (outputs written in place): binding took `paper`'s 128 -> 512 layer (a 128 MB output) from
    134 to 115 ms, but was slower on some small layers."""
    plain = median_ms(lambda: sess.run(None, inputs), iterations)
    return min(plain, median_ms(bound(sess, inputs, outputs), iterations))


def median_ms(f, iterations):
    f()
    times = []
    for _ in range(iterations):
        t = time.perf_counter()
        f()
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def network(label, weights, bench_args, iterations, threads, rounds, work):
    """ORT vs OSIS on the whole network; returns a result row."""
    tensors, meta = read_safetensors(weights)
    cfg = json.loads(meta["osis.config"])
    model, shape = Graph(tensors).build(cfg)
    dump = work / f"dump-{label}"

    def ours(*extra):
        cmd = [OSIS, "bench", *bench_args, "--iterations", iterations, "--threads", threads, *extra]
        return json_lines(run(cmd))[0]["network_ms"]

    ours_ms = [ours("--dump", dump)]
    x = np.fromfile(dump / "input.f32", dtype="<f4").reshape(shape)
    sess = session(model.SerializeToString(), threads)
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"input": x})))
    worst = 0.0
    for name, value in got.items():
        want = np.fromfile(dump / f"{name}.f32", dtype="<f4")
        if want.size != value.size:
            raise SystemExit(f"{label}: output {name} has {value.size} values in ONNX, {want.size} in OSIS")
        err = float(np.max(np.abs(value.ravel() - want)) / max(np.max(np.abs(want)), 1e-12))
        worst = max(worst, err)
    outputs = {n: v.shape for n, v in got.items()}
    peer_ms = [ort_ms(sess, {"input": x}, outputs, iterations)]
    for _ in range(rounds - 1):
        ours_ms.append(ours())
        peer_ms.append(ort_ms(sess, {"input": x}, outputs, iterations))
    return {
        "check": f"network {label}",
        "ours_ms": min(ours_ms),
        "peer": "onnxruntime",
        "peer_ms": min(peer_ms),
        "ratio": min(ours_ms) / min(peer_ms),
        "target": "ratio <= 1",
        "max_rel_diff": worst,
    }


def convs(preset, iterations, threads, rounds):
    """Every conv shape of a preset: OSIS (from `osis bench --convs`) against one ORT Conv+Relu."""
    from onnx import TensorProto, helper, numpy_helper

    def ours():
        cmd = [OSIS, "bench", "--preset", preset, "--convs", "--iterations", iterations, "--threads", threads]
        return json_lines(run(cmd))

    lines = ours()
    rng = np.random.default_rng(0)
    peers = []
    for line in lines:
        c = line["conv"]
        k, cin, cout = c["kernel"], c["cin"], c["cout"]
        w = rng.uniform(-1, 1, (cout, cin, k, k)).astype(np.float32)
        b = rng.uniform(-1, 1, cout).astype(np.float32)
        x = rng.uniform(-1, 1, (1, cin, c["h"], c["w"])).astype(np.float32)
        nodes = [
            helper.make_node("Conv", ["x", "w", "b"], ["y"], kernel_shape=[k, k], strides=[c["stride"]] * 2, pads=[c["pad"]] * 4),
            helper.make_node("Relu", ["y"], ["out"]),
        ]
        g = helper.make_graph(
            nodes,
            "conv",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(x.shape))],
            [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)],
            [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
        )
        model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
        p, s = c["pad"], c["stride"]
        out_shape = (1, cout, (c["h"] + 2 * p - k) // s + 1, (c["w"] + 2 * p - k) // s + 1)
        peers.append((model, x, out_shape))

    def peer(model, x, out_shape):
        # One session alive at a time, as with one network: a session's idle pool spins on
        # after a call and slowed the next session's layers (0.27 -> 0.41 ms on one of them).
        return ort_ms(session(model, threads), {"x": x}, {"out": out_shape}, iterations)

    ours_ms = [[line["ours_ms"]] for line in lines]
    peer_ms = [[peer(*p)] for p in peers]
    for _ in range(rounds - 1):
        again = ours()
        if [l["conv"] for l in again] != [l["conv"] for l in lines]:
            raise SystemExit(f"osis bench --convs listed other shapes in a later round ({preset})")
        for mine, line in zip(ours_ms, again):
            mine.append(line["ours_ms"])
        for theirs, p in zip(peer_ms, peers):
            theirs.append(peer(*p))
    rows = []
    for line, mine, theirs in zip(lines, ours_ms, peer_ms):
        c = line["conv"]
        rows.append(
            {
                "check": f"conv {preset} {c['cin']}->{c['cout']} {c['kernel']}x{c['kernel']} s{c['stride']} @{c['h']}x{c['w']}",
                "ours_ms": min(mine),
                "peer": "onnxruntime",
                "peer_ms": min(theirs),
                "ratio": min(mine) / min(theirs),
                "target": "ratio <= 1",
            }
        )
    return rows


def sim_points(work, n):
    """The first n returns of a Sim4D test sweep (x, y, z)."""
    out = work / "sim"
    if not (out / "sequences").exists():
        run([OSIS, "sim", "--split", "test", "--seed", 5, "--sequences", 1, "--sweeps", 1, "--out", out])
    pts = np.fromfile(out / "sequences" / "00" / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)[:, :3]
    if len(pts) < n:
        raise SystemExit(f"the sweep has {len(pts)} points, fewer than {n}")
    return np.ascontiguousarray(pts[:n])


def same_partition(a, b):
    """Number of points whose label differs after matching clusters one to one (noise = noise)."""
    pairs = {}
    for x, y in zip(a.tolist(), b.tolist()):
        pairs[(x, y)] = pairs.get((x, y), 0) + 1
    best = {}
    for (x, y), c in pairs.items():
        if x not in best or c > pairs[(x, best[x])]:
            best[x] = y
    agree = sum(c for (x, y), c in pairs.items() if best[x] == y and (x == -1) == (y == -1))
    return len(a) - agree


def dbscan(work, n, eps, min_points, iterations, threads, rounds):
    sys.path.insert(0, str(ROOT / "bindings" / "python"))
    import osis
    import open3d as o3d
    from sklearn.cluster import DBSCAN

    pts = sim_points(work, n)
    ours = osis.dbscan(pts, eps, min_points)
    sk = DBSCAN(eps=eps, min_samples=min_points, n_jobs=threads)
    sk_labels = sk.fit(pts).labels_
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    ours_ms, sk_ms, o3_ms = float("inf"), float("inf"), float("inf")
    for _ in range(rounds):
        ours_ms = min(ours_ms, median_ms(lambda: osis.dbscan(pts, eps, min_points), iterations))
        sk_ms = min(sk_ms, median_ms(lambda: sk.fit(pts), max(1, iterations // 3)))
        o3_ms = min(o3_ms, median_ms(lambda: pcd.cluster_dbscan(eps, min_points), max(1, iterations // 3)))
    o3_labels = np.asarray(pcd.cluster_dbscan(eps, min_points))
    clusters = int(ours.max()) + 1
    return [
        {
            "check": f"dbscan {n} pts eps {eps} min {min_points} ({clusters} clusters)",
            "ours_ms": ours_ms,
            "peer": "scikit-learn",
            "peer_ms": sk_ms,
            "ratio": ours_ms / sk_ms,
            "target": "ratio <= 0.1",
            "labels_identical": bool(np.array_equal(ours, sk_labels)),
        },
        {
            "check": f"dbscan {n} pts eps {eps} min {min_points} ({clusters} clusters)",
            "ours_ms": ours_ms,
            "peer": "open3d",
            "peer_ms": o3_ms,
            "ratio": ours_ms / o3_ms,
            "target": "ratio <= 0.333",
            "points_in_other_clusters": same_partition(ours, o3_labels),
        },
    ]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--rounds", type=int, default=3, help="times each side is timed, in turn; the best median counts")
    p.add_argument("--weights", default=str(ROOT / "models" / "osis-default.safetensors"))
    p.add_argument("--skip-paper", action="store_true", help="leave out the paper preset (minutes)")
    p.add_argument("--only", choices=["network", "convs", "dbscan"], action="append")
    args = p.parse_args()
    if args.rounds < 1:
        p.error("--rounds must be at least 1")
    only = set(args.only or ["network", "convs", "dbscan"])
    rows = []
    with tempfile.TemporaryDirectory(prefix="osis-peers-") as tmp:
        work = Path(tmp)
        if "network" in only:
            rows.append(network("default", args.weights, ["--weights", args.weights], args.iterations, args.threads, args.rounds, work))
            if not args.skip_paper:
                paper = work / "paper.safetensors"
                run([OSIS, "init", "--preset", "paper", "--seed", 0, "--out", paper])
                rows.append(network("paper", paper, ["--weights", paper], 3, args.threads, args.rounds, work))
        if "convs" in only:
            rows += convs("default", args.iterations, args.threads, args.rounds)
            if not args.skip_paper:
                rows += convs("paper", 2, args.threads, args.rounds)
        if "dbscan" in only:
            rows += dbscan(work, 100_000, 0.5, 5, args.iterations, args.threads, args.rounds)
    w = max(len(r["check"]) for r in rows)
    print(f"{'check':<{w}}  {'ours ms':>10}  {'peer':<12} {'peer ms':>10}  {'ours/peer':>9}  {'target':<14} notes")
    for r in rows:
        notes = ", ".join(
            f"{k} {v:.2e}" if isinstance(v, float) else f"{k} {v}"
            for k, v in r.items()
            if k not in ("check", "ours_ms", "peer", "peer_ms", "ratio", "target")
        )
        print(
            f"{r['check']:<{w}}  {r['ours_ms']:>10.2f}  {r['peer']:<12} {r['peer_ms']:>10.2f}  "
            f"{r['ratio']:>9.3f}  {r['target']:<14} {notes}"
        )
    print(f"({args.threads} threads for OSIS and every peer; the best of {args.rounds} rounds' median milliseconds)")
    print(json.dumps({"threads": args.threads, "rows": rows}))
    bad = [r["check"] for r in rows if r.get("max_rel_diff", 0) > 1e-3]
    bad += [r["check"] for r in rows if r.get("labels_identical") is False]
    if bad:
        raise SystemExit(f"outputs differ from the peer's: {bad}")


if __name__ == "__main__":
    main()
