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


def _spec_rows(heading, shape_col):
    """(name, shape) of each row of the docs/spec/io.md table under `heading` (as the Rust
    engine's output_table_is_the_spec test reads it)."""
    io = open(os.path.join(REPO, "docs", "spec", "io.md"), encoding="utf-8").read()
    lines = io[io.index(heading):].splitlines()[1:]
    while lines and not lines[0].startswith("|"):
        lines.pop(0)
    rows = []
    for line in lines:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.split("|")]
        for n in cells[1].split(","):
            n = n.strip()
            if n.startswith("`") and n.endswith("`"):
                rows.append((n.strip("`"), cells[shape_col + 1]))
    return rows


def test_output_and_dump_names_are_the_spec():
    """OUTPUT_NAMES (what Engine.session(outputs=...) accepts besides the trajectories, which it
    always returns) and DUMP_NAMES come from the engine's output table: io.md §3.1 and §3.2."""
    bundle = [n for n, _ in _spec_rows("### 3.1 Tensors", 2)]
    assert bundle[:2] == ["trajectory", "trajectories"]
    # The §3.1 tensors besides the trajectories, then ego_fut_preds: a §3.2 dump that Outputs
    # also carries every frame.
    assert "ego_fut_preds" not in bundle
    assert ssr_gpu.OUTPUT_NAMES == bundle[2:] + ["ego_fut_preds"]
    assert sorted(ssr_gpu.DUMP_NAMES) == sorted(n for n, _ in _spec_rows("### 3.2 Intermediate tensors", 1))
