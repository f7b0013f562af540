"""tools/convert_checkpoint.py: safe loading, the checkpoint layouts it meets, lenient extras and strict
model keys. Every converted file is also checked by the engine itself (`ssr-gpu info --weights`)."""
import collections
import contextlib
import io
import json
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from conftest import REPO, TOOLS
from reference.model import SSR
import convert_checkpoint as cc

SCRIPT = os.path.join(TOOLS, "convert_checkpoint.py")
REFUSAL = ("this checkpoint needs full unpickling, which can run code; "
           "if you trust its source, re-run with --trust-pickle")
N_KEYS, N_NBT, N_UNUSED = 583, 53, 64


@pytest.fixture(scope="module")
def sd():
    """The full 583-key state dict with random float16 values (70 MB instead of 140), I64 counters."""
    g = torch.Generator().manual_seed(3)
    out = collections.OrderedDict()
    for k, v in SSR().state_dict().items():
        if v.is_floating_point():
            out[k] = torch.randn(v.shape, generator=g).half()
        else:
            out[k] = torch.tensor(7, dtype=torch.int64)
    return out


@pytest.fixture
def work(tmp_path):
    """tmp_path, emptied afterwards: every test writes 70-140 MB."""
    yield tmp_path
    for p in tmp_path.iterdir():
        if p.is_file():
            p.unlink()


@pytest.fixture(scope="module")
def engine_env(tmp_path_factory):
    env = dict(os.environ)
    if not os.path.isdir(env.get("XDG_RUNTIME_DIR", "")):
        d = tmp_path_factory.mktemp("xdg")
        d.chmod(0o700)
        env["XDG_RUNTIME_DIR"] = str(d)
    return env


def engine_accepts(path, env, n_tensors):
    """The engine's strict loader reads the file: `ssr-gpu info --weights` exits 0 and counts its tensors."""
    exe = os.environ.get("SSR_GPU_BIN") or os.path.join(REPO, "target", "release", "ssr-gpu")
    if not os.path.isfile(exe):
        pytest.fail(f"the engine binary {exe} does not exist: run `cargo build --release` first "
                    "(or set SSR_GPU_BIN); these tests check every converted file with it")
    r = subprocess.run([exe, "info", "--no-cache", "--json", "--weights", str(path)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, f"ssr-gpu info --weights {path} refused the converted file:\n{r.stderr}"
    assert json.loads(r.stdout)["weights"]["tensors"] == n_tensors


def _run(*args, cli=False):
    """The converter: in-process by default (cc.main; saves a torch start-up per call), as its own
    process with cli=True (the real command line, and pickle payloads that must not run in here)."""
    args = [str(a) for a in args]
    if cli:
        return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=300)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cc.main(args)
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


def _convert_ok(pth, out, env, *flags, cli=False):
    r = _run(pth, out, *flags, cli=cli)
    assert r.returncode == 0, r.stderr
    with safe_open(str(out), "pt") as f:
        n = len(list(f.keys()))
    engine_accepts(out, env, n)
    return r


def mmcv_checkpoint(state_dict):
    """What mmcv's save_checkpoint writes: meta (config text, CLASSES, versions, env, a numpy float64
    best_score in hook_msgs), the state dict and a real optimizer state with tensors."""
    lin = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(lin.parameters(), lr=2e-4, weight_decay=0.01)
    lin(torch.ones(2, 4)).sum().backward()
    opt.step()
    meta = {
        "mmcv_version": "1.7.0", "mmdet_version": "2.28.2", "mmdet3d_version": "1.0.0rc6",
        "time": "Mon Mar  4 12:00:00 2024", "env_info": "sys.platform: linux\nPython: 3.8.18\nCUDA available: True",
        "config": "point_cloud_range = [-15.0, -30.0, -2.0, 15.0, 30.0, 2.0]\nmodel = dict(type='SSR')\n",
        "seed": 0, "exp_name": "SSR_e2e.py", "epoch": 12, "iter": 42192,
        "CLASSES": ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle",
                    "bicycle", "pedestrian", "traffic_cone"),
        "hook_msgs": {"last_ckpt": "work_dirs/ssr/epoch_12.pth", "best_score": np.float64(0.4711),
                      "best_ckpt": "work_dirs/ssr/best_L2_epoch_12.pth"},
        "np_extras": {"n": np.int64(6), "ratio": np.float32(0.5), "flag": np.bool_(True), "dt": np.dtype("float32"),
                      "arr": np.arange(6.0).reshape(2, 3)},
    }
    return {"meta": meta, "state_dict": state_dict, "optimizer": opt.state_dict()}


