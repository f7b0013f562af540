#!/usr/bin/env python3
"""Run the PyTorch reference on frame bundles, writing io.md §3 output bundles.

    python tools/run_reference.py --weights W.safetensors --tensors F1.safetensors [F2 ...] --out DIR
        [--dump img_feats,bev_layer0,bev_layer1,scene_tokens_decoded] [--future-bev] [--device cpu|cuda]

Frames run in the given order through one state machine (scene_token metadata decides history,
io.md §2). CPU runs in float64, CUDA in float32 with TF32 off. Writes DIR/<stem>.out.safetensors
(float32 tensors).
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

OUTPUTS = ("trajectory", "trajectories", "bev", "scene_tokens", "token_attention")
DUMPABLE = ("img_feats", "bev_layer0", "bev_layer1", "scene_tokens_decoded", "ego_fut_preds", "q0",
            "can_bus_mlp", "shift", "future_bev")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--tensors", nargs="+", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--dump", default="")
    ap.add_argument("--future-bev", action="store_true")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    a = ap.parse_args(argv)
    dumps = [d for d in a.dump.split(",") if d]
    for d in dumps:
        if d not in DUMPABLE:
            ap.error(f"--dump {d}: unknown (known: {', '.join(DUMPABLE)})")

    import torch
    from safetensors import safe_open
    from safetensors.numpy import save_file
    from reference.model import SSR, SSRRunner, setup_device, load_safetensors_weights

    dev, dt = setup_device(prefer_cuda=(a.device == "cuda"))
    if a.device == "cuda" and dev.type != "cuda":
        print("error: CUDA not available", file=sys.stderr)
        return 1
    model = load_safetensors_weights(SSR(), a.weights, strict=True).to(dev, dt).eval()
    runner = SSRRunner(model)
    os.makedirs(a.out, exist_ok=True)
    for path in a.tensors:
        with safe_open(path, "np") as f:
            meta = f.metadata() or {}
            t = {k: f.get_tensor(k) for k in ("img", "lidar2img", "can_bus", "command")}
        scene = meta.get("scene_token", "__single_scene__")
        o = runner.step(t["img"], t["lidar2img"].astype(np.float64), t["can_bus"].astype(np.float64),
                        t["command"], scene, future_bev=a.future_bev or "future_bev" in dumps)
        names = list(OUTPUTS) + (["future_bev"] if a.future_bev else []) + dumps
        out = {n: np.ascontiguousarray(o[n].detach().cpu().numpy().astype(np.float32)) for n in dict.fromkeys(names)}
        stem = os.path.basename(path)
        stem = stem[: -len(".safetensors")] if stem.endswith(".safetensors") else stem
        save_file(out, os.path.join(a.out, f"{stem}.out.safetensors"),
                  metadata={"history": str(o["had_history"]).lower()})
        print(f"{path}: history={o['had_history']} trajectory end {out['trajectory'][-1].tolist()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
