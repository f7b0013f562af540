#!/usr/bin/env python3
"""Convert the released SSR PyTorch checkpoint to safetensors (io.md §1).

    .venv/bin/python tools/convert_checkpoint.py IN.pth OUT.safetensors
        [--dtype f32|f16] [--drop-unused] [--strict] [--trust-pickle]

Loading is safe: torch.load(weights_only=True) builds tensors, containers and plain values, plus the
numpy scalars, dtypes and arrays an mmcv checkpoint's `meta` holds, and nothing else. A file that
needs any other global is refused (exit 1, the global named); --trust-pickle loads it with full
unpickling, which runs whatever code the file carries.

IN.pth is a dict with 'state_dict' (mmcv layout; 'meta', 'optimizer' and the rest are ignored) or a
bare state dict; a leading 'module.' is stripped. Every key the engine reads must be present with
its exact shape, as a finite float tensor; each problem is named and the exit status is 1. Keys
that are not part of the model are listed in a warning and left out (--strict: refused). The
num_batches_tracked and known-unused keys (ssr-head.md §7.4) are never read: they are written when
present (I64 for num_batches_tracked), so the output is the full 583-key checkpoint, which the
Python reference also loads strictly; --drop-unused leaves them out (466 tensors). --dtype f16
stores the float tensors as float16. Nothing is written unless the conversion succeeds.
"""
import argparse
import os
import pickle
import re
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

REFUSAL_ADVICE = ("this checkpoint needs full unpickling, which can run code; "
                  "if you trust its source, re-run with --trust-pickle")

# numpy dtypes a checkpoint's meta may hold: bool, integers, floats, complex, bytes, str. Not object,
# void (structured) or datetime: their instances are refused.
NUMPY_DTYPE_CODES = "?bBhHiIlLqQefdgFDGSU"

MAX_LISTED = 10   # key names shown in one warning
MAX_ERRORS = 30   # error lines printed (a wrong file can have hundreds)


class CheckpointError(Exception):
    """A problem with the input that stops the conversion; the message is shown as it is."""


def is_unused(key: str) -> bool:
    return key in UNUSED_KEYS or key.startswith(UNUSED_PREFIXES)


def is_never_read(key: str) -> bool:
    """num_batches_tracked and the known-unused keys: in the checkpoint, never read by the engine."""
    return key.endswith("num_batches_tracked") or is_unused(key)


def expected_shapes():
    from reference.model import SSR
    return {k: tuple(v.shape) for k, v in SSR().state_dict().items()}


def numpy_safe_globals():
    """What torch's weights-only unpickler must be allowed for the numpy values of an mmcv `meta`
    (e.g. a numpy.float64 best_score in hook_msgs): scalars, dtypes and arrays, nothing else.

    The pickled names are given explicitly: numpy 2 pickles `numpy._core.multiarray.scalar`, numpy
    1.x wrote `numpy.core.multiarray.scalar`; both map to the objects of the numpy installed here,
    so nothing the file names is ever imported. Unpickling a dtype ends in a BUILD on its class
    (numpy.dtypes.Float64DType, ...), which torch allows only for allowlisted types."""
    import numpy as np
    try:
        from numpy._core import multiarray   # numpy >= 2
    except ImportError:                      # numpy 1.x
        from numpy.core import multiarray
    allowed = [(np.dtype, "numpy.dtype"), (np.ndarray, "numpy.ndarray")]
    for module in ("numpy._core.multiarray", "numpy.core.multiarray"):
        allowed += [(multiarray.scalar, f"{module}.scalar"), (multiarray._reconstruct, f"{module}._reconstruct")]
    allowed += sorted({type(np.dtype(c)) for c in NUMPY_DTYPE_CODES}, key=lambda t: t.__name__)
    return allowed


# What torch's UnpicklingError says about the global it refused (torch/_weights_only_unpickler.py).
_REFUSED_GLOBAL_PATTERNS = (
    r"GLOBAL (\S+) was not an allowed global",       # a function or class the pickle imports
    r"unsupported GLOBAL (\S+) whose module",        # one from a module torch blocks outright
    r"but got <class '([^']+)'>",                    # an object of a type that is not allowlisted
)


def refused_globals(path, err):
    """The globals the file wants beyond what safe loading allows: the one torch stopped at first,
    then any others its pickle imports (a static scan; zip checkpoints only)."""
    import torch
    text = str(err)
    names = [m.group(1) for m in (re.search(p, text) for p in _REFUSED_GLOBAL_PATTERNS) if m][:1]
    try:
        with torch.serialization.safe_globals(numpy_safe_globals()):
            names += sorted(set(torch.serialization.get_unsafe_globals_in_checkpoint(path)) - set(names))
    except Exception:  # noqa: BLE001 - legacy (non-zip) format or damaged: the first name stands alone
        pass
    return names


