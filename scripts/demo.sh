#!/usr/bin/env bash
# The main job on the bundled default input: set-up, build, then `ssr-gpu demo` — the bundled
# 3-frame scene (assets/demo_scene) through the whole model, with synthetic weights unless
# `--weights FILE` is passed. Outputs (JSON lines, bundles, PNGs) go to out/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    XDG_RUNTIME_DIR="$(mktemp -d)"; chmod 700 "$XDG_RUNTIME_DIR"; export XDG_RUNTIME_DIR
fi
cargo build --release --locked
./target/release/ssr-gpu info
./target/release/ssr-gpu demo "$@"
