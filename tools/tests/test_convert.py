"""tools/convert_checkpoint.py: round trip and strict error reporting."""
import os
import subprocess
import sys

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from conftest import TOOLS
from reference.model import SSR
import convert_checkpoint as cc

SCRIPT = os.path.join(TOOLS, "convert_checkpoint.py")


@pytest.fixture(scope="module")
def sd():
    g = torch.Generator().manual_seed(3)
    out = {}
    for k, v in SSR().state_dict().items():
        if v.is_floating_point():
            out[k] = torch.randn(v.shape, generator=g)
        else:
            out[k] = torch.tensor(7, dtype=torch.int64)
    return out


def _run(*args):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True)


def test_round_trip_with_module_prefix(tmp_path, sd):
    pth = tmp_path / "in.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in sd.items()}, "meta": {"epoch": 12}}, pth)
    out = tmp_path / "out.safetensors"
    r = _run(pth, out)
    assert r.returncode == 0, r.stderr
    got = load_file(str(out))
    assert set(got) == set(sd)
    for k, v in sd.items():
        assert got[k].dtype == v.dtype and torch.equal(got[k], v), k
    assert got["img_backbone.bn1.num_batches_tracked"].dtype == torch.int64


def test_f16_and_drop_unused(tmp_path, sd):
    pth = tmp_path / "in.pth"
    torch.save({"state_dict": sd}, pth)
    out = tmp_path / "out.safetensors"
    r = _run(pth, out, "--dtype", "f16", "--drop-unused")
    assert r.returncode == 0, r.stderr
    with safe_open(str(out), "pt") as f:
        keys = list(f.keys())
        assert len(keys) == 583 - 53 - 64
        assert not any(k.endswith("num_batches_tracked") or cc.is_unused(k) for k in keys)
        t = f.get_tensor("pts_bbox_head.bev_embedding.weight")
        assert t.dtype == torch.float16 and torch.equal(t, sd["pts_bbox_head.bev_embedding.weight"].half())


@pytest.mark.parametrize("case", ["missing", "unexpected", "shape"])
def test_errors_are_named(tmp_path, sd, case):
    bad = dict(sd)
    if case == "missing":
        del bad["pts_bbox_head.tokenlearner.mlp.fc2.bias"]
        want = ["missing key: pts_bbox_head.tokenlearner.mlp.fc2.bias", "[16]"]
    elif case == "unexpected":
        bad["pts_bbox_head.extra.weight"] = torch.zeros(3, 4)
        want = ["unexpected key: pts_bbox_head.extra.weight", "[3, 4]"]
    else:
        bad["img_neck.fpn_convs.0.conv.weight"] = torch.zeros(256, 256, 1, 1)
        want = ["shape mismatch: img_neck.fpn_convs.0.conv.weight", "[256, 256, 1, 1]", "[256, 256, 3, 3]"]
    pth = tmp_path / "bad.pth"
    torch.save({"state_dict": bad}, pth)
    out = tmp_path / "out.safetensors"
    r = _run(pth, out)
    assert r.returncode == 1
    for w in want:
        assert w in r.stderr, (w, r.stderr)
    assert not out.exists()


def test_check_reports_all_problems_at_once(sd):
    bad = dict(sd)
    del bad["pts_bbox_head.way_point.weight"]
    bad["x.y"] = torch.zeros(1)
    bad["pts_bbox_head.navi_embedding.weight"] = torch.zeros(4, 256)
    errs = cc.check_state_dict(bad, cc.expected_shapes())
    assert len(errs) == 3
