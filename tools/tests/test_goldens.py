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
    # the "differs" checks below (not allclose) would pass on NaN
    assert all(np.isfinite(v).all() for v in g.values())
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


def _recipe_differences(committed, generated, path="recipe"):
    """Where two recipes differ: structure, strings, integers and booleans exactly; floats up to
    1e-14 of their enclosing list's largest magnitude. The float slack is for lidar2img, which the
    generator builds with numpy matmul and linalg.inv: OpenBLAS picks its kernels by CPU (AVX-512
    or AVX2, FMA or not), so the same rules give values 1 ulp apart on different machines (seen:
    frames[2].lidar2img[1][0][2], -3.4518788636645112 against -3.451878863664511). Any change of a
    rule (a constant, a pose, a formula) moves values by far more than 1e-14 relative."""
    if isinstance(committed, float) or isinstance(generated, float):
        return []  # floats are compared by their enclosing list (its scale sets the slack)
    if type(committed) is not type(generated):
        return [f"{path}: {type(committed).__name__} != {type(generated).__name__}"]
    if isinstance(committed, dict):
        out = [f"{path}: keys {sorted(set(committed) ^ set(generated))} in one only"] \
            if set(committed) != set(generated) else []
        for k in committed.keys() & generated.keys():
            out += _recipe_differences(committed[k], generated[k], f"{path}.{k}")
        return out
    if isinstance(committed, list):
        if len(committed) != len(generated):
            return [f"{path}: {len(committed)} != {len(generated)} entries"]
        out = []
        floats = [(a, b) for a, b in zip(committed, generated) if isinstance(a, float) or isinstance(b, float)]
        if floats:
            scale = max(abs(x) for ab in floats for x in ab if isinstance(x, (int, float)))
            for i, (a, b) in enumerate(zip(committed, generated)):
                if isinstance(a, float) or isinstance(b, float):
                    # bool is an int subclass: a float must stay a float (json writes 1.0, not 1)
                    if not (isinstance(a, float) and isinstance(b, float)):
                        out.append(f"{path}[{i}]: {a!r} != {b!r}")
                    elif not abs(a - b) <= 1e-14 * scale:  # `not <=`: NaN fails
                        out.append(f"{path}[{i}]: {a!r} != {b!r}")
        for i, (a, b) in enumerate(zip(committed, generated)):
            out += _recipe_differences(a, b, f"{path}[{i}]")
        return out
    return [] if committed == generated else [f"{path}: {committed!r} != {generated!r}"]


def test_recipe_is_what_the_generator_writes():
    """Changing the generator rules without regenerating the goldens must fail here."""
    from reference import case
    with open(os.path.join(GOLDEN, "recipe.json")) as fh:
        committed = json.load(fh)
    generated = case.build_recipe(committed["seed"], 3, with_checks=True)
    differences = _recipe_differences(committed, generated)
    assert not differences, differences[:20]


def test_recipe_comparison_catches_changes():
    """The comparison above is not vacuous: a 1e-9 relative change of one lidar2img entry, a
    changed can_bus value, a changed string, a dropped key and an int-for-float swap all fail it,
    while a 1-ulp change passes."""
    import copy
    with open(os.path.join(GOLDEN, "recipe.json")) as fh:
        committed = json.load(fh)
    assert _recipe_differences(committed, copy.deepcopy(committed)) == []
    ulp = copy.deepcopy(committed)
    v = ulp["frames"][2]["lidar2img"][1][0][2]
    ulp["frames"][2]["lidar2img"][1][0][2] = float(np.nextafter(v, np.inf))
    assert _recipe_differences(committed, ulp) == []
    for change in (
        lambda r: r["frames"][2]["lidar2img"][1][0].__setitem__(2, v * (1 + 1e-9)),
        lambda r: r["frames"][0]["can_bus"].__setitem__(13, 5.0000001),
        lambda r: r["frames"][1].__setitem__("scene_token", "scene-x"),
        lambda r: r.pop("generator"),
        lambda r: r["frames"][0]["command"].__setitem__(2, 1),
        lambda r: r["frames"][0]["can_bus"].__setitem__(0, float("nan")),
    ):
        changed = copy.deepcopy(committed)
        change(changed)
        assert _recipe_differences(committed, changed), change