def _torch_reason(err):
    """torch's own one-line reason, without its advice to use weights_only=False."""
    lines = [ln.strip() for ln in str(err).split("WeightsUnpickler error:")[-1].splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("Check the documentation")]
    return lines[0] if lines else type(err).__name__


def load_checkpoint(path, trust_pickle=False):
    import torch
    if trust_pickle:
        print(f"warning: --trust-pickle: loading {path} with full unpickling (torch.load weights_only=False); "
              "any code the file carries runs now, with your permissions", file=sys.stderr)
        return torch.load(path, map_location="cpu", weights_only=False)
    try:
        with torch.serialization.safe_globals(numpy_safe_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        names = refused_globals(path, e)
        if names:
            listed = ("the global " if len(names) == 1 else "the globals ") + ", ".join(f"`{n}`" for n in names)
            raise CheckpointError(
                f"{path}: the checkpoint wants {listed}, which loading safely does not allow "
                f"(only tensors, plain values and numpy scalars/dtypes/arrays); {REFUSAL_ADVICE}") from None
        raise CheckpointError(
            f"{path}: torch's safe loader stopped at: {_torch_reason(e)}. If the file is damaged or not a "
            f"PyTorch checkpoint, get it again; otherwise {REFUSAL_ADVICE}") from None


def state_dict_of(obj, path):
    """The state dict of a loaded checkpoint, with a leading 'module.' stripped from its keys."""
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path}: no 'state_dict' dict in the checkpoint (it holds a {type(obj).__name__})")
    out = {}
    for k, v in sd.items():
        name = k[len("module."):] if isinstance(k, str) and k.startswith("module.") else k
        if name in out:
            raise CheckpointError(f"{path}: key {name} occurs twice in the state dict (with and without 'module.')")
        out[name] = v
    return out


def _describe(v):
    import torch
    return f"shape {list(v.shape)}" if isinstance(v, torch.Tensor) else f"type {type(v).__name__}, not a tensor"


def check_state_dict(sd, expected, strict=False):
    """Sorts the checkpoint's keys against the model's (key → shape).

    Returns (errors, left_out). errors: lines for the problems that stop the conversion (a key the
    engine reads missing, mis-shaped or not a float tensor; with strict, also any key the output
    cannot carry). left_out: key → reason for the keys that are not written: keys not part of the
    model, and never-read keys of the wrong shape (the engine's strict loader would refuse them)."""
    import torch
    errors, left_out = [], {}
    for k in sorted(set(expected) - set(sd)):
        if not is_never_read(k):
            errors.append(f"missing key: {k} (expected shape {list(expected[k])})")
    for k in sorted(sd, key=str):
        v = sd[k]
        if k not in expected:
            problem = f"unexpected key: {k} ({_describe(v)})"
        elif not isinstance(v, torch.Tensor):
            problem = f"not a tensor: {k} is a {type(v).__name__} (expected shape {list(expected[k])})"
        elif tuple(v.shape) != expected[k]:
            problem = f"shape mismatch: {k}: checkpoint {list(v.shape)} vs model {list(expected[k])}"
        elif not is_never_read(k) and not v.is_floating_point():
            problem = f"dtype: {k} is {v.dtype}; the model reads it as a float tensor"
        else:
            continue
        if strict or (k in expected and not is_never_read(k)):
            errors.append(problem)
        else:
            left_out[k] = problem
    return errors, left_out


def convert(sd, dtype="f32", drop_unused=False):
    """The tensors to write: floats as F32 (or F16), num_batches_tracked as I64; with drop_unused,
    without the never-read keys. Each tensor is a fresh copy (safetensors refuses shared storage)."""
    import torch
    out = {}
    for k, v in sd.items():
        if drop_unused and is_never_read(k):
            continue
        if k.endswith("num_batches_tracked"):
            target = torch.int64
        elif v.is_floating_point():
            target = torch.float16 if dtype == "f16" else torch.float32
        else:
            target = v.dtype
        out[k] = v.detach().to(device="cpu", dtype=target, copy=True).contiguous()
    return out


