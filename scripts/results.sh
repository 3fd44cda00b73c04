#!/usr/bin/env bash
# Reproduce docs/results.md: fresh Sim4D test and rare splits (seeds the model never saw), every
# method through the same predict/eval path, the oracle study and the β sweep.
# usage: scripts/results.sh [WEIGHTS] [WORKDIR]   (defaults: models/osis-default.safetensors, target/results)
set -euo pipefail
cd "$(dirname "$0")/.."
weights=${1:-models/osis-default.safetensors}
work=${2:-target/results}
cargo build --release -p osis-cli >/dev/null
osis=target/release/osis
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
for b in ("0.0", "0.25", "0.5", "0.75", "1.0"):
    j = json.load(open(f"{w}/test-beta-{b}.json"))
    print(f"  beta {b:<5} UQ {j['unknown_UQ']:.1f}  thing PQ {j['thing_PQ']:.1f}")
PY
