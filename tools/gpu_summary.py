#!/usr/bin/env python3
"""The summary of one `tools/bench_gpu.sh run`, as Markdown (for docs/perf.md).

    python3 tools/gpu_summary.py --out DIR [--gpu gpu.txt] [--build-info BUILD_INFO]
        [--precisions f32,f16] [--frames N] [--warmup N] > DIR/summary.md

Reads DIR/steps.tsv (one line per step: name, status, seconds, detail), DIR/info.json,
DIR/bench-<precision>.json (`ssr-gpu bench --json`) and DIR/pytorch-cuda.json
(tools/bench_reference.py --json). Every configuration gets a row, with its numbers or with why it
has none. Standard library only: it must run where a step failed for want of a module.
"""
import argparse
import json
import os
import sys
import time


def load_json(path):
    """(value, None) or (None, why)."""
    if not os.path.exists(path):
        return None, "no report"
    try:
        with open(path) as f:
            return json.load(f), None
    except (OSError, ValueError) as e:
        return None, f"unreadable report {os.path.basename(path)}: {e}"


def read_steps(path):
    steps = {}
    order = []
    if os.path.exists(path):
        with open(path, errors="replace") as f:
            for line in f:
                parts = line.rstrip("\n").split("\t")
                if len(parts) < 4:
                    continue
                name, status, secs, detail = parts[:4]
                steps[name] = {"status": status, "s": secs, "detail": detail}
                order.append(name)
    return steps, order


def cell(text):
    return str(text).replace("|", "\\|")


def ms(v, prec=2):
    return "-" if v is None else f"{v:.{prec}f}"