def save_as_numpy1(obj, path):
    """torch.save, then the pickle's numpy names as numpy 1.x wrote them (numpy.core.multiarray.*):
    the GLOBAL opcode is a text line, so renaming it is exactly what an older checkpoint holds."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    renamed = 0
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info.filename)
            if info.filename.endswith("/data.pkl"):
                renamed = data.count(b"cnumpy._core.multiarray\n")
                data = data.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
            dst.writestr(info.filename, data)
    assert renamed >= 2, "expected numpy scalars and arrays in the pickle"


@pytest.mark.parametrize("numpy_names", ["numpy2", "numpy1"])
def test_mmcv_layout_converts(work, sd, engine_env, numpy_names):
    pth = work / "epoch_12.pth"
    ckpt = mmcv_checkpoint(sd)
    if numpy_names == "numpy1":
        save_as_numpy1(ckpt, pth)
    else:
        torch.save(ckpt, pth)
    globals_in = set(torch.serialization.get_unsafe_globals_in_checkpoint(str(pth)))
    assert any(g.endswith("multiarray.scalar") for g in globals_in), globals_in   # the case is real
    out = work / "out.safetensors"
    r = _convert_ok(pth, out, engine_env, "--dtype", "f16")
    assert "warning" not in r.stderr, r.stderr
    with safe_open(str(out), "pt") as f:
        assert set(f.keys()) == set(sd)
        t = f.get_tensor("img_backbone.layer4.2.conv3.weight")
        assert torch.equal(t, sd["img_backbone.layer4.2.conv3.weight"])


def test_module_prefix_round_trip(work, sd, engine_env):
    pth = work / "in.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in sd.items()}, "meta": {"epoch": 12}}, pth)
    out = work / "out.safetensors"
    _convert_ok(pth, out, engine_env, cli=True)
    got = load_file(str(out))
    assert set(got) == set(sd)
    for k, v in sd.items():
        want = v.float() if v.is_floating_point() else v
        assert got[k].dtype == want.dtype and torch.equal(got[k], want), k
    assert got["img_backbone.bn1.num_batches_tracked"].dtype == torch.int64


def test_float16_kept_bit_exact(work, sd, engine_env):
    pth = work / "in.pth"
    torch.save(sd, pth)   # a bare state dict
    out = work / "out.safetensors"
    _convert_ok(pth, out, engine_env, "--dtype", "f16")
    got = load_file(str(out))
    assert all(torch.equal(got[k], v) and got[k].dtype == v.dtype for k, v in sd.items())


def test_f32_to_f16_and_drop_unused(work, sd, engine_env):
    pth = work / "in.pth"
    torch.save({"state_dict": {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}}, pth)
    out = work / "out.safetensors"
    _convert_ok(pth, out, engine_env, "--dtype", "f16", "--drop-unused")
    with safe_open(str(out), "pt") as f:
        keys = list(f.keys())
        assert len(keys) == N_KEYS - N_NBT - N_UNUSED
        assert not any(cc.is_never_read(k) for k in keys)
        t = f.get_tensor("pts_bbox_head.bev_embedding.weight")
        assert t.dtype == torch.float16 and torch.equal(t, sd["pts_bbox_head.bev_embedding.weight"])


def test_unknown_extra_keys_are_warned_about_and_left_out(work, sd, engine_env):
    extras = {f"pts_bbox_head.extra_buffer_{i:02d}.weight": torch.zeros(3, 4) for i in range(12)}
    extras["pts_bbox_head.cls_branches.1.0.weight"] = torch.zeros(256, 256)   # a ssr-head.md §7.4 prefix, not a model key
    extras["some_step_counter"] = 5                                            # not even a tensor
    pth = work / "in.pth"
    torch.save({"state_dict": {**sd, **extras}}, pth)
    out = work / "out.safetensors"
    r = _convert_ok(pth, out, engine_env, "--dtype", "f16")
    warning = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warning) == 1, r.stderr
    assert f"warning: {len(extras)} key(s) of {pth} are not part of the SSR model and are left out" in warning[0]
    listed = sorted(extras)[:cc.MAX_LISTED]
    assert all(k in warning[0] for k in listed) and f"and {len(extras) - cc.MAX_LISTED} more" in warning[0]
    with safe_open(str(out), "pt") as f:
        assert set(f.keys()) == set(sd)

    out2 = work / "strict.safetensors"
    r = _run(pth, out2, "--strict")
    assert r.returncode == 1
    assert "unexpected key: pts_bbox_head.extra_buffer_00.weight (shape [3, 4])" in r.stderr, r.stderr
    assert "unexpected key: some_step_counter (type int, not a tensor)" in r.stderr, r.stderr
    assert "nothing written" in r.stderr and not out2.exists()


def test_never_read_keys_absent_or_misshaped(work, sd, engine_env):
    """num_batches_tracked and ssr-head.md §7.4 keys are never read: absent is fine, a wrong shape is left out."""
    bad = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    del bad["pts_bbox_head.query_embedding.weight"]
    bad["pts_bbox_head.map_pts_embedding.weight"] = torch.zeros(40, 512)   # model: [20, 512]
    pth = work / "in.pth"
    torch.save({"state_dict": bad}, pth)
    out = work / "out.safetensors"
    r = _convert_ok(pth, out, engine_env, "--dtype", "f16")
    assert f"note: {N_NBT + 1} never-read key(s) are absent" in r.stderr, r.stderr
    assert "shape mismatch: pts_bbox_head.map_pts_embedding.weight: checkpoint [40, 512] vs model [20, 512]" in r.stderr
    with safe_open(str(out), "pt") as f:
        assert len(list(f.keys())) == N_KEYS - N_NBT - 2
    r = _run(pth, work / "strict.safetensors", "--strict")
    assert r.returncode == 1 and "map_pts_embedding.weight" in r.stderr


@pytest.mark.parametrize("case", ["missing", "shape", "dtype", "nan", "f16-overflow"])
def test_errors_are_named(work, sd, case):
    bad = dict(sd)
    flags = []
    if case == "missing":
        del bad["pts_bbox_head.tokenlearner.mlp.fc2.bias"]
        want = ["missing key: pts_bbox_head.tokenlearner.mlp.fc2.bias", "[16]"]
    elif case == "shape":
        bad["img_neck.fpn_convs.0.conv.weight"] = torch.zeros(256, 256, 1, 1)
        want = ["shape mismatch: img_neck.fpn_convs.0.conv.weight", "[256, 256, 1, 1]", "[256, 256, 3, 3]"]
    elif case == "dtype":
        bad["pts_bbox_head.way_point.weight"] = torch.zeros(18, 512, dtype=torch.int32)
        want = ["dtype: pts_bbox_head.way_point.weight is torch.int32"]
    elif case == "nan":
        t = bad["img_backbone.bn1.running_var"].clone()
        t[5] = float("nan")
        bad["img_backbone.bn1.running_var"] = t
        want = ["non-finite value: img_backbone.bn1.running_var[flat index 5] = nan", "damaged"]
    else:
        t = bad["img_backbone.bn1.running_var"].float()
        t[2] = 1e5
        bad["img_backbone.bn1.running_var"] = t
        flags = ["--dtype", "f16"]
        want = ["float16 overflow: img_backbone.bn1.running_var has values up to 100000", "--dtype f32"]
    pth = work / "bad.pth"
    torch.save({"state_dict": bad}, pth)
    out = work / "out.safetensors"
    r = _run(pth, out, *flags)
    assert r.returncode == 1
    for w in want:
        assert w in r.stderr, (w, r.stderr)
    assert "nothing written" in r.stderr
    assert not out.exists() and not list(work.glob("out.safetensors*"))


class SystemPayload:
    """Pickles to a call of os.system: loading the file creates the marker."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


