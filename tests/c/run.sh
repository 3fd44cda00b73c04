#!/usr/bin/env bash
# The C side of the suite, against `make install` in a temporary prefix: exported symbols and
# soname; the header as C99 and C++; the C examples and the C/C++ tests built with
# -Wall -Wextra -Wpedantic -Werror and run plainly, under AddressSanitizer + UBSan and under
# Valgrind; consumers built through pkg-config and through CMake (shared and static); the
# Python binding's pytest suite; Sim4D splits read back by numpy; `osis eval` checked against an
# independent numpy evaluator. Needs the release build of `osis` (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
prefix=$work/prefix
real=${OSIS_DATA:-$root/../shared/data/real}
kitti=$real/kitti_000008.bin
nus=$real/nuscenes_lidar_top_1532402927647951.pcd.bin
osis=$(bash scripts/target-dir.sh)/release/osis
passed=0
failed=0
ok() { echo "  ok: $*"; passed=$((passed + 1)); }
bad() { echo "  FAILED: $*"; failed=$((failed + 1)); }
run() { # run NAME CMD... : pass when the command exits 0, show its output otherwise
    local name=$1; shift
    if "$@" >"$work/out.txt" 2>&1; then ok "$name"; else bad "$name"; tail -n 40 "$work/out.txt"; fi
}

echo "== install into a temporary prefix"
make --no-print-directory install PREFIX="$prefix" >/dev/null
"$osis" init --preset tiny --seed 1 --out "$work/tiny.safetensors" >/dev/null
"$osis" init --preset default --seed 0 --out "$work/default.safetensors" >/dev/null
lib=$prefix/lib/libosis.so

echo "== shared library"
others=$(nm -D --defined-only "$lib" | awk '{print $3}' | grep -v '^osis_' || true)
if [ -z "$others" ]; then ok "exports only osis_* symbols"; else bad "exports non-osis symbols: $others"; fi
if readelf -d "$lib" | grep -q 'SONAME.*\[libosis\.so\.0\.1\]'; then ok "soname libosis.so.0.1"; else bad "soname"; fi

CFLAGS="-std=c99 -Wall -Wextra -Wpedantic -Werror -I$prefix/include"
CXXFLAGS="-std=c++17 -Wall -Wextra -Wpedantic -Werror -I$prefix/include"
LINK="-L$prefix/lib -Wl,-rpath,$prefix/lib -losis -lm -pthread"
SAN="-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g"

echo "== header"
run "osis.h compiles as C99" cc $CFLAGS -fsyntax-only -x c "$prefix/include/osis.h"
run "osis.h compiles as C++17" g++ $CXXFLAGS -fsyntax-only -x c++ "$prefix/include/osis.h"

echo "== build (plain and with ASan + UBSan)"
c_programs="examples_c/segment_file.c examples_c/multi_sweep.c examples_c/two_sessions.c tests/c/test_api.c"
for src in $c_programs; do
    name=$(basename "$src" .c)
    run "build $name" cc $CFLAGS "$src" -o "$work/$name" $LINK
    run "build $name (asan)" cc $CFLAGS $SAN "$src" -o "$work/$name.asan" $LINK
done
run "build test_wrapper" g++ $CXXFLAGS tests/cpp/test_wrapper.cpp -o "$work/test_wrapper" $LINK
run "build test_wrapper (asan)" g++ $CXXFLAGS $SAN tests/cpp/test_wrapper.cpp -o "$work/test_wrapper.asan" $LINK

printf '1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.8 0 1 0 0 0 0 1 0\n1 0 0 1.6 0 1 0 0 0 0 1 0\n' >"$work/poses.txt"
programs() { # SUFFIX WRAPPER... : run every program, optionally under a wrapper
    local sfx=$1; shift
    run "segment_file$sfx" "$@" "$work/segment_file$sfx" "$work/default.safetensors" "$kitti"
    run "multi_sweep$sfx" "$@" "$work/multi_sweep$sfx" "$work/default.safetensors" "$work/poses.txt" "$nus" "$nus" "$nus"
    run "two_sessions$sfx" "$@" "$work/two_sessions$sfx" "$work/tiny.safetensors" "$kitti"
    run "test_api$sfx" "$@" "$work/test_api$sfx" "$work/tiny.safetensors"
    run "test_wrapper$sfx" "$@" "$work/test_wrapper$sfx" "$work/tiny.safetensors" "$kitti"
}
echo "== run"
programs ""
"$work/test_api" "$work/tiny.safetensors" >"$work/api.txt" && echo "  test_api: $(tail -n 1 "$work/api.txt")"
echo "== run under AddressSanitizer + UBSan"
export ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
programs ".asan"
unset ASAN_OPTIONS UBSAN_OPTIONS

