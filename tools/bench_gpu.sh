#!/usr/bin/env bash
# One prepared GPU benchmark (issue 8): on a machine with an NVIDIA GPU, Vulkan and PyTorch,
# build the release binary, run `ssr-gpu bench` (fp32, then --precision f16) and the PyTorch
# reference eagerly on the SAME synthetic weights and frames, and print one comparison. Fits in a
# few minutes.
#
#   bash tools/bench_gpu.sh [FRAMES]          # default 50 timed frames each
#
# Outputs go to ${OUT:-/tmp/ssr-bench}: ssr-gpu.json, ssr-gpu-f16.json, pytorch.json, summary.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES="${1:-50}"
OUT="${OUT:-/tmp/ssr-bench}"
mkdir -p "$OUT"
CASE="$OUT/case"

command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
# Datasheet peaks for the per-stage "floor" column (f32 non-tensor FLOP/s; f16 runs use the same
# f32 figure since their sums are f32 FMAs): override with PEAK_GFLOPS / PEAK_GBS.
GPU_NAME="$(head -1 "$OUT/gpu.txt" 2>/dev/null || true)"
case "$GPU_NAME" in
    *H200*) PEAKS=(--peak-gflops "${PEAK_GFLOPS:-67000}" --peak-gbs "${PEAK_GBS:-4800}") ;;
    *H100*PCIe*) PEAKS=(--peak-gflops "${PEAK_GFLOPS:-51000}" --peak-gbs "${PEAK_GBS:-2000}") ;;
    *H100*) PEAKS=(--peak-gflops "${PEAK_GFLOPS:-67000}" --peak-gbs "${PEAK_GBS:-3350}") ;;
    *) if [ -n "${PEAK_GFLOPS:-}" ]; then PEAKS=(--peak-gflops "$PEAK_GFLOPS" --peak-gbs "${PEAK_GBS:-0}"); else PEAKS=(); fi ;;
esac
cargo build --release --locked 2>&1 | tail -1
python3 tools/make_case.py --seed 7 --out "$CASE" --frames 2 >/dev/null

./target/release/ssr-gpu info | tee "$OUT/info.txt"
./target/release/ssr-gpu bench --weights "$CASE/weights.safetensors" \
    --tensors "$CASE/frame1.safetensors" "$CASE/frame2.safetensors" \
    --frames "$FRAMES" --warmup 5 "${PEAKS[@]}" --json "$OUT/ssr-gpu.json" | tee "$OUT/ssr-gpu.txt"
./target/release/ssr-gpu bench --precision f16 --weights "$CASE/weights.safetensors" \
    --tensors "$CASE/frame1.safetensors" "$CASE/frame2.safetensors" \
    --frames "$FRAMES" --warmup 5 "${PEAKS[@]}" --json "$OUT/ssr-gpu-f16.json" | tee "$OUT/ssr-gpu-f16.txt"
python3 tools/bench_reference.py --weights "$CASE/weights.safetensors" \
    --tensors "$CASE/frame1.safetensors" "$CASE/frame2.safetensors" \
    --device cuda --warmup 5 --frames "$FRAMES" --json "$OUT/pytorch.json" | tee "$OUT/pytorch.txt"

python3 - "$OUT" <<'PY' | tee "$OUT/summary.txt"
import json, sys
out = sys.argv[1]
g = json.load(open(f"{out}/ssr-gpu.json"))
h = json.load(open(f"{out}/ssr-gpu-f16.json"))
t = json.load(open(f"{out}/pytorch.json"))
print(f"device: {g['adapter']} ({g['backend']}) / torch {t['torch']} on {t['device']}")
print(f"{'':24} {'median ms':>10} {'p90 ms':>9} {'FPS':>8}")
print(f"{'ssr-gpu fp32':24} {g['median_ms']:>10.2f} {g['p90_ms']:>9.2f} {g['fps']:>8.1f}")
print(f"{'ssr-gpu f16':24} {h['median_ms']:>10.2f} {h['p90_ms']:>9.2f} {h['fps']:>8.1f}")
print(f"{'PyTorch eager fp32':24} {t['median_ms']:>10.2f} {t['p90_ms']:>9.2f} {t['fps']:>8.1f}")
print(f"speed-up vs PyTorch eager: fp32 {t['median_ms'] / g['median_ms']:.2f}x, f16 {t['median_ms'] / h['median_ms']:.2f}x")
print(f"{'stage':28} {'fp32 ms':>9} {'f16 ms':>9} {'floor ms':>9} {'fp32 %floor':>11}")
f16_ms = {r['stage']: r['median_ms'] for r in h['stages']}
for r in g['stages']:
    floor = r.get('floor_ms')
    pct = f"{100 * r['of_floor']:.1f}" if r.get('of_floor') is not None else "-"
    fl = f"{floor:.3f}" if floor is not None else "-"
    print(f"{r['stage']:28} {r['median_ms']:>9.3f} {f16_ms.get(r['stage'], float('nan')):>9.3f} {fl:>9} {pct:>11}")
PY