def non_finite_errors(out, sd):
    """NaN/Inf in a tensor the engine reads (its loader refuses them): in the checkpoint itself, or
    made by the float16 cast of values beyond its range (±65504)."""
    import torch
    errors = []
    for k, v in out.items():
        if is_never_read(k) or not v.is_floating_point() or bool(torch.isfinite(v).all()):
            continue
        src = sd[k].detach()
        if bool(torch.isfinite(src).all()):
            errors.append(f"float16 overflow: {k} has values up to {src.abs().max().item():.6g}, beyond the "
                          "float16 range (65504); convert with --dtype f32")
        else:
            i = int((~torch.isfinite(src)).flatten().nonzero()[0])
            errors.append(f"non-finite value: {k}[flat index {i}] = {src.flatten()[i].item()}; "
                          "the checkpoint is damaged")
    return errors


def _listing(keys):
    shown = ", ".join(keys[:MAX_LISTED])
    return shown + (f", … and {len(keys) - MAX_LISTED} more" if len(keys) > MAX_LISTED else "")


def warn_left_out(left_out, path):
    unknown = [k for k, why in left_out.items() if why.startswith("unexpected key")]
    misfit = [k for k in left_out if k not in unknown]
    if unknown:
        print(f"warning: {len(unknown)} key(s) of {path} are not part of the SSR model and are left out of the "
              f"output: {_listing(unknown)} (--strict refuses such a checkpoint)", file=sys.stderr)
    for k in misfit:
        print(f"warning: left out of the output, never read by the model: {left_out[k]}", file=sys.stderr)


def fail(lines, hint=None):
    for line in lines[:MAX_ERRORS]:
        print(f"error: {line}", file=sys.stderr)
    if len(lines) > MAX_ERRORS:
        print(f"error: … and {len(lines) - MAX_ERRORS} more", file=sys.stderr)
    if hint:
        print(f"error: {hint}", file=sys.stderr)
    if len(lines) > 1:
        print(f"error: {len(lines)} problems; nothing written", file=sys.stderr)
    else:
        print("error: nothing written", file=sys.stderr)
    return 1


def write_safetensors(out, path, metadata):
    """Writes via a temporary file beside `path`, so that a failed write leaves nothing behind."""
    from safetensors.torch import save_file
    tmp = f"{path}.partial-{os.getpid()}"
    try:
        save_file(out, tmp, metadata=metadata)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32", help="float dtype of the output")
    ap.add_argument("--drop-unused", action="store_true",
                    help="leave out num_batches_tracked and the known-unused keys of ssr-head.md §7.4")
    ap.add_argument("--strict", action="store_true",
                    help="refuse a checkpoint with keys that are not part of the model, instead of leaving them out")
    ap.add_argument("--trust-pickle", action="store_true",
                    help="load with full unpickling (weights_only=False), which runs any code the file carries; "
                         "only for a checkpoint from a source you trust")
    a = ap.parse_args(argv)
    try:
        sd = state_dict_of(load_checkpoint(a.input, a.trust_pickle), a.input)
    except CheckpointError as e:
        return fail([f"cannot load {e}"])
    except Exception as e:  # noqa: BLE001 - unreadable file: torch's own message says why
        return fail([f"cannot read {a.input}: {type(e).__name__}: {e}"])
    expected = expected_shapes()
    errors, left_out = check_state_dict(sd, expected, a.strict)
    if errors:
        n_read = sum(not is_never_read(k) for k in expected)
        wrong_file = sum(e.startswith("missing key") for e in errors) > n_read // 2
        return fail(errors, f"most of the model's keys are missing: is {a.input} the SSR checkpoint?"
                    if wrong_file else None)
    warn_left_out(left_out, a.input)
    absent = sorted(set(expected) - set(sd))
    if absent:
        print(f"note: {len(absent)} never-read key(s) are absent from {a.input} (the engine does not need them; "
              f"the Python reference's strict load does): {_listing(absent)}", file=sys.stderr)
    kept = {k: v for k, v in sd.items() if k not in left_out}
    out = convert(kept, a.dtype, a.drop_unused)
    errors = non_finite_errors(out, kept)
    if errors:
        return fail(errors)
    try:
        write_safetensors(out, a.output, {"source": os.path.basename(a.input), "dtype": a.dtype})
    except Exception as e:  # noqa: BLE001
        return fail([f"cannot write {a.output}: {e}"])
    never_read = sum(is_never_read(k) for k in out)
    print(f"wrote {a.output}: {len(out)} tensors ({a.dtype}; {never_read} never read"
          f"{', unused dropped' if a.drop_unused else ''}; {len(left_out)} left out)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