class ExecPayload(SystemPayload):
    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def _payload_checkpoint(sd, payload):
    ckpt = mmcv_checkpoint(sd)
    ckpt["meta"]["hook_msgs"]["payload"] = payload
    return ckpt


@pytest.mark.parametrize("payload, global_name", [
    (SystemPayload, f"{os.system.__module__}.system"),   # posix.system
    (ExecPayload, "builtins.exec"),
])
def test_pickle_payload_is_refused(work, sd, payload, global_name):
    marker = work / "MARKER"
    pth = work / "payload.pth"
    torch.save(_payload_checkpoint(sd, payload(marker)), pth)
    assert not marker.exists()
    out = work / "out.safetensors"
    r = _run(pth, out, cli=True)
    assert not marker.exists(), f"loading the checkpoint ran its payload:\n{r.stderr}"
    assert r.returncode == 1
    assert f"`{global_name}`" in r.stderr, r.stderr
    assert REFUSAL in r.stderr, r.stderr
    assert not out.exists()


def test_pickle_payload_with_trust_pickle(work, sd, engine_env):
    marker = work / "MARKER"
    pth = work / "payload.pth"
    torch.save(_payload_checkpoint(sd, SystemPayload(marker)), pth)
    out = work / "out.safetensors"
    r = _convert_ok(pth, out, engine_env, "--dtype", "f16", "--trust-pickle", cli=True)
    assert "--trust-pickle" in r.stderr and "full unpickling" in r.stderr, r.stderr
    # The marker is the proof that the flag really unpickles fully (the payload ran), i.e. that the
    # refusal above comes from the safe loader and not from a file that cannot be read at all.
    assert marker.exists()


