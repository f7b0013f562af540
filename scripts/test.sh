#!/usr/bin/env bash
# The test suite: set-up, then the Rust tests on the Vulkan adapter (software lavapipe on a machine
# without a GPU; the tests fail if another backend is picked) and the Python tools' tests.
#
#   bash scripts/test.sh          the default suite (what CI runs)
#   bash scripts/test.sh --full   also the checks kept out of it for CI's time limit (issue 27): the
#                                 SIGKILL/SIGINT resume test and the GPU run's dry run
#                                 (tests/bench_gpu_dry_run.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
full=0
for a in "$@"; do
    case "$a" in
        --full) full=1 ;;
        *) echo "test.sh: unknown option $a (use --full)" >&2; exit 2 ;;
    esac
done
# System packages first; then the release build (the engine's dependencies: most of the compiling)
# runs while setup.sh --python downloads the Python wheels, and the wheel's build that follows waits
# for it and reuses what it compiled.
bash scripts/setup.sh
cargo build --release --locked &
release_build=$!
bash scripts/setup.sh --python
wait "$release_build"
# The Python tools and every test that calls Python use the virtual environment setup.sh made.
export PYTHON="$(pwd)/.venv/bin/python"
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    XDG_RUNTIME_DIR="$(mktemp -d)"; chmod 700 "$XDG_RUNTIME_DIR"; export XDG_RUNTIME_DIR
fi
export SSR_GPU_BACKEND="${SSR_GPU_BACKEND:-vulkan}"
# Engines built by the tests keep their pipeline cache in a fresh directory, not in ~/.cache.
export SSR_GPU_CACHE_DIR="${SSR_GPU_CACHE_DIR:-$(mktemp -d)}"
# Command-line reference runs made once and shared by the test binaries of this run
# (tests/shared_runs.json): end_to_end.rs checks them against the goldens, the Python module's
# tests compare with them bit for bit. Fresh per run, so a reused run is always of this tree.
export SSR_GPU_SUITE_DIR="$(mktemp -d)"
export SSR_GPU_REQUIRE_BACKEND="${SSR_GPU_REQUIRE_BACKEND:-Vulkan}"
./target/release/ssr-gpu info
# The C++ embedding example against the release libssr_gpu.so and libssr_gpu.a, as README builds it
# (tests/capi.rs builds it again against the test build's library and runs it on frames).
make -C examples/c all static BUILD="$(mktemp -d)"
# --release: the tests link the dependencies the release build (and the wheel's build) compiled
# instead of compiling them all again in the dev profile, about 5 of CI's minutes (tests/README.md).
# --no-fail-fast: one failing test binary does not hide the results of the others.
cargo test --release --locked --no-fail-fast --no-run
# The Python tools' tests (CPU only: torch, OpenCV, the devkit; they run the release CLI built
# above) beside the Rust tests, whose lavapipe JIT compiles leave a core idle for minutes
# (tests/README.md); their output follows the Rust tests'.
tools_pid=
if [ -d tools/tests ]; then
    tools_log="$(mktemp)"
    (cd tools && "$PYTHON" -m pytest -q tests) > "$tools_log" 2>&1 &
    tools_pid=$!
fi
rust_rc=0
cargo test --release --locked --no-fail-fast || rust_rc=$?
tools_rc=0
if [ -n "$tools_pid" ]; then
    wait "$tools_pid" || tools_rc=$?
    echo "== the Python tools' tests (tools/tests), run beside the Rust tests:"
    cat "$tools_log"
fi
if [ "$rust_rc" != 0 ] || [ "$tools_rc" != 0 ]; then
    echo "test.sh: the Rust tests exited $rust_rc, the tools' tests $tools_rc" >&2
    exit 1
fi
# The main job (README's demo command, the bundled scene's 3 full frames with synthetic weights)
# ran in the tests above: tests/export_scene.rs runs `ssr-gpu demo` as scripts/demo.sh does and
# checks its JSON lines, bundles and pictures.
# A short benchmark run: the per-stage table must come out on this adapter (--frames 0: of the
# first frame alone, one full frame instead of two). With --full (marked slow:
# 4 full frames and the case), tools/bench_gpu.sh prepared here and run as on a GPU machine instead (a
# fresh copy, no cargo or pip), 1 frame each of ssr-gpu bench f32 and f16 with their per-stage tables.
if [ "$full" = 1 ]; then
    bash tests/bench_gpu_dry_run.sh
else
    ./target/release/ssr-gpu bench --frames 0
fi
# The benchmarks must build: compiled as tests in the release profile, whose dependencies (the
# dev-dependencies' too) cargo test built; `cargo bench --no-run` would compile them in the bench
# profile, a target directory of its own.
cargo test --release --locked --benches --no-run
# The Python module (installed into .venv by setup.sh) against the release CLI; run from the
# repository root, so that python/ssr_gpu (the sources, without the compiled part) is not imported.
"$PYTHON" -m pytest -q -p no:cacheprovider python/tests
if [ "$full" = 1 ]; then
    cargo test --release --locked --test resume -- --ignored
fi
