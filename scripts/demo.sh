#!/usr/bin/env bash
# The main job on the embedded defaults: build the `osis` command, then segment the bundled real
# LiDAR sweeps (KITTI HDL-64E and nuScenes 32-beam, from ../shared/data/real) with the shipped
# weights, printing the instance tables and writing .label files and BEV pictures to target/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."

command -v cargo >/dev/null || { echo "demo: needs the Rust toolchain (cargo)" >&2; exit 1; }
cargo build --release -p osis-cli
osis=$(bash scripts/target-dir.sh)/release/osis

data=${OSIS_DATA:-../shared/data/real}
out=target/demo
mkdir -p "$out"

weights=models/osis-default.safetensors
if [ ! -f "$weights" ]; then
    weights=$out/osis-init-default.safetensors
    echo "NOTE: no trained model is shipped yet (models/osis-default.safetensors is missing)."
    echo "      Using UNTRAINED weights from 'osis init --preset default --seed 0': the pipeline runs"
    echo "      end to end, but its classes and instances are meaningless until the model is trained."
    "$osis" init --preset default --seed 0 --out "$weights"
fi

for sweep in "$data"/kitti_000008.bin "$data"/nuscenes_lidar_top_1532402927647951.pcd.bin; do
    name=$(basename "$sweep" .bin)
    echo
    "$osis" segment --weights "$weights" --out-label "$out/$name.label" --out-png "$out/$name.png" "$sweep"
done
