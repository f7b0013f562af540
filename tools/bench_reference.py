#!/usr/bin/env python3
"""PyTorch-eager latency of the reference SSR, the baseline ssr-gpu is compared against.

    python tools/bench_reference.py --weights W.safetensors --tensors F1.safetensors [F2 ...]
        [--device cuda|cpu] [--warmup 5] [--frames 30] [--json OUT.json]

Runs the frames cyclically through one temporal state machine (as `ssr-gpu bench` does), batch 1,
from tensors already on the device to the trajectory on the host (the same span `ssr-gpu bench`
times). CUDA runs float32 with TF32 disabled (the numbers ssr-gpu must match); CPU runs float32
too (timing only; the goldens use float64). Prints median / p90 latency and FPS.
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--tensors", nargs="+", required=True)
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    import torch
    from safetensors import safe_open
    from reference.model import SSR, SSRRunner, load_safetensors_weights

    if a.device == "cuda":
        if not torch.cuda.is_available():
            print("error: --device cuda but torch.cuda.is_available() is False", file=sys.stderr)
            return 1
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cudnn.benchmark = True
    dev = torch.device(a.device)
    model = load_safetensors_weights(SSR(), a.weights, strict=True).to(dev, torch.float32).eval()
    runner = SSRRunner(model)

    frames = []
    for p in a.tensors:
        with safe_open(p, "np") as f:
            meta = f.metadata() or {}
            t = {k: f.get_tensor(k) for k in ("img", "lidar2img", "can_bus", "command")}
        # The image goes to the device once, like the engine's uploaded frame tensors.
        img = torch.from_numpy(t["img"]).to(dev, torch.float32)
        frames.append((img, t["lidar2img"].astype(np.float64), t["can_bus"].astype(np.float64),
                       t["command"], meta.get("scene_token", "__single_scene__")))

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    times = []
    with torch.no_grad():
        for i in range(a.warmup + a.frames):
            img, l2i, cb, cmd, scene = frames[i % len(frames)]
            sync()
            t0 = time.perf_counter()
            out = runner.step(img, l2i, cb, cmd, scene, future_bev=False)
            traj = out["trajectory"].detach().cpu().numpy()  # readback ends the span
            sync()
            dt = time.perf_counter() - t0
            if i >= a.warmup:
                times.append(dt * 1e3)
    assert np.isfinite(traj).all()
    times.sort()
    med = statistics.median(times)
    p90 = times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]
    name = torch.cuda.get_device_name(0) if dev.type == "cuda" else "cpu"
    res = {"device": name, "torch": torch.__version__, "dtype": "float32", "tf32": False,
           "frames": len(times), "median_ms": med, "p90_ms": p90, "fps": 1e3 / med}
    print(f"PyTorch eager ({name}, fp32, TF32 off): median {med:.2f} ms, p90 {p90:.2f} ms, "
          f"{1e3 / med:.1f} FPS over {len(times)} frames")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