def _recompute_and_compare(n_frames):
    """Run the first `n_frames` frames of the committed case through the float64 reference, built
    from what the generator writes now (recipe, weights, images), and compare every tensor the
    generator would store with the committed golden: the same keys, index entries and dtypes, and
    values equal to the committed ones up to their float32 rounding.

    Tolerance: the committed float32 value c is the rounding of the float64 result v, so
    |v - c| <= spacing(c) / 2 holds exactly for a recomputation that reproduces v. The float64 run
    may differ between machines in summation order (BLAS kernels, threads): those differences are
    ~1e-16 relative per operation (the f32 run's error, amplified ~30x over f32's eps, bounds their
    growth through the model), so 1e-12 * max|c| is allowed on top, 100x above that and still
    ~4 orders below the f32 rounding itself (6e-8 relative): any change to the reference or the
    generator that moves a value by a float32 ulp fails. Integer tensors (bev_mask, hit_count) must
    be equal."""
    import torch
    from make_goldens import golden_entries, subsample
    from reference import case
    from reference.model import SSR, SSRRunner
    with _open() as f:
        index = json.loads(f.metadata()["index"])
        # the committed recipe: the goldens were computed from its lidar2img, which a regeneration
        # on another CPU may reproduce only to 1 ulp (see _recipe_differences)
        recipe = case.load_recipe(os.path.join(GOLDEN, "recipe.json"))
        assert recipe["seed"] == int(f.metadata()["seed"])
        m = SSR()
        m.load_state_dict(case.state_dict_torch(recipe), strict=True)
        r = SSRRunner(m.double().eval())
        failures = []
        for fr in recipe["frames"][:n_frames]:
            a = case.frame_arrays(recipe, fr)
            o = r.step(a["img"], a["lidar2img"], a["can_bus"], a["command"], fr["scene_token"],
                       record=(fr["name"] == "frame1"))
            entries = golden_entries(fr["name"], o)
            committed = sorted(k for k in index if k.split(".", 1)[0] == fr["name"])
            assert sorted(e[0] for e in entries) == committed, fr["name"]
            for key, value, axis, stride, dtype in entries:
                v, ent = subsample(value, axis, stride)
                assert index[key] == {**ent, "dtype": np.dtype(dtype).name}, key
                c = f.get_tensor(key)
                assert c.dtype == dtype and c.shape == v.shape, key
                same = int(np.count_nonzero(v.astype(dtype) == c))
                if np.issubdtype(dtype, np.integer):
                    bad = v.size - same
                    worst = float(bad)
                else:
                    c64 = c.astype(np.float64)
                    v = v.astype(np.float64)
                    tol = 0.5 * np.spacing(np.abs(c)).astype(np.float64) + 1e-12 * np.abs(c64).max()
                    excess = np.abs(v - c64) - tol
                    # NaN anywhere fails: `not (x <= 0)` is true for NaN
                    bad = int(np.count_nonzero(~(excess <= 0)))
                    worst = float(np.nanmax(np.abs(v - c64) / np.maximum(np.abs(c64).max(), 1e-30)))
                print(f"{key}: {v.size} values, {same} with the committed bits, {bad} outside the tolerance, "
                      f"max |v - c| / max|c| {worst:.2e}")
                if bad:
                    failures.append(f"{key}: {bad} of {v.size} values")
        assert not failures, failures


def test_recomputed_frame1_matches_golden():
    """Frame 1 (every stage: backbone, FPN, both SCA paths, TSA without history, head, FFP; about
    30 s in float64 on 2 cores) recomputed in the default run."""
    _recompute_and_compare(1)


@pytest.mark.slow
def test_recomputed_frames_1_2_3_match_golden():
    """All three frames: history (frame 2) and the scene reset (frame 3) too (about 1.5 min)."""
    _recompute_and_compare(3)
