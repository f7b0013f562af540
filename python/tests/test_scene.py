"""read_scene against `ssr-gpu export` on the bundled scene (no model runs): every frame bit for
bit; and read_frame_bundle / synthetic weights against what the CLI and the tools write."""
import os

import numpy as np
import pytest

import ssr_gpu
from conftest import REPO, cli, load_bundle

SCENE = os.path.join(REPO, "assets", "demo_scene")


def test_read_scene_bit_identical_to_export(tmp_path):
    cli("export", "--scene", SCENE, "--out", tmp_path, "--quiet")
    reader = ssr_gpu.read_scene(SCENE)
    frames = list(reader)
    assert len(frames) == len(reader) == 3 and [f["token"] for f in frames] == reader.tokens
    for i, f in enumerate(frames):
        path = tmp_path / f"{i:04d}_{f['token']}.safetensors"
        b = load_bundle(path)
        for k in ("img", "lidar2img", "can_bus", "command"):
            assert f[k].dtype == b[k].dtype and f[k].shape == b[k].shape, k
            assert f[k].tobytes() == b[k].tobytes(), f"frame {i}: {k} differs from ssr-gpu export"
        assert f["img"].dtype == np.float32 and f["img"].flags.c_contiguous
        back = ssr_gpu.read_frame_bundle(path)
        assert back["scene_token"] == f["scene_token"]
        for k in ("img", "lidar2img", "can_bus", "command"):
            assert back[k].tobytes() == f[k].tobytes()


def test_read_scene_errors(tmp_path):
    with pytest.raises(ssr_gpu.Error):
        ssr_gpu.read_scene(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "scene.json").write_text("{not json")
    with pytest.raises(ssr_gpu.Error, match="scene.json"):
        ssr_gpu.read_scene(bad)


def test_synthetic_weights_are_the_generators(tmp_path):
    """write_synthetic_weights (behind Engine.synthetic) writes the file `ssr-gpu demo` and
    tests/end_to_end.rs use: the recipe's checksums hold for the bytes it wrote."""
    import json
    from safetensors.numpy import load_file
    p = tmp_path / "w.safetensors"
    ssr_gpu.write_synthetic_weights(p, seed=7)
    w = load_file(str(p))
    recipe = json.load(open(os.path.join(REPO, "tests", "golden", "seed7", "recipe.json")))
    assert len(w) == len(recipe["weights"])
    checked = 0
    for e in recipe["weights"]:
        c = e.get("check")
        if not c or e["dtype"] != "F32":
            continue
        v = w[e["name"]].astype(np.float64).reshape(-1)
        assert list(w[e["name"]].shape) == e["shape"]
        tol = 1e-9 * max(abs(c["sum"]), c["abs_sum"])     # synthetic::Check::verify's bound
        assert abs(np.sum(v) - c["sum"]) <= tol and abs(np.sum(np.abs(v)) - c["abs_sum"]) <= tol, e["name"]
        assert v[:len(c["first"])].tolist() == c["first"], e["name"]
        checked += 1
    assert checked > 0
