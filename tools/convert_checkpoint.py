#!/usr/bin/env python3
"""Convert the released SSR PyTorch checkpoint to safetensors (io.md §1).

    python tools/convert_checkpoint.py IN.pth OUT.safetensors [--dtype f32|f16] [--drop-unused]

Reads IN.pth (a dict with 'state_dict', or a bare state dict), strips a leading 'module.' prefix,
checks the key set and every shape strictly against the reference model (all 583 keys; missing,
unexpected and shape-mismatched keys are each reported by name, with both shapes, and the exit
status is 1), and writes OUT.safetensors with the names unchanged. num_batches_tracked stay int64;
--drop-unused removes them and the never-used keys of ssr-head.md §7.4. --dtype f16 stores the
float tensors as float16.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# ssr-head.md §7.4: present in the checkpoint, never used (64 keys)
UNUSED_PREFIXES = (
    "pts_bbox_head.pos_mln.", "pts_bbox_head.cls_branches.", "pts_bbox_head.reg_branches.",
    "pts_bbox_head.traj_branches.", "pts_bbox_head.traj_cls_branches.", "pts_bbox_head.map_cls_branches.",
    "pts_bbox_head.map_reg_branches.", "pts_bbox_head.transformer.reference_points.",
    "pts_bbox_head.transformer.map_reference_points.",
)
UNUSED_KEYS = {
    "pts_bbox_head.ego_query.weight", "pts_bbox_head.query_embedding.weight",
    "pts_bbox_head.map_instance_embedding.weight", "pts_bbox_head.map_pts_embedding.weight",
    "pts_bbox_head.code_weights", "pts_bbox_head.map_code_weights",
}


def is_unused(key: str) -> bool:
    return key in UNUSED_KEYS or key.startswith(UNUSED_PREFIXES)


def expected_shapes():
    from reference.model import SSR
    return {k: tuple(v.shape) for k, v in SSR().state_dict().items()}


def load_pth(path):
    import torch
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # older pickles with non-tensor metadata (mmcv 'meta')
        obj = torch.load(path, map_location="cpu", weights_only=False)
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: no 'state_dict' dict in the checkpoint")
    out = {}
    for k, v in sd.items():
        if k.startswith("module."):
            k = k[len("module."):]
        out[k] = v
    return out


def check_state_dict(sd, expected):
    """Returns a list of error lines (empty when the key set and shapes match exactly)."""
    errors = []
    for k in sorted(set(expected) - set(sd)):
        errors.append(f"missing key: {k} (expected shape {list(expected[k])})")
    for k in sorted(set(sd) - set(expected)):
        errors.append(f"unexpected key: {k} (shape {list(sd[k].shape)})")
    for k in sorted(set(sd) & set(expected)):
        if tuple(sd[k].shape) != expected[k]:
            errors.append(f"shape mismatch: {k}: checkpoint {list(sd[k].shape)} vs model {list(expected[k])}")
    return errors


def convert(sd, dtype="f32", drop_unused=False):
    import torch
    out = {}
    for k, v in sd.items():
        if drop_unused and (k.endswith("num_batches_tracked") or is_unused(k)):
            continue
        v = v.detach().cpu().contiguous()
        if v.is_floating_point():
            v = v.to(torch.float16 if dtype == "f16" else torch.float32)
        elif k.endswith("num_batches_tracked"):
            v = v.to(torch.int64)
        out[k] = v
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32")
    ap.add_argument("--drop-unused", action="store_true")
    a = ap.parse_args(argv)
    try:
        sd = load_pth(a.input)
    except Exception as e:  # noqa: BLE001
        print(f"error: cannot read {a.input}: {e}", file=sys.stderr)
        return 1
    errors = check_state_dict(sd, expected_shapes())
    if errors:
        for line in errors:
            print(f"error: {line}", file=sys.stderr)
        print(f"error: {len(errors)} problem(s); nothing written", file=sys.stderr)
        return 1
    from safetensors.torch import save_file
    out = convert(sd, a.dtype, a.drop_unused)
    save_file(out, a.output, metadata={"source": os.path.basename(a.input), "dtype": a.dtype})
    print(f"wrote {a.output}: {len(out)} tensors ({a.dtype}{', unused dropped' if a.drop_unused else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
