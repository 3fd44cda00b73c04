#!/usr/bin/env bash
# Reproduce docs/results.md: fresh Sim4D test and rare splits (seeds the model never saw), every
# method through the same predict/eval path, the oracle study and the β sweep.
# usage: scripts/results.sh [WEIGHTS] [WORKDIR]   (defaults: models/osis-default.safetensors, target/results)
set -euo pipefail
cd "$(dirname "$0")/.."
weights=${1:-models/osis-default.safetensors}
work=${2:-target/results}
cargo build --release -p osis-cli >/dev/null
osis=$(bash scripts/target-dir.sh)/release/osis
range=40   # the default model covers ±40 m: points beyond are void for every method
mkdir -p "$work"
for split in test rare; do
    seed=$([ "$split" = test ] && echo 202 || echo 303)
    [ -d "$work/$split" ] || "$osis" sim --split "$split" --seed "$seed" --sequences 4 --sweeps 15 --out "$work/$split"
    for method in osis bottomup euclid; do
        args=(--dataset "$work/$split" --method "$method" --out "$work/pred/$split-$method")
        [ "$method" = euclid ] || args+=(--weights "$weights")
        "$osis" predict "${args[@]}"
        "$osis" eval --dataset "$work/$split" --predictions "$work/pred/$split-$method" --range "$range" --method "$method" | tee "$work/$split-$method.txt"
    done
done
for method in oracle-points oracle-embedding oracle-both; do
    "$osis" predict --dataset "$work/test" --weights "$weights" --method "$method" --out "$work/pred/test-$method"
    "$osis" eval --dataset "$work/test" --predictions "$work/pred/test-$method" --range "$range" --method "$method" --json >"$work/test-$method.json"
done
for beta in 0.0 0.25 0.5 0.75 1.0; do
    "$osis" predict --dataset "$work/test" --weights "$weights" --method osis --beta "$beta" --out "$work/pred/test-beta-$beta"
    "$osis" eval --dataset "$work/test" --predictions "$work/pred/test-beta-$beta" --range "$range" --json >"$work/test-beta-$beta.json"
done
python3 - "$work" <<'PY'
import json, sys
w = sys.argv[1]
print("oracle study (test):")
for m in ("oracle-points", "oracle-embedding", "oracle-both"):
    j = json.load(open(f"{w}/test-{m}.json"))
    print(f"  {m:<18} UQ {j['unknown_UQ']:.1f}  RQ {j['unknown_RQ']:.1f}  SQ {j['unknown_SQ']:.1f}")
print("beta sweep (test):")
betas = ("0.0", "0.25", "0.5", "0.75", "1.0")
uq = []
for b in betas:
    j = json.load(open(f"{w}/test-beta-{b}.json"))
    uq.append(j["unknown_UQ"])
    print(f"  beta {b:<5} UQ {j['unknown_UQ']:.1f}  RQ {j['unknown_RQ']:.1f}  SQ {j['unknown_SQ']:.1f}")
# The β plot: UQ against β, as an SVG with its axes labelled.
W, H, M = 480, 300, 50
top = max(10.0, (max(uq) // 10 + 1) * 10)
px = lambda b: M + float(b) * (W - 2 * M)
py = lambda u: H - M - u / top * (H - 2 * M)
pts = " ".join(f"{px(b):.1f},{py(u):.1f}" for b, u in zip(betas, uq))
grid = "".join(f'<line x1="{M}" y1="{py(v):.1f}" x2="{W-M}" y2="{py(v):.1f}" stroke="#ddd"/><text x="{M-8}" y="{py(v)+4:.1f}" text-anchor="end" font-size="11">{v:.0f}</text>' for v in range(0, int(top) + 1, max(1, int(top) // 5)))
ticks = "".join(f'<text x="{px(b):.1f}" y="{H-M+16}" text-anchor="middle" font-size="11">{b}</text>' for b in betas)
dots = "".join(f'<circle cx="{px(b):.1f}" cy="{py(u):.1f}" r="3" fill="#1f77b4"/>' for b, u in zip(betas, uq))
svg = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif">'
       f'<rect width="{W}" height="{H}" fill="white"/>{grid}{ticks}'
       f'<polyline points="{pts}" fill="none" stroke="#1f77b4" stroke-width="2"/>{dots}'
       f'<text x="{W/2}" y="{H-10}" text-anchor="middle" font-size="12">β (weight of the 3D distance in eq. 2)</text>'
       f'<text x="14" y="{H/2}" text-anchor="middle" font-size="12" transform="rotate(-90 14 {H/2})">unknown UQ on Sim4D test (%)</text>'
       f'<text x="{W/2}" y="20" text-anchor="middle" font-size="13">OSIS: UQ against β</text></svg>')
open(f"{w}/beta-sweep.svg", "w").write(svg)
print(f"wrote {w}/beta-sweep.svg")
PY