echo "== run under Valgrind (no errors, no definite leaks)"
vg="valgrind -q --error-exitcode=99 --leak-check=full --errors-for-leak-kinds=definite --show-leak-kinds=definite"
run "segment_file (valgrind)" $vg "$work/segment_file" "$work/tiny.safetensors" "$kitti"
run "multi_sweep (valgrind)" $vg "$work/multi_sweep" "$work/tiny.safetensors" "$work/poses.txt" "$nus" "$nus" "$nus"
run "two_sessions (valgrind)" $vg "$work/two_sessions" "$work/tiny.safetensors" "$kitti"
run "test_api (valgrind)" $vg "$work/test_api" "$work/tiny.safetensors"
run "test_wrapper (valgrind)" $vg "$work/test_wrapper" "$work/tiny.safetensors" "$kitti"

echo "== consumers of the installed package"
export PKG_CONFIG_PATH=$prefix/lib/pkgconfig
run "pkg-config --modversion" test "$(pkg-config --modversion osis)" = "$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -n 1)"
# shellcheck disable=SC2046
run "pkg-config shared build" cc -std=c99 -Wall -Werror examples_c/segment_file.c -o "$work/pc_shared" $(pkg-config --cflags --libs osis) -Wl,-rpath,"$prefix/lib"
run "pkg-config shared run" "$work/pc_shared" "$work/tiny.safetensors" "$kitti"
# shellcheck disable=SC2046
run "pkg-config static build" cc -std=c99 -Wall -Werror examples_c/segment_file.c -o "$work/pc_static" $(pkg-config --cflags osis) "$prefix/lib/libosis.a" $(pkg-config --libs-only-other --libs-only-l --static osis | sed 's/-losis//')
run "pkg-config static run" "$work/pc_static" "$work/tiny.safetensors" "$kitti"
if ldd "$work/pc_static" | grep -q libosis; then bad "static consumer links libosis.so"; else ok "static consumer has no libosis.so"; fi
run "cmake configure" cmake -S tests/c/consumer -B "$work/cmake" -DCMAKE_PREFIX_PATH="$prefix" -DOSIS_EXAMPLE="$root/examples_c/segment_file.c"
run "cmake build" cmake --build "$work/cmake"
run "cmake shared run" "$work/cmake/consumer_shared" "$work/tiny.safetensors" "$kitti"
run "cmake static run" "$work/cmake/consumer_static" "$work/tiny.safetensors" "$kitti"

echo "== Python binding"
venv=$root/target/pyenv
if [ ! -x "$venv/bin/pytest" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q numpy pytest
fi
run "pytest bindings/python" env OSIS_LIBRARY="$lib" OSIS_TEST_WEIGHTS="$work/tiny.safetensors" PYTHONPATH="$root/bindings/python" "$venv/bin/python" -m pytest -q bindings/python/tests

echo "== Sim4D read back by an independent reader (numpy)"
for split in train val rare; do
    run "osis sim --split $split" "$osis" sim --split "$split" --seed 7 --sequences 2 --sweeps 3 --out "$work/sim4d/$split"
done
run "pytest tests/sim" env SIM4D_ROOT="$work/sim4d" "$venv/bin/python" -m pytest -q tests/sim

echo "== osis eval against an independent evaluator (numpy)"
ev=$work/eval
run "osis sim (eval data)" "$osis" sim --split val --seed 11 --sequences 2 --sweeps 3 --out "$ev/val"
run "osis predict --method euclid" "$osis" predict --dataset "$ev/val" --method euclid --out "$ev/euclid"
run "osis predict --method osis" "$osis" predict --dataset "$ev/val" --weights "$work/default.safetensors" --out "$ev/osis"
run "osis predict --method bottomup" "$osis" predict --dataset "$ev/val" --weights "$work/default.safetensors" --method bottomup --out "$ev/bottomup"
run "osis predict --method oracle-both" "$osis" predict --dataset "$ev/val" --weights "$work/default.safetensors" --method oracle-both --out "$ev/oracle"
run "pytest tests/eval" env EVAL_ROOT="$ev" OSIS="$osis" "$venv/bin/python" -m pytest -q tests/eval

echo "c-side: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
