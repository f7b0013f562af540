"""tools/make_case.py: determinism per seed, variation across seeds, io.md §2 bundle layout."""
import filecmp
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from safetensors import safe_open

from conftest import TOOLS
from reference import generator as G

SCRIPT = os.path.join(TOOLS, "make_case.py")


def _make(out, seed, *extra):
    r = subprocess.run([sys.executable, SCRIPT, "--seed", str(seed), "--out", str(out), *extra],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    base = tmp_path_factory.mktemp("cases")
    a = _make(base / "a", 5)
    b = _make(base / "b", 5)
    c = _make(base / "c", 6, "--recipe-only")
    return a, b, c


def test_same_seed_is_byte_identical(cases):
    a, b, _ = cases
    names = sorted(os.listdir(a))
    assert names == ["frame1.safetensors", "frame2.safetensors", "recipe.json", "weights.safetensors"]
    assert names == sorted(os.listdir(b))
    for n in names:
        assert filecmp.cmp(a / n, b / n, shallow=False), n


def test_other_seed_differs(cases):
    a, _, c = cases
    ra, rc = (json.load(open(p / "recipe.json")) for p in (a, c))
    assert [e["name"] for e in ra["weights"]] == [e["name"] for e in rc["weights"]]
    diff = [e["name"] for e, f in zip(ra["weights"], rc["weights"]) if e["check"] != f["check"]]
    varying = [e["name"] for e in ra["weights"] if e["dtype"] == "F32" and e["lo"] != e["hi"]]
    assert diff == varying
    assert ra["frames"][0]["img"]["check"] != rc["frames"][0]["img"]["check"]
    assert not os.path.exists(c / "weights.safetensors")


def test_weights_match_recipe_checksums(cases):
    a, _, _ = cases
    recipe = json.load(open(a / "recipe.json"))
    with safe_open(str(a / "weights.safetensors"), "np") as f:
        assert len(list(f.keys())) == 583
        for e in recipe["weights"]:
            v = f.get_tensor(e["name"])
            assert list(v.shape) == e["shape"], e["name"]
            assert v.dtype == (np.int64 if e["dtype"] == "I64" else np.float32), e["name"]
            assert G.checksum(v) == e["check"], e["name"]


def test_frame_bundles_follow_io_md(cases):
    a, _, _ = cases
    recipe = json.load(open(a / "recipe.json"))
    for fr in recipe["frames"]:
        with safe_open(str(a / f"{fr['name']}.safetensors"), "np") as f:
            assert f.metadata()["scene_token"] == fr["scene_token"]
            img = f.get_tensor("img")
            assert img.shape == (6, 3, 384, 640) and img.dtype == np.float32
            assert np.all(img[:, :, 360:] == 0) and -2.0 <= img.min() and img.max() <= 2.5
            assert G.checksum(img) == fr["img"]["check"]
            l2i, cb, cmd = f.get_tensor("lidar2img"), f.get_tensor("can_bus"), f.get_tensor("command")
            assert l2i.dtype == np.float64 and l2i.shape == (6, 4, 4)
            assert cb.dtype == np.float64 and cb.shape == (18,) and cmd.dtype == np.float32 and cmd.sum() == 1
            assert np.array_equal(l2i, np.array(fr["lidar2img"])) and np.array_equal(cb, np.array(fr["can_bus"]))


def test_frames_are_plausible():
    frs = G.frame_recipes(3)
    c1, c2, c3 = (np.array(f["can_bus"]) for f in frs)
    assert frs[0]["scene_token"] == frs[1]["scene_token"] != frs[2]["scene_token"]
    step = np.hypot(*(c2[:2] - c1[:2]))
    assert 2.0 < step < 3.0 and 0 < c2[17] - c1[17] < 5
    for c in (c1, c2, c3):
        # slots 3-6: the rotation's w four times, as the original's get_data_info leaves them
        w = c[3]
        assert list(c[3:7]) == [w] * 4 and -1 <= w <= 1
        assert abs(math.degrees(c[16]) - c[17]) < 1e-9 and 0 <= c[17] < 360
        # w = cos(yaw/2) of a rotation about z, with yaw in [0, 2pi)
        assert abs(math.cos(c[16] / 2) - w) < 1e-12
    # every camera sees part of the BEV grid, and the front camera projects the point 10 m
    # ahead of the car near the image centre
    l2i = np.array(frs[0]["lidar2img"])
    p = l2i[0] @ np.array([0.0, 10.0, 0.0, 1.0])
    u, v = p[0] / p[2], p[1] / p[2]
    assert 280 < u < 360 and 150 < v < 260 and p[2] > 0
