#!/usr/bin/env bash
# OSIS against onnxruntime, scikit-learn and Open3D on this machine: builds OSIS, installs the
# peers from PyPI into target/peers-venv (once), runs benches/peers/peers.py. Arguments go to
# peers.py (--skip-paper, --only network|convs|dbscan, --threads N, --iterations N).
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release --quiet -p osis -p osis-cli
# Open3D's wheel links libusb (a Debian package).
if ! ldconfig -p | grep -q libusb-1.0.so.0; then
    sudo=$([ "$(id -u)" = 0 ] || echo sudo)
    $sudo apt-get install -y -qq libusb-1.0-0 || { $sudo apt-get update -qq && $sudo apt-get install -y -qq libusb-1.0-0; }
fi
venv=target/peers-venv
if [ ! -x "$venv/bin/python" ] || ! cmp -s benches/peers/requirements.txt "$venv/requirements.txt"; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r benches/peers/requirements.txt
    cp benches/peers/requirements.txt "$venv/requirements.txt"
fi
exec "$venv/bin/python" benches/peers/peers.py "$@"
