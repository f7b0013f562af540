#!/usr/bin/env python3
"""Regenerate the golden test data (tests/README.md).

    python tools/make_goldens.py            # -> tests/golden/seed7/{recipe.json, golden.safetensors}

Runs the float64 reference (CPU) on the synthetic case of --seed over three frames: frame 1 (no
history), frame 2 (same scene, ~2.6 m ego motion, with history), frame 3 (another scene_token:
state reset). Large tensors are stored as float32 row subsamples (stride in the metadata index),
small ones in full.
"""
import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

BEV_STRIDE = 37   # co-prime with 100: the 271 kept rows cover every BEV row and column index


def _np(x):
    import torch
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def golden_entries(p, o):
    """What the golden stores of frame `p` from the reference's outputs `o` (SSRRunner.step; frame 1
    with record=True): (key, value, axis, stride, dtype) each, in file order. Every frame: head
    outputs in full, BEV-sized tensors subsampled; frames 1 and 2 also the encoder layers, frame 1
    the encoder intermediates and the geometry."""
    e = [
        (f"{p}.can_bus_modified", o["can_bus_modified"], None, 1, np.float64),
        (f"{p}.can_bus_mlp", o["can_bus_mlp"], None, 1, np.float32),
        (f"{p}.shift", o["shift"], None, 1, np.float32),
        (f"{p}.bev", o["bev"], 0, BEV_STRIDE, np.float32),
        (f"{p}.scene_tokens", o["scene_tokens"], None, 1, np.float32),
        (f"{p}.scene_tokens_decoded", o["scene_tokens_decoded"], None, 1, np.float32),
        (f"{p}.token_attention", o["token_attention"], 1, 4, np.float32),
        (f"{p}.ego_fut_preds", o["ego_fut_preds"], None, 1, np.float32),
        (f"{p}.trajectories", o["trajectories"], None, 1, np.float32),
        (f"{p}.trajectory", o["trajectory"], None, 1, np.float32),
        (f"{p}.future_bev", o["future_bev"], 0, BEV_STRIDE, np.float32),
    ]
    if p in ("frame1", "frame2"):
        e += [(f"{p}.bev_layer0", o["bev_layer0"], 0, BEV_STRIDE, np.float32),
              (f"{p}.bev_layer1", o["bev_layer1"], 0, BEV_STRIDE, np.float32)]
    if p == "frame1":
        e += [(f"{p}.img_feats", o["img_feats"], None, 1, np.float32),                    # full [6,256,12,20]
              (f"{p}.q0", o["q0"], 0, BEV_STRIDE, np.float32),
              (f"{p}.layer0_tsa_out", o["layer0_a"], 0, BEV_STRIDE, np.float32),
              (f"{p}.layer0_sca_out", o["layer0_b"], 0, BEV_STRIDE, np.float32),
              (f"{p}.reference_points_cam", o["reference_points_cam"], 1, BEV_STRIDE, np.float32),
              (f"{p}.bev_mask", o["bev_mask"], 1, BEV_STRIDE, np.uint8),
              (f"{p}.hit_count", _np(o["bev_mask"]).any(-1).sum(0), None, 1, np.int64)]  # full [10000]
    if p == "frame2":
        e.append((f"{p}.img_feats", o["img_feats"], 1, 4, np.float32))
    return e


