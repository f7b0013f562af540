#!/usr/bin/env bash
# The main job on the bundled default input: set-up, build, run `ssr-gpu demo`.
# Until the end-to-end model lands (issue 7) the demo subcommand reports that plainly, so this
# script shows the adapter report instead.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    XDG_RUNTIME_DIR="$(mktemp -d)"; chmod 700 "$XDG_RUNTIME_DIR"; export XDG_RUNTIME_DIR
fi
cargo build --release --locked
./target/release/ssr-gpu info
./target/release/ssr-gpu demo "$@" || echo "(demo: see README 'What works today')"