def test_other_non_tensor_types_are_refused(work):
    """Only numeric/bool/str numpy values are allowed: an object array (arbitrary Python objects)
    or a class from elsewhere is refused, with its name."""
    for meta, name in [({"a": np.array([1, "x"], dtype=object)}, "numpy.dtypes.ObjectDType"),
                       ({"a": collections.Counter("ab"), "b": zipfile.ZipInfo("x")}, "zipfile.ZipInfo")]:
        pth = work / "in.pth"
        torch.save({"meta": meta, "state_dict": {"x": torch.zeros(1)}}, pth)
        r = _run(pth, work / "out.safetensors")
        assert r.returncode == 1 and f"`{name}`" in r.stderr and REFUSAL in r.stderr, r.stderr


def test_not_a_checkpoint(work):
    pth = work / "ssr.pth"
    pth.write_bytes(b'{"not": "a checkpoint"}')
    r = _run(pth, work / "out.safetensors", cli=True)
    assert r.returncode == 1 and "not a PyTorch checkpoint" in r.stderr, r.stderr
    torch.save({"model": {"x": torch.zeros(1)}}, pth)   # some other model
    r = _run(pth, work / "out.safetensors")
    assert r.returncode == 1 and "most of the model's keys are missing" in r.stderr, r.stderr


def test_safe_globals_are_only_numpy_values():
    names = set()
    for g in cc.numpy_safe_globals():
        names.add(g[1] if isinstance(g, tuple) else f"{g.__module__}.{g.__qualname__}")
    assert {"numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar", "numpy.dtype",
            "numpy.dtypes.Float64DType", "numpy.ndarray", "numpy.core.multiarray._reconstruct"} <= names
    assert all(n.startswith(("numpy._core.multiarray.", "numpy.core.multiarray.", "numpy.dtypes.")) or
               n in ("numpy.dtype", "numpy.ndarray") for n in names), names
    assert not any("Object" in n or "Void" in n for n in names), names


def test_check_reports_all_problems_at_once(sd):
    bad = dict(sd)
    del bad["pts_bbox_head.way_point.weight"]
    bad["x.y"] = torch.zeros(1)
    bad["pts_bbox_head.navi_embedding.weight"] = torch.zeros(4, 256)
    errs, left_out = cc.check_state_dict(bad, cc.expected_shapes())
    assert len(errs) == 2 and list(left_out) == ["x.y"]
    errs, left_out = cc.check_state_dict(bad, cc.expected_shapes(), strict=True)
    assert len(errs) == 3 and not left_out
