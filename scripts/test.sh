#!/usr/bin/env bash
# The whole test suite, from a fresh machine with the Rust toolchain: formatting, lints with
# warnings as errors, then every unit, integration and CLI test of the workspace (release
# build, so the full-size network tests run at real speed).
set -euo pipefail
cd "$(dirname "$0")/.."

command -v cargo >/dev/null || { echo "test: needs the Rust toolchain (cargo)" >&2; exit 1; }
for component in rustfmt clippy; do
    if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
        rustup component add "$component"
    fi
done

[ -d ../shared/data/real ] || { echo "test: ../shared/data/real (the real sample sweeps) is missing" >&2; exit 1; }

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --release -- -D warnings
echo "== cargo test"
cargo test --workspace --release
