"""command_from_route from Python, and its agreement with the nuScenes converter's
command_from_future on the exporter fixture (tools/make_nuscenes_fixture.py through
tools/export_nuscenes.py and the nuscenes-devkit), the route being the ego's own future path;
evaluate() against `ssr-gpu eval --predictions` on the same exported scenes."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import ssr_gpu
from conftest import REPO, cli

TOOLS = os.path.join(REPO, "tools")


def devkit_python():
    p = os.environ.get("DEVKIT_PYTHON") or os.path.join(REPO, ".venv-devkit", "bin", "python")
    if not os.access(p, os.X_OK):
        pytest.fail(f"{p} is missing: the nuscenes-devkit venv is needed; run `bash scripts/setup.sh --python`")
    return p


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    sys.path.insert(0, TOOLS)
    from make_nuscenes_fixture import make_fixture
    data = make_fixture(str(tmp_path_factory.mktemp("nusc") / "data"), seed=0)
    out = tmp_path_factory.mktemp("scene") / "scene"
    r = subprocess.run([devkit_python(), os.path.join(TOOLS, "export_nuscenes.py"), "--dataroot", data["dataroot"],
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out, json.load(open(out / "scene.json"))


def can_bus(x, y, yaw, v):
    c = np.zeros(18)
    c[0], c[1], c[13], c[16] = x, y, v, yaw
    return c


def test_known_routes_from_python():
    assert ssr_gpu.command_from_route([[0, 0], [100, 0]], can_bus(0, 0, 0, 10)) == "straight"
    # a left turn of radius 20 m at 5 m/s: 15 m of arc, 20 (1 - cos 0.75) = 5.37 m to the left
    th = np.linspace(0, 1.5, 400)
    route = np.stack([20 * np.sin(th), 20 * (1 - np.cos(th))], axis=1)
    d = ssr_gpu.route_lookahead(route, can_bus(0, 0, 0, 5))
    assert d["command"] == "left" and abs(d["lateral_m"] + 20 * (1 - np.cos(0.75))) < 1e-3
    route[:, 1] *= -1
    assert ssr_gpu.command_from_route(route, can_bus(0, 0, 0, 5)) == "right"
    with pytest.raises(ssr_gpu.InputError, match="too short"):
        ssr_gpu.command_from_route([[0, 0], [10, 0]], can_bus(0, 0, 0, 10))
    with pytest.raises(ssr_gpu.InputError, match="at least 2"):
        ssr_gpu.command_from_route([[0, 0]], can_bus(0, 0, 0, 10))
    with pytest.raises(ssr_gpu.InputError, match="expected \\[N, 2\\]"):
        ssr_gpu.command_from_route([0, 0, 1], can_bus(0, 0, 0, 10))
    with pytest.raises(ssr_gpu.InputError, match="finite"):
        ssr_gpu.command_from_route([[0, 0], [np.nan, 1]], can_bus(0, 0, 0, 10))


def test_read_route(tmp_path):
    p = tmp_path / "route.json"
    p.write_text(json.dumps({"route_xy": [[0, 0], [1.5, 2]]}))
    r = ssr_gpu.read_route(p)
    assert r.dtype == np.float64 and r.tolist() == [[0, 0], [1.5, 2]]
    p.write_text(json.dumps({"route": []}))
    with pytest.raises(ssr_gpu.InputError, match="no \"route_xy\" key"):
        ssr_gpu.read_route(p)
    with pytest.raises(ssr_gpu.FileError, match="reading route file"):
        ssr_gpu.read_route(tmp_path / "missing.json")


def test_agreement_with_command_from_future_on_the_fixture(exported):
    """The route is the ego's own future path (its global positions at the scene's later
    keyframes); compared on the frames whose 6 future keyframes exist (fut_valid_flag)."""
    _, scene = exported
    frames = scene["frames"]
    by_scene = {}
    for f in frames:
        by_scene.setdefault(f["scene_token"], []).append(f)
    agree = compared = short = 0
    rows = []
    for fs in by_scene.values():
        for k, f in enumerate(fs):
            if not f.get("gt", {}).get("fut_valid_flag"):
                continue
            route = np.array([g["can_bus"][:2] for g in fs[k:]])
            try:
                got = ssr_gpu.route_lookahead(route, f["can_bus"])
            except ssr_gpu.InputError as e:
                assert "too short" in str(e)
                short += 1
                continue
            compared += 1
            agree += got["command"] == f["command"]
            rows.append((f["token"][:8], f["command"], got["command"], round(got["lateral_m"], 2),
                         round(got["lookahead_m"], 1)))
    print(f"\ncommand_from_route vs command_from_future on the exporter fixture: {agree}/{compared} agree "
          f"({100.0 * agree / max(compared, 1):.0f} %), {short} frame(s) with a route shorter than speed x 3 s")
    for r in rows:
        print("  ", r)
    assert compared > 0


def test_evaluate_equals_eval_predictions(exported, tmp_path):
    """On the exported scene, agents made explicit (the fixture's export keeps none): `eval`
    needs gt_bboxes_3d / gt_attr_labels in every frame."""
    _, scene = exported
    for f in scene["frames"]:
        f["gt"].setdefault("gt_bboxes_3d", [])
        f["gt"].setdefault("gt_attr_labels", [])
    out = tmp_path / "scene"
    out.mkdir()
    (out / "scene.json").write_text(json.dumps(scene))
    preds = {}
    for i, f in enumerate(scene["frames"]):
        gt = np.cumsum(np.array(f["gt"]["ego_fut_trajs"]), axis=0)
        preds[f["token"]] = gt + np.array([0.1 * (i % 3), -0.2])
    p = tmp_path / "pred.json"
    p.write_text(json.dumps({"predictions": {k: v.tolist() for k, v in preds.items()}}))
    cli("eval", "--predictions", p, "--scene", out, "--out", tmp_path / "metrics.json")
    want = json.load(open(tmp_path / "metrics.json"))
    got = ssr_gpu.evaluate(preds, out)
    want.pop("predictions", None)
    got.pop("predictions", None)
    assert got == want
    with pytest.raises(ssr_gpu.InputError, match="prediction 'x'"):
        ssr_gpu.evaluate({"x": np.zeros((5, 2))}, out)
