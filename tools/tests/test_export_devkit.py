"""tools/export_nuscenes.py --dataroot, for real: the nuscenes-devkit loads a synthetic dataroot in
its official table format (tools/make_nuscenes_fixture.py), the expected values come from the
devkit's own API (tests/devkit_expected.py), and the exporter's scene.json is compared field by
field. Both run in the devkit's venv (.venv-devkit, numpy < 2), as subprocesses of this test."""
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

TESTS = os.path.dirname(os.path.abspath(__file__))
TOOLS = os.path.dirname(TESTS)
REPO = os.path.dirname(TOOLS)
DEVKIT_PYTHON = os.path.join(REPO, ".venv-devkit", "bin", "python")
EXPORTER = os.path.join(TOOLS, "export_nuscenes.py")
sys.path.insert(0, TOOLS)

from make_nuscenes_fixture import make_fixture  # noqa: E402


def devkit(*args):
    if not os.access(DEVKIT_PYTHON, os.X_OK):
        pytest.fail(f"{DEVKIT_PYTHON} is missing: the nuscenes-devkit venv is needed for these tests; "
                    "run `bash scripts/setup.sh --python` (it builds .venv-devkit from tools/requirements-devkit.txt)")
    return subprocess.run([DEVKIT_PYTHON, *map(str, args)], capture_output=True, text=True, timeout=300)


def export(out, *args):
    """Runs the exporter in the devkit venv; returns (scene or None, stderr, exit status)."""
    r = devkit(EXPORTER, "--out", out, *args)
    path = os.path.join(out, "scene.json")
    scene = json.load(open(path)) if r.returncode == 0 else None
    return scene, r.stderr, r.returncode


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """data/nuscenes_samples (the dataroot; its path contains 'samples/') and data/can_bus beside it."""
    return make_fixture(str(tmp_path_factory.mktemp("nusc") / "data"), seed=0)


