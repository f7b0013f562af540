"""Shared helpers of the ssr_gpu module's tests: the repository, the release CLI they compare
against (target/release/ssr-gpu, built by scripts/test.sh before it runs them), bundles."""
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import zlib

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


def _file_id(path, with_name=True):
    data = open(path, "rb").read()
    d = {"bytes": len(data), "crc32": f"{zlib.crc32(data):08x}"}
    if with_name:
        d["name"] = os.path.basename(path)
    return d


_OWN_SUITE_DIR = []


def shared_infer(name, weights, frames_dir):
    """The output directory of shared run `name` of tests/shared_runs.json: `ssr-gpu infer
    --weights W --tensors frames_dir/<frame>.safetensors... --out DIR <args>`, the protocol of
    tests/common/shared_run.rs. The Rust tests of this suite run (end_to_end.rs) made it already
    when $SSR_GPU_SUITE_DIR holds it with the same manifest (arguments, input sizes and CRC-32);
    then it is reused, else run now with the release CLI. A manifest made from other inputs fails
    the test: the two sides disagree on what the run is."""
    spec = json.load(open(os.path.join(REPO, "tests", "shared_runs.json")))[name]
    frames = [os.path.join(str(frames_dir), f"{f}.safetensors") for f in spec["frames"]]
    manifest = {"command": "infer", "weights": _file_id(weights, with_name=False),
                "tensors": [_file_id(f) for f in frames], "args": spec["args"]}
    suite = os.environ.get("SSR_GPU_SUITE_DIR")
    if not suite:
        if not _OWN_SUITE_DIR:
            _OWN_SUITE_DIR.append(tempfile.mkdtemp(prefix="ssr-gpu-suite-"))
        suite = _OWN_SUITE_DIR[0]
    d = os.path.join(suite, name)
    done = os.path.join(d, "manifest.json")
    if not os.path.exists(done):
        tmp = os.path.join(suite, f"{name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        cli("infer", "--weights", weights, "--tensors", *frames, "--out", os.path.join(tmp, "out"), *spec["args"])
        with open(os.path.join(tmp, "manifest.json"), "w") as f:
            json.dump({"run": manifest, "made_by": f"{cli_path()} (python tests, pid {os.getpid()})"}, f)
        try:
            os.rename(tmp, d)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
    have = json.load(open(done))
    assert have["run"] == manifest, f"shared run {name!r} in {d} was made from other inputs: {have['run']} vs {manifest}"
    print(f"shared run {name!r}: {d} (made by {have['made_by']})")
    return os.path.join(d, "out")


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

