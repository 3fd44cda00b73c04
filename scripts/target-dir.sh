#!/usr/bin/env bash
# Print the directory cargo builds this workspace into, as an absolute path: target/ unless
# CARGO_TARGET_DIR or a cargo config says otherwise (a relative CARGO_TARGET_DIR is taken from
# the repository's root, where the scripts run cargo).
set -euo pipefail
cd "$(dirname "$0")/.."
dir=$(cargo metadata --format-version 1 --no-deps | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
[ -n "$dir" ] || { echo "target-dir: cargo metadata named no target directory" >&2; exit 1; }
echo "$dir"
