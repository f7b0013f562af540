#!/usr/bin/env bash
# The dry run of tools/bench_gpu.sh (issue 28), run by scripts/test.sh after its release build.
#
# `prepare` here, then `run` as the GPU machine runs it: in a fresh copy of the working tree (the
# tracked and untracked-not-ignored files, as the device tool sends them) plus the prepared
# folder, with an empty environment and a PATH without cargo, rustc, pip, apt or network tools, a
# python3 that refuses pip, lavapipe standing in for the GPU (found through a stand-in NVIDIA
# driver folder, so the ICD and library look-up runs), the loader .debs unpacked into a scratch
# root (this machine has libvulkan already), 1 frame per config. A lavapipe frame takes 10-70 s, and
# up to 6 min in a saturated window here, so the budget and the bench timeout are far above the GPU
# run's. An impossible precision (f64) first must fail alone: the f32 and f16 rows, the PyTorch row (no CUDA device here) and the
# summary must all come out. A second, 25-second run with no Python and no driver folder checks
# the other failure paths: a step killed at its timeout, one skipped for want of time, the
# built-in case when make-case fails, and the summary without Python.
#
#   bash tests/bench_gpu_dry_run.sh        # PYTHON: a python with torch, numpy, safetensors
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-$(pwd)/.venv/bin/python}"
[ -x "$PY" ] || { echo "FAIL: no python at $PY (set PYTHON)"; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
fails=0
check() { # check DESCRIPTION COMMAND...
    if "${@:2}" >/dev/null 2>&1; then echo "ok: $1"; else echo "FAIL: $1"; fails=$((fails + 1)); fi
}
t_start=$(date +%s)

# --- prepare, as on a development machine.
bash tools/bench_gpu.sh prepare | tee "$tmp/prepare.txt"
check "prepare prints the folder's size under 64 MiB" grep -E '^prepared folder: gpu-run, [0-9.]+ MiB' "$tmp/prepare.txt"
check "prepare prints the run command" grep -F 'bash tools/bench_gpu.sh run --prepared gpu-run' "$tmp/prepare.txt"
check "prepare prints the path to carry" grep -Fx 'carry: gpu-run' "$tmp/prepare.txt"
check "the binary is stripped (no debug info, no symbol table)" \
    bash -c '! objdump -h gpu-run/ssr-gpu | grep -E "\.(debug_(info|line|str|abbrev)|symtab)\b"'
check "BUILD_INFO says the glibc fits Ubuntu 24.04" grep -E '^glibc: .*: fits$' gpu-run/BUILD_INFO
debs=yes
if ! compgen -G 'gpu-run/debs/libvulkan1_*.deb' >/dev/null; then
    debs=no
    echo "WARNING: prepare fetched no loader .debs (no network?): the unpack step is checked for its error only"
fi

# --- a fresh copy of what travels, plus the prepared folder.
mkdir -p "$tmp/tree" "$tmp/bin" "$tmp/py" "$tmp/home" "$tmp/tmp" "$tmp/nvidia/share/vulkan/icd.d" "$tmp/nvidia/lib64"
git ls-files -z -co --exclude-standard | tar --null -T - --ignore-failed-read -cf - 2>/dev/null | tar -xf - -C "$tmp/tree"
cp -a gpu-run "$tmp/tree/"
check "the copy has no build output" test ! -e "$tmp/tree/target"

# PATH: this machine's tools but the Rust toolchain, pip, python, apt and network clients.
for d in /usr/local/sbin /usr/local/bin /usr/sbin /usr/bin /sbin /bin; do
    for f in "$d"/*; do
        n="$(basename "$f")"
        [[ "$n" =~ ^(cargo.*|rustc|rustdoc|rustup|rust-.*|rustfmt|clippy.*|pip.*|python.*|apt|apt-.*|curl|wget|nvidia-smi)$ ]] && continue
        [ -x "$f" ] && [ ! -e "$tmp/bin/$n" ] && ln -s "$f" "$tmp/bin/$n"
    done
done
cat >"$tmp/py/python3" <<EOF
#!/bin/bash
# The GPU machine's python3: torch, numpy and safetensors, and no pip that could fetch anything.
for a in "\$@"; do case "\$a" in pip | ensurepip) echo "pip: not available on the GPU machine" >&2; exit 1 ;; esac; done
exec "$PY" "\$@"
EOF
chmod +x "$tmp/py/python3"
check "no cargo on the run's PATH" bash -c "! PATH='$tmp/bin' command -v cargo"
check "no rustc on the run's PATH" bash -c "! PATH='$tmp/bin' command -v rustc"
check "no pip on the run's PATH" bash -c "! PATH='$tmp/bin' command -v pip"
check "the run's python3 refuses pip" bash -c "! '$tmp/py/python3' -m pip --version"

# A stand-in driver folder laid out as /usr/local/nvidia: the ICD json names its library without a
# path, and the library (lavapipe's, under another name) lies in lib64, where ld.so does not look.
lvp_json="$(find /usr/share/vulkan/icd.d /etc/vulkan/icd.d -name 'lvp_icd*.json' 2>/dev/null | head -1 || true)"
[ -n "$lvp_json" ] || { echo "FAIL: no lavapipe ICD on this machine"; exit 1; }
lvp_lib="$(sed -n 's/.*"library_path"[[:space:]]*:[[:space:]]*"\([^"]*\)".*/\1/p' "$lvp_json")"
ln -s "$lvp_lib" "$tmp/nvidia/lib64/libssr_dryrun_icd.so"
sed 's|"library_path"[[:space:]]*:[[:space:]]*"[^"]*"|"library_path": "libssr_dryrun_icd.so"|' "$lvp_json" \
    >"$tmp/nvidia/share/vulkan/icd.d/nvidia_icd.json"

# --- the run, as there (an empty environment: nothing from this shell leaks in).
run_env=(env -i HOME="$tmp/home" PATH="$tmp/bin" TMPDIR="$tmp/tmp" LANG=C.UTF-8)
t0=$(date +%s)
set +e
(cd "$tmp/tree" && "${run_env[@]}" OUT="$tmp/out" bash tools/bench_gpu.sh run --frames 1 --warmup 0 \
    --python "$tmp/py/python3" --precisions f64,f32,f16 --unpack-root "$tmp/root" --force-unpack \
    --nvidia-root "$tmp/nvidia" --budget 3600 --bench-timeout 1500) >"$tmp/run.txt" 2>&1
rc=$?
set -e
t_run=$(($(date +%s) - t0))
cat "$tmp/run.txt"
S="$tmp/out/summary.md"
check "run exits 1: some steps failed (f64, nvidia-smi, CUDA)" test "$rc" = 1
check "the summary is printed last" bash -c "tail -n 5 '$tmp/run.txt' | grep -q 'steps ok; not ok:'"
check "summary row: engine f32 with numbers" grep -E '^\| engine f32 \| ok \| [0-9.]+ \| [0-9.]+ \|' "$S"
check "summary row: engine f16 with numbers" grep -E '^\| engine f16 \| ok \| [0-9.]+ \| [0-9.]+ \|' "$S"
check "summary row: engine f64 failed and says why" grep -E "^\| engine f64 \| failed \(exit 2\): .*invalid value 'f64'" "$S"
check "summary row: PyTorch cuda missing a CUDA device (or measured)" \
    grep -E '^\| PyTorch cuda [^|]*\| (missing: no CUDA device[^|]*|ok) \|' "$S"
check "summary: per-stage table with f32 and f16 columns" grep -E '^\| stage \| GFLOP \| f32 ms \| f16 ms \|' "$S"
check "summary: a backbone stage row" grep -E '^\| backbone\.[a-z0-9]+ \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \|' "$S"
check "summary: the CPU-rasteriser warning" grep -F 'WARNING: the engine ran on a CPU rasteriser' "$S"
check "summary: the build's commit" grep -E '^- build commit: [0-9a-f]{40}' "$S"
check "step nvidia-smi failed as absent" grep -E '^nvidia-smi	failed \(exit 1\)	[0-9]+	error: nvidia-smi not found' "$tmp/out/steps.tsv"
check "step vulkan-driver pointed the loader at the stand-in ICD" grep -Fx "VK_DRIVER_FILES=$tmp/nvidia/share/vulkan/icd.d/nvidia_icd.json" "$tmp/out/run.log"
check "step vulkan-driver made its library findable" grep -F "LD_LIBRARY_PATH=$tmp/nvidia/lib64 (for libssr_dryrun_icd.so)" "$tmp/out/run.log"
for s in python info info-json make-case bench-f32 bench-f16 vulkan-driver; do
    check "step $s ok" grep -E "^$s	ok	" "$tmp/out/steps.tsv"
done
check "info.json: the engine ran through the stand-in ICD on lavapipe" \
    "$PY" -c "import json,sys; d=json.load(open('$tmp/out/info.json')); sys.exit('llvmpipe' not in d['chosen']['name'])"
check "bench-f32.json / bench-f16.json: 1 frame each, their precision" "$PY" -c "
import json
for p in ('f32', 'f16'):
    r = json.load(open('$tmp/out/bench-%s.json' % p))
    assert r['precision'] == p and r['frames'] == 1 and r['median_ms'] > 0 and r['stages'], r"
if [ "$debs" = yes ]; then
    check "step loader ok" grep -E '^loader	ok	' "$tmp/out/steps.tsv"
    check "the loaders unpacked into the scratch root" test -e "$tmp/root/usr/lib/x86_64-linux-gnu/libvulkan.so.1"
else
    check "step loader failed for want of .debs" grep -E '^loader	failed.*holds no \.deb' "$tmp/out/steps.tsv"
fi
check "what comes back fits the device tool: <= 8 files of < 16 MiB" \
    bash -c "[ \$(find '$tmp/out' -type f | wc -l) -le 8 ] && [ -z \"\$(find '$tmp/out' -type f -size +16M)\" ]"

# --- a short run without Python or a driver folder: the failure paths.
t1=$(date +%s)
set +e
(cd "$tmp/tree" && "${run_env[@]}" bash tools/bench_gpu.sh run --out "$tmp/out2" --frames 3 --warmup 0 \
    --python "$tmp/none/python3" --precisions f32,f16 --budget 25 --nvidia-root "$tmp/none") >"$tmp/run2.txt" 2>&1
rc2=$?
set -e
t_run2=$(($(date +%s) - t1))
T="$tmp/out2/steps.tsv"
check "short run: exits 1" test "$rc2" = 1
check "short run: libvulkan present, nothing unpacked" grep -E '^loader	ok	.*nothing to unpack' "$T"
check "short run: no driver folder is a failed step" grep -E '^vulkan-driver	failed \(exit 1\)	.*no NVIDIA ICD json' "$T"
check "short run: a missing python is a failed step" grep -E '^python	failed \(exit 127\)' "$T"
check "short run: make-case failed, the benches use the built-in case" grep -F 'the benches use ssr-gpu' "$tmp/out2/run.log"
check "short run: bench-f32 killed at its timeout" grep -E '^bench-f32	timed out	' "$T"
check "short run: bench-f16 skipped, out of time" grep -E '^bench-f16	skipped	0	out of time' "$T"
check "short run: pytorch-cuda skipped without a case" grep -E '^pytorch-cuda	skipped	0	no case' "$T"
check "short run: the summary without Python lists the steps" grep -E '^# ssr-gpu GPU run: the summary script failed' "$tmp/out2/summary.md"
check "short run: within its budget (25 s, +15 s slack)" test "$t_run2" -le 40
if [ "$fails" -gt 0 ]; then
    echo "--- short run's output:"; cat "$tmp/run2.txt"
fi

echo "bench_gpu dry run: $((($(date +%s) - t_start))) s in all (run $t_run s, short run $t_run2 s), $fails failed checks"
[ "$fails" = 0 ]