def subsample(value, axis=None, stride=1):
    """(the kept part of `value` as float64 / its own integer type, the index entry without dtype):
    np.take(value, range(0, n, stride), axis) when subsampled."""
    v = _np(value)
    ent = {"full_shape": list(v.shape)}
    if axis is not None and stride > 1:
        v = np.take(v, np.arange(0, v.shape[axis], stride), axis=axis)
        ent.update(axis=axis, stride=stride)
    return v, ent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "golden"))
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    ap.add_argument("--no-f32-check", action="store_true",
                    help="skip the float32 CPU run of frame 1 that records the f32-vs-f64 error in the metadata")
    a = ap.parse_args(argv)

    import torch
    from safetensors.numpy import save_file
    from reference import case
    from reference.model import SSR, SSRRunner

    if a.threads:
        torch.set_num_threads(a.threads)
    t_start = time.time()
    name = f"seed{a.seed}"
    out_dir = os.path.normpath(os.path.join(a.out, name))
    os.makedirs(out_dir, exist_ok=True)

    recipe = case.build_recipe(a.seed, 3, with_checks=True)
    case.write_recipe(recipe, os.path.join(out_dir, "recipe.json"))
    sd = case.state_dict_torch(recipe)
    t_gen = time.time() - t_start

    model = SSR()
    model.load_state_dict(sd, strict=True)
    model = model.double().eval()
    runner = SSRRunner(model)

    tensors, index = {}, {}
    frame_times, outs = [], []
    for f in recipe["frames"]:
        arr = case.frame_arrays(recipe, f)
        t0 = time.time()
        o = runner.step(arr["img"], arr["lidar2img"], arr["can_bus"], arr["command"], f["scene_token"],
                        record=(f["name"] == "frame1"))
        frame_times.append(round(time.time() - t0, 2))
        outs.append(o)
        for key, value, axis, stride, dtype in golden_entries(f["name"], o):
            v, ent = subsample(value, axis, stride)
            tensors[key] = np.ascontiguousarray(v.astype(dtype))
            index[key] = {**ent, "dtype": np.dtype(dtype).name}
        print(f"{f['name']}: {frame_times[-1]} s, history={o['had_history']}", flush=True)

    # float32 CPU run of frame 1 (no history): expected f32-vs-f64 error, for choosing tolerances
    f32_err = {}
    if not a.no_f32_check:
        m32 = SSR()
        m32.load_state_dict(sd, strict=True)
        m32 = m32.float().eval()
        f1 = recipe["frames"][0]
        arr = case.frame_arrays(recipe, f1)
        o32 = SSRRunner(m32).step(arr["img"], arr["lidar2img"], arr["can_bus"], arr["command"], f1["scene_token"])
        for k in ("img_feats", "bev_layer0", "bev_layer1", "bev", "scene_tokens", "scene_tokens_decoded",
                  "token_attention", "ego_fut_preds", "trajectory", "future_bev"):
            ref, got = _np(outs[0][k]), _np(o32[k]).astype(np.float64)
            f32_err[k] = float(np.abs(got - ref).max() / max(np.abs(ref).max(), 1e-30))

    stats = {}
    for i, o in enumerate(outs):
        for k in ("bev", "scene_tokens", "scene_tokens_decoded", "token_attention", "trajectory", "future_bev"):
            v = _np(o[k]).astype(np.float64)
            stats[f"frame{i + 1}.{k}"] = {"mean": float(v.mean()), "std": float(v.std()), "max_abs": float(np.abs(v).max())}

    total = time.time() - t_start
    meta = {
        "format": "ssr-golden-v1 (tests/README.md)",
        "case": name,
        "seed": str(a.seed),
        "reference_dtype": "float64 (CPU)",
        "index": json.dumps(index, sort_keys=True),
        "history": json.dumps({f["name"]: bool(o["had_history"]) for f, o in zip(recipe["frames"], outs)}),
        "f32_cpu_max_rel_err_frame1": json.dumps(f32_err, sort_keys=True),
        "stats": json.dumps(stats, sort_keys=True),
        "timing_s": json.dumps({"weights_gen": round(t_gen, 2), "frames": frame_times, "total": round(total, 1)}),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "host": f"{platform.machine()} {os.cpu_count()} cpus, torch threads {torch.get_num_threads()}",
    }
    path = os.path.join(out_dir, "golden.safetensors")
    save_file(tensors, path, metadata=meta)
    size = os.path.getsize(path) + os.path.getsize(os.path.join(out_dir, "recipe.json"))
    print(f"wrote {out_dir}: {len(tensors)} tensors, {size / 1e6:.2f} MB, total {total:.1f} s")
    if f32_err:
        print("f32 vs f64 max relative error (frame 1):", json.dumps(f32_err, indent=None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
