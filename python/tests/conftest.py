"""Shared helpers of the ssr_gpu module's tests: the repository, the release CLI they compare
against (target/release/ssr-gpu, built by scripts/test.sh before it runs them), bundles."""
import hashlib
import os
import subprocess

import numpy as np
import pytest

TESTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(TESTS))


def cli_path():
    p = os.environ.get("SSR_GPU_CLI") or os.path.join(REPO, "target", "release", "ssr-gpu")
    if not os.access(p, os.X_OK):
        pytest.fail(f"{p} is missing: these tests compare with the release command line; "
                    "run `cargo build --release` first (scripts/test.sh does)")
    return p


def cli(*args, timeout=900):
    """Runs ssr-gpu with args; fails the test with its stderr on a non-zero exit."""
    r = subprocess.run([cli_path(), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        pytest.fail(f"ssr-gpu {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr}")
    return r


def write_bundle(path, frame):
    """A frame bundle (io.md §2) of a frame dict, as tools/make_case.py writes them."""
    from safetensors.numpy import save_file
    tensors = {k: np.ascontiguousarray(frame[k]) for k in ("img", "lidar2img", "can_bus", "command")}
    meta = {"scene_token": frame["scene_token"]} if frame.get("scene_token") is not None else None
    save_file(tensors, str(path), metadata=meta)


def load_bundle(path):
    from safetensors.numpy import load_file
    return load_file(str(path))


def digest(a):
    """sha256 of an array's dtype, shape and bytes: equal digests mean bit-identical arrays."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def output_digests(out, names=("trajectory", "trajectories", "bev", "scene_tokens", "token_attention",
                               "ego_fut_preds")):
    """Digests of an Outputs' arrays (those it has) and of its dumps."""
    d = {n: digest(getattr(out, n)) for n in names if getattr(out, n) is not None}
    d.update({f"dump:{k}": digest(v) for k, v in out.dumps.items()})
    return d


def bundle_digests(path, dumps=()):
    """The same digests of an output bundle of `ssr-gpu infer` (io.md §3)."""
    b = load_bundle(path)
    d = {n: digest(b[n]) for n in ("trajectory", "trajectories", "bev", "scene_tokens", "token_attention")}
    d.update({f"dump:{k}": digest(b[k]) for k in dumps})
    return d


def pytest_configure(config):
    config.addinivalue_line("markers", "full: many full model frames; run by `scripts/test.sh --full`")