def status_of(steps, name, report_why):
    """The row's status: ok, or why there are no numbers."""
    st = steps.get(name)
    if st is None:
        return "not run" + (f" ({report_why})" if report_why else "")
    if st["status"] == "ok":
        return "ok" if report_why is None else f"ok, but {report_why}"
    return f"{st['status']}: {st['detail']}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--gpu", default=None, help="nvidia-smi --query-gpu=name,driver_version,memory.total output")
    ap.add_argument("--build-info", default=None)
    ap.add_argument("--precisions", default="f32,f16")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=None)
    a = ap.parse_args(argv)

    steps, order = read_steps(os.path.join(a.out, "steps.tsv"))
    gpu = None
    if a.gpu and os.path.exists(a.gpu):
        with open(a.gpu, errors="replace") as f:
            gpu = f.readline().strip() or None
    build = []
    if a.build_info and os.path.exists(a.build_info):
        with open(a.build_info, errors="replace") as f:
            build = [line.strip() for line in f if line.strip()]
    info, _ = load_json(os.path.join(a.out, "info.json"))

    p = print
    p(f"# ssr-gpu GPU run, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    p()
    p(f"- GPU (nvidia-smi): {gpu or 'unknown (nvidia-smi failed or absent)'}")
    if info:
        c = info.get("chosen", {})
        feats = info.get("features", {})
        p(f"- engine adapter: {c.get('name')} ({c.get('backend')}, {c.get('device_type')}, "
          f"driver {c.get('driver')} {c.get('driver_info')}), class {info.get('class')}, "
          f"shader_f16={feats.get('shader_f16')}, timestamps={feats.get('timestamps')}")
        if str(c.get("device_type", "")).lower() == "cpu":
            p(f"- **WARNING: the engine ran on a CPU rasteriser ({c.get('name')}), not on a GPU**")
    else:
        p("- engine adapter: unknown (`ssr-gpu info --json` failed)")
    for line in build:
        p(f"- build {line}")
    frames = f"{a.frames} timed frames" if a.frames is not None else "timed frames"
    warm = f" after {a.warmup} warm-up" if a.warmup is not None else ""
    case_ok = steps.get("make-case", {}).get("status") == "ok"
    case = ("frames 1-2 of `tools/make_case.py --seed 7`" if case_ok
            else "ssr-gpu's built-in synthetic seed-7 case (make-case failed)")
    p(f"- input: {case}, cycled; {frames}{warm}, and before them the first frame (graph compile)")
    p()

    precisions = [x for x in a.precisions.replace(",", " ").split() if x]
    benches = {}
    p("## Whole frame")
    p()
    p("| config | status | median ms | p90 ms | FPS | first frame ms | engine build ms | PyTorch median / this |")
    p("|---|---|---|---|---|---|---|---|")
    ref, ref_why = load_json(os.path.join(a.out, "pytorch-cuda.json"))
    ref_ms = ref.get("median_ms") if ref else None
    for prec in precisions:
        r, why = load_json(os.path.join(a.out, f"bench-{prec}.json"))
        if r is not None:
            benches[prec] = r
        status = status_of(steps, f"bench-{prec}", why)
        if r is None:
            p(f"| engine {cell(prec)} | {cell(status)} | - | - | - | - | - | - |")
            continue
        speed = f"{ref_ms / r['median_ms']:.2f}x" if ref_ms and r.get("median_ms") else "-"
        p(f"| engine {cell(prec)} | {cell(status)} | {ms(r.get('median_ms'))} | {ms(r.get('p90_ms'))} | "
          f"{ms(r.get('fps'), 1)} | {ms(r.get('first_frame_ms'), 0)} | {ms(r.get('engine_build_ms'), 0)} | {speed} |")
    st = steps.get("pytorch-cuda")
    if ref is not None:
        status = status_of(steps, "pytorch-cuda", None)
    elif st is not None and "is_available() is False" in st["detail"]:
        status = "missing: no CUDA device (torch.cuda.is_available() is False)"
    else:
        status = status_of(steps, "pytorch-cuda", ref_why)
    label = "PyTorch cuda (eager fp32, TF32 off)"
    if ref is None:
        p(f"| {label} | {cell(status)} | - | - | - | - | - | - |")
    else:
        p(f"| {label}, {cell(ref.get('device'))}, torch {cell(ref.get('torch'))} | {cell(status)} | "
          f"{ms(ref_ms)} | {ms(ref.get('p90_ms'))} | {ms(ref.get('fps'), 1)} | - | - | 1.00x |")
    p()

    if benches:
        first = next(iter(benches.values()))
        timing = first.get("timing", "")
        peaks = first.get("peaks")
        floor = (f"floor at {peaks['gflops']:.0f} GFLOP/s, {peaks['gbytes_per_s']:.0f} GB/s ({peaks['source']})"
                 if peaks else "no floor (no peaks known for this GPU)")
        p(f"## Per stage (median ms; {timing}; {floor})")
        p()
        names = []
        for r in benches.values():
            for s in r.get("stages", []):
                if s["stage"] not in names:
                    names.append(s["stage"])
        cols = list(benches)
        p("| stage | GFLOP | " + " | ".join(f"{c} ms" for c in cols) + f" | floor ms ({cols[0]}) | "
          + " | ".join(f"{c} % of floor" for c in cols) + " |")
        p("|---|---|" + "---|" * (2 * len(cols) + 1))
        for n in names:
            rows = {c: next((s for s in benches[c].get("stages", []) if s["stage"] == n), None) for c in cols}
            # The work (and the floor) of the first precision that has the stage.
            any_row = next(r for r in rows.values() if r is not None)
            times = " | ".join(ms(r.get("median_ms") if r else None, 3) for r in rows.values())
            pct = " | ".join(ms(100 * r["of_floor"] if r and r.get("of_floor") is not None else None, 1)
                             for r in rows.values())
            p(f"| {cell(n)} | {any_row.get('gflop', 0):.2f} | {times} | {ms(any_row.get('floor_ms'), 3)} | {pct} |")
        p()

    p("## Steps")
    p()
    p("| step | status | s | detail |")
    p("|---|---|---|---|")
    for name in order:
        s = steps[name]
        p(f"| {cell(name)} | {cell(s['status'])} | {s['s']} | {cell(s['detail'])} |")
    failed = [n for n in order if steps[n]["status"] != "ok"]
    p()
    p(f"{len(order) - len(failed)} of {len(order)} steps ok" + (f"; not ok: {', '.join(failed)}" if failed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
