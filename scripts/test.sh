#!/usr/bin/env bash
# The whole test suite, from a fresh machine with the Rust toolchain, gcc and Debian's packages:
# formatting, lints with warnings as errors, every unit, integration and CLI test of the
# workspace (release build, so the full-size network tests run at real speed), then the C side
# (tests/c/run.sh: C/C++ builds, ASan + UBSan, Valgrind, pkg-config and CMake consumers, the
# Python binding, whose numpy and pytest come from PyPI into target/pyenv).
set -euo pipefail
cd "$(dirname "$0")/.."

command -v cargo >/dev/null || { echo "test: needs the Rust toolchain (cargo)" >&2; exit 1; }
for component in rustfmt clippy; do
    if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
        rustup component add "$component"
    fi
done

# Tools of the C side, from Debian's registry when missing (CI runs as root).
missing=""
for tool in cmake valgrind pkg-config g++; do
    command -v "$tool" >/dev/null || missing="$missing $tool"
done
if [ -n "$missing" ]; then
    echo "== installing from Debian:$missing"
    # shellcheck disable=SC2086
    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $missing
fi
python3 -m venv --help >/dev/null 2>&1 || { apt-get update -q && apt-get install -y -q python3-venv; }

[ -d ../shared/data/real ] || { echo "test: ../shared/data/real (the real sample sweeps) is missing" >&2; exit 1; }

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --release -- -D warnings
echo "== cargo doc -D warnings (the libraries' API docs, every link resolved)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --lib
echo "== cargo build (the library and the osis command, for the C side)"
cargo build --workspace --release
echo "== cargo test"
cargo test --workspace --release
echo "== C ABI, C++ wrapper, Python binding"
bash tests/c/run.sh
