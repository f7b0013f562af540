"""Host and GPU memory of one process over N runs of the seed-7 frames (issue 24: "30 measured
once"). One engine, one session; frames 1 and 2 of scene-a alternate with frame 3 (scene-b), so the
session resets and takes history in turn and both plans (with and without history) are used.

    .venv/bin/python python/examples/memory_series.py --runs 30 [--json out.json]

Prints one line per run: RSS, VmHWM, the wgpu allocator's allocated/reserved bytes, engine and
wall time. Ends with the growth from run 3 (both plans built) to the last run."""
import argparse
import gc
import json
import time

import ssr_gpu


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--json", help="write the series here")
    a = ap.parse_args()
    t0 = time.time()
    eng = ssr_gpu.Engine.synthetic(seed=7, precision=a.precision)
    print(f"engine: {eng.info()['description']} ({time.time() - t0:.1f} s)", flush=True)
    frames = [ssr_gpu.synthetic_frame(n, seed=7) for n in ("frame1", "frame2", "frame3")]
    s = eng.session()
    series = []
    for i in range(a.runs):
        f = frames[i % 3]
        t = time.time()
        out = s.run(**f)
        wall = time.time() - t
        row = dict(run=i + 1, history=out.history, engine_ms=out.engine_ms, wall_s=round(wall, 2))
        del out
        gc.collect()
        row.update(eng.memory())
        series.append(row)
        print(json.dumps(row), flush=True)
    base = series[min(2, len(series) - 1)]
    last = series[-1]
    mib = 1 << 20
    print(f"runs {base['run']}..{last['run']}: RSS {base['host_rss_bytes'] / mib:.1f} -> "
          f"{last['host_rss_bytes'] / mib:.1f} MiB, HWM {last['host_hwm_bytes'] / mib:.1f} MiB, GPU allocated "
          f"{(base['gpu_allocated_bytes'] or 0) / mib:.1f} -> {(last['gpu_allocated_bytes'] or 0) / mib:.1f} MiB")
    if a.json:
        json.dump(series, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