@pytest.fixture(scope="module")
def expected(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("expected") / "expected.json"
    r = devkit(os.path.join(TESTS, "devkit_expected.py"), "--dataroot", data["dataroot"],
               "--can-bus", data["can_bus"], "--out", out)
    assert r.returncode == 0, r.stderr
    return json.load(open(out))["frames"]


@pytest.fixture(scope="module")
def exported(data, tmp_path_factory):
    """The default run: --dataroot only, so the exporter has to find can_bus/ beside the dataroot."""
    assert not os.path.exists(os.path.join(data["dataroot"], "can_bus"))
    scene, err, rc = export(tmp_path_factory.mktemp("out") / "scene", "--dataroot", data["dataroot"])
    assert rc == 0, err
    return scene, err


def by_token(frames):
    return {f["token"]: f for f in frames}


def test_fixture_covers_the_cases(data, expected):
    """The synthetic dataroot exercises what the exporter can get wrong (else the comparisons prove little)."""
    assert "samples/" in data["dataroot"] + "/"
    assert len(expected) == 27 and len({f["scene_name"] for f in expected}) == 3
    cams = [c for f in expected for c in f["cameras"]]
    assert all(c["dt_us"] != 0 for c in cams) and min(c["pose_moved_m"] for c in cams) > 0.01
    cases = {f["facts"]["can_case"] for f in expected}
    assert cases == {"before the first message", "after the last message", "at a message", "inside", "no CAN data"}
    steps = [(a["facts"]["yaw"], b["facts"]["yaw"]) for a, b in zip(expected, expected[1:])
             if a["scene_token"] == b["scene_token"]]
    assert any(ya < 0 <= yb for ya, yb in steps)                            # heading across 0
    assert any(ya > 2.5 and yb < -2.5 for ya, yb in steps)                  # and across ±π
    assert any(f["facts"]["w"] < 0 for f in expected) and any(f["facts"]["w"] > 0 for f in expected)
    assert {f["command"] for f in expected} == {"left", "right", "straight"}
    assert min(abs(abs(f["facts"]["last_future_x"]) - 2.0) for f in expected) > 1e-6   # no ties at ±2 m
    masks = [f["gt"]["ego_fut_masks"] for f in expected]
    assert [1.0] * 6 in masks and any(0.0 in m and 1.0 in m for m in masks) and [0.0] * 6 in masks


def test_fixture_is_deterministic(tmp_path):
    def tables(seed, sub):
        paths = make_fixture(str(tmp_path / sub), seed=seed)
        d = os.path.join(paths["dataroot"], paths["version"])
        out = {t: open(os.path.join(d, t)).read() for t in sorted(os.listdir(d))}
        out["can"] = open(os.path.join(paths["can_bus"], "scene-0061_pose.json")).read()
        return out
    a = tables(0, "a")
    assert a == tables(0, "b")
    c = tables(1, "c")
    assert a["ego_pose.json"] != c["ego_pose.json"] and a["can"] != c["can"]


def test_frames_in_scene_order(expected, exported):
    scene, _ = exported
    assert scene["version"] == 1
    got = [(f["token"], f["scene_token"], f["timestamp_us"]) for f in scene["frames"]]
    assert got == [(f["token"], f["scene_token"], f["timestamp_us"]) for f in expected]


def test_calibration_matches_the_devkit(expected, exported):
    """sensor2lidar with each camera's own ego pose (ssr-head.md §5.3) to 1e-12, intrinsics exact."""
    got = by_token(exported[0]["frames"])
    for want in expected:
        g = got[want["token"]]
        assert [c["name"] for c in g["cameras"]] == [c["name"] for c in want["cameras"]]
        for gc, wc in zip(g["cameras"], want["cameras"]):
            assert gc["intrinsic"] == wc["intrinsic"], (want["token"], wc["name"])
            for k in ("sensor2lidar_rotation", "sensor2lidar_translation"):
                err = np.max(np.abs(np.subtract(gc[k], wc[k])))
                assert err <= 1e-12, (want["token"], wc["name"], k, err)


def test_can_bus_matches_get_data_info(expected, exported):
    """All 18 slots: 0–2 pose, 3–6 [w, w, w, w], 7–15 the CAN pose messages with the converter's
    rule (blacklisted scene: zeros), 16/17 the yaw with the +360 wrap."""
    got = by_token(exported[0]["frames"])
    for want in expected:
        g, w = got[want["token"]]["can_bus"], want["can_bus"]
        assert len(g) == 18
        assert g[0:3] == w[0:3]
        assert g[3:7] == [want["facts"]["w"]] * 4 == w[3:7], want["token"]
        assert g[7:16] == w[7:16], (want["token"], want["facts"]["can_case"])
        assert abs(g[16] - w[16]) <= 1e-12 and abs(g[17] - w[17]) <= 1e-12, want["token"]
        assert 0.0 <= g[16] < 2 * math.pi and 0.0 <= g[17] < 360.0


def test_ego_ground_truth_and_command(expected, exported):
    """§5.5: per-step offsets of the LIDAR_TOP origin, float32 as in the info pkl; masks; command."""
    got = by_token(exported[0]["frames"])
    for want in expected:
        g = got[want["token"]]
        assert g["command"] == want["command"], want["token"]
        gt, wt = g["gt"], want["gt"]
        assert gt["ego_fut_masks"] == wt["ego_fut_masks"] and gt["fut_valid_flag"] is wt["fut_valid_flag"]
        traj = np.array(gt["ego_fut_trajs"])
        assert np.array_equal(traj, traj.astype(np.float32)), "not float32 values"
        assert np.allclose(traj, wt["ego_fut_trajs"], rtol=1e-7, atol=1e-7), want["token"]


def test_image_paths_are_the_dataroots_files(expected, exported):
    got = by_token(exported[0]["frames"])
    for want in expected:
        for gc, wc in zip(got[want["token"]]["cameras"], want["cameras"]):
            assert gc["image"] == wc["image"] and os.path.isfile(gc["image"]), (want["token"], wc["name"])


def test_can_bus_beside_the_dataroot_is_found_and_zeros_are_counted(data, exported):
    _, err = exported
    assert f"CAN bus expansion: {data['can_bus']}" in err
    assert "zeros for 8 of 27 frames" in err and "scene-0161: 8 frame(s)" in err and "blacklist" in err
    assert "scene-0061" not in err.split("warning:")[1]


def copy_can_bus(src, dst, drop=None):
    shutil.copytree(src, dst)
    if drop:
        os.remove(os.path.join(dst, f"{drop}_pose.json"))
    return dst


def test_can_bus_inside_the_dataroot_comes_first(data, expected, tmp_path):
    """DATAROOT/can_bus, here without scene-0061's file: it is used (not the one beside), and that
    scene's frames get zeros in 7–15, counted in the warning."""
    inside = os.path.join(data["dataroot"], "can_bus")
    copy_can_bus(data["can_bus"], inside, drop="scene-0061")
    try:
        scene, err, rc = export(tmp_path / "o", "--dataroot", data["dataroot"])
    finally:
        shutil.rmtree(inside)
    assert rc == 0, err
    assert f"CAN bus expansion: {inside}" in err
    assert "zeros for 18 of 27 frames" in err and "scene-0061: 10 frame(s), not in the expansion" in err
    got = by_token(scene["frames"])
    for want in expected:
        extras = got[want["token"]]["can_bus"][7:16]
        assert extras == ([0.0] * 9 if want["scene_name"] == "scene-0061" else want["can_bus"][7:16])


def test_can_bus_option(data, expected, tmp_path):
    """--can-bus DIR wins over the folder beside the dataroot (here DIR lacks scene-0103)."""
    elsewhere = copy_can_bus(data["can_bus"], tmp_path / "elsewhere" / "can_bus", drop="scene-0103")
    scene, err, rc = export(tmp_path / "o", "--dataroot", data["dataroot"], "--can-bus", elsewhere)
    assert rc == 0, err
    assert "zeros for 17 of 27 frames" in err and "scene-0103: 9 frame(s)" in err
    got = by_token(scene["frames"])
    for want in expected:
        extras = got[want["token"]]["can_bus"][7:16]
        assert extras == ([0.0] * 9 if want["scene_name"] != "scene-0061" else want["can_bus"][7:16])


def test_unreadable_can_file_is_an_error(data, tmp_path):
    bad = copy_can_bus(data["can_bus"], tmp_path / "bad" / "can_bus")
    path = os.path.join(bad, "scene-0103_pose.json")
    with open(path, "r+") as fh:
        fh.truncate(1000)
    scene, err, rc = export(tmp_path / "o", "--dataroot", data["dataroot"], "--can-bus", bad)
    assert rc == 1 and f"error: {path}" in err and "Traceback" not in err
    assert not os.path.exists(tmp_path / "o")


def test_missing_image_is_an_error_naming_frame_and_camera(tmp_path):
    paths = make_fixture(str(tmp_path / "data"), seed=0)
    samples = json.load(open(os.path.join(paths["dataroot"], paths["version"], "sample.json")))
    sample_data = json.load(open(os.path.join(paths["dataroot"], paths["version"], "sample_data.json")))
    victim = samples[13]["token"]
    sd = next(r for r in sample_data if r["sample_token"] == victim and r["is_key_frame"]
              and "/CAM_BACK_LEFT/" in r["filename"])
    os.remove(os.path.join(paths["dataroot"], sd["filename"]))
    scene, err, rc = export(tmp_path / "o", "--dataroot", paths["dataroot"])
    assert rc == 1 and "Traceback" not in err
    assert f"frame {victim} camera CAM_BACK_LEFT: image not found" in err and "1 image(s) missing" in err
    assert not os.path.exists(tmp_path / "o")


def test_no_can_bus_anywhere_gives_zeros_and_a_warning(tmp_path):
    paths = make_fixture(str(tmp_path / "data"), seed=0)
    shutil.rmtree(paths["can_bus"])
    scene, err, rc = export(tmp_path / "o", "--dataroot", paths["dataroot"])
    assert rc == 0, err
    assert "warning: no CAN bus expansion in" in err and "zeros for 27 of 27 frames" in err and "--can-bus DIR" in err
    assert all(f["can_bus"][7:16] == [0.0] * 9 for f in scene["frames"])
