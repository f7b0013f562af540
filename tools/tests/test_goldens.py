"""Committed golden data: size, format, consistency with the generator; slow: full regeneration."""
import json
import os

import numpy as np
import pytest
from safetensors import safe_open

from conftest import REPO

GOLDEN = os.path.join(REPO, "tests", "golden", "seed7")


def _open():
    return safe_open(os.path.join(GOLDEN, "golden.safetensors"), "np")


def test_golden_size_under_10mb():
    total = 0
    for root, _, files in os.walk(os.path.join(REPO, "tests", "golden")):
        total += sum(os.path.getsize(os.path.join(root, f)) for f in files)
    assert 0 < total < 10_000_000


def test_index_matches_tensors():
    with _open() as f:
        index = json.loads(f.metadata()["index"])
        assert set(index) == set(f.keys())
        for k, e in index.items():
            t = f.get_tensor(k)
            shape = list(e["full_shape"])
            if "stride" in e:
                shape[e["axis"]] = -(-shape[e["axis"]] // e["stride"])
            assert list(t.shape) == shape, k
            assert np.isfinite(t.astype(np.float64)).all(), k
        for p in ("frame1", "frame2", "frame3"):
            for n in ("bev", "scene_tokens", "scene_tokens_decoded", "token_attention", "trajectories",
                      "trajectory", "ego_fut_preds", "future_bev"):
                assert f"{p}.{n}" in index
        for n in ("img_feats", "bev_layer0", "bev_layer1", "can_bus_mlp", "shift", "q0", "layer0_tsa_out",
                  "layer0_sca_out", "reference_points_cam", "bev_mask"):
            assert f"frame1.{n}" in index
        assert json.loads(f.metadata()["history"]) == {"frame1": False, "frame2": True, "frame3": False}


def test_golden_is_non_degenerate():
    with _open() as f:
        g = {k: f.get_tensor(k).astype(np.float64) for k in f.keys()}
    for p in ("frame1", "frame2", "frame3"):
        assert 0.5 < g[f"{p}.bev"].std() < 5 and np.abs(g[f"{p}.bev"]).max() < 50
        assert g[f"{p}.scene_tokens_decoded"].std() > 0.3
        ta = g[f"{p}.token_attention"]
        assert ta.max() > 20 * ta.mean()      # peaked, not uniform
        assert np.abs(g[f"{p}.future_bev"]).max() < 1e3
        tr = g[f"{p}.trajectory"]
        assert 3 < tr[-1, 1] < 30             # drives forward
        assert np.allclose(np.cumsum(g[f"{p}.ego_fut_preds"], 1), g[f"{p}.trajectories"], atol=1e-5)
    assert not np.allclose(g["frame1.bev"], g["frame2.bev"], atol=1e-3)
    assert np.all(g["frame1.shift"] == 0) and np.abs(g["frame2.shift"]).max() > 0.01
    assert not np.allclose(g["frame1.trajectory"], g["frame3.trajectory"], atol=1e-3)
    m = g["frame1.bev_mask"]
    assert 0 < m.mean() < 0.5
    hits = g["frame1.hit_count"]
    assert hits.min() == 0 and hits.max() >= 2


def test_recipe_is_what_the_generator_writes():
    """Changing the generator rules without regenerating the goldens must fail here."""
    from reference import case
    with open(os.path.join(GOLDEN, "recipe.json")) as fh:
        committed = json.load(fh)
    assert committed == case.build_recipe(committed["seed"], 3, with_checks=True)


@pytest.mark.slow
def test_regenerate_frames_1_2_match_golden():
    """Full-size float64 run of frames 1 and 2 (about a minute on 2 cores)."""
    import torch
    from reference import case
    from reference.model import SSR, SSRRunner
    with open(os.path.join(GOLDEN, "recipe.json")) as fh:
        recipe = json.load(fh)
    m = SSR()
    m.load_state_dict(case.state_dict_torch(recipe), strict=True)
    r = SSRRunner(m.double().eval())
    with _open() as f:
        index = json.loads(f.metadata()["index"])
        for fr in recipe["frames"][:2]:
            a = case.frame_arrays(recipe, fr)
            o = r.step(a["img"], a["lidar2img"], a["can_bus"], a["command"], fr["scene_token"], record=True)
            for k, e in index.items():
                p, n = k.split(".", 1)
                if p != fr["name"] or n in ("hit_count", "can_bus_modified"):
                    continue
                src = {"layer0_tsa_out": "layer0_a", "layer0_sca_out": "layer0_b"}.get(n, n)
                v = o[src]
                v = v.detach().numpy() if torch.is_tensor(v) else np.asarray(v)
                if "stride" in e:
                    v = np.take(v, np.arange(0, v.shape[e["axis"]], e["stride"]), axis=e["axis"])
                want = f.get_tensor(k).astype(np.float64)
                assert np.allclose(v.astype(np.float32).astype(np.float64), want, rtol=0, atol=1e-6 * max(1, np.abs(want).max())), k
