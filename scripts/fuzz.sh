#!/usr/bin/env bash
# Fuzz one target for a while: scripts/fuzz.sh TARGET SECONDS [extra libFuzzer flags]
# TARGET is weights, frame_bundle or scene_json (fuzz/fuzz_targets/). Needs cargo-fuzz
# (`cargo install cargo-fuzz`) and a nightly toolchain for the sanitizer flags; without one, set
# FUZZ_TOOLCHAIN=stable and it runs the stable compiler with RUSTC_BOOTSTRAP=1.
# New corpus inputs go to fuzz/corpus/TARGET (not committed); the committed seeds in
# fuzz/seeds/TARGET are read too. An empty fuzz/corpus/TARGET starts from the corpus kept from the
# earlier runs, fuzz/corpora/TARGET.tar.gz (minimised with `cargo fuzz cmin`; docs/fuzzing.md). A crash is written to fuzz/artifacts/TARGET/; replay it with
# `cargo +nightly fuzz run TARGET FILE`, then add it to tests/fuzz_cases/TARGET/ (docs/fuzzing.md).
set -euo pipefail
cd "$(dirname "$0")/.."
target="${1:?usage: scripts/fuzz.sh TARGET SECONDS [libFuzzer flags]}"
seconds="${2:?usage: scripts/fuzz.sh TARGET SECONDS [libFuzzer flags]}"
shift 2
[ -f "fuzz/fuzz_targets/$target.rs" ] || { echo "fuzz.sh: no target $target (see fuzz/fuzz_targets/)" >&2; exit 2; }
toolchain="${FUZZ_TOOLCHAIN:-nightly}"
if [ "$toolchain" = stable ]; then export RUSTC_BOOTSTRAP=1; fi
root="$(pwd)"
mkdir -p "fuzz/corpus/$target"
if [ -z "$(ls -A "fuzz/corpus/$target")" ] && [ -f "fuzz/corpora/$target.tar.gz" ]; then
    tar -C fuzz/corpus -xzf "fuzz/corpora/$target.tar.gz"
fi
# -max_len 64 KiB: room for headers of dozens of tensors and whole small files; longer inputs only
#   slow mutation down (a complete model or frame bundle is 140 MB / 17.7 MB and cannot be fuzzed).
# -rss_limit_mb 1024 (also the per-allocation limit): inputs are <= 64 KiB, so needing anywhere
#   near 1 GB means an allocation sized from a header field, which is the bug to catch.
# -timeout 10 s per input: a parse takes microseconds; seconds means a hang.
exec nice -n 15 cargo "+$toolchain" fuzz run "$target" -a --codegen-units 16 \
    "$root/fuzz/corpus/$target" "$root/fuzz/seeds/$target" -- \
    -dict="$root/fuzz/dicts/$target.dict" -max_len=65536 -rss_limit_mb=1024 -timeout=10 \
    -max_total_time="$seconds" -print_final_stats=1 "$@"
