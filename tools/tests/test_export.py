"""Pure functions of tools/export_nuscenes.py and its --infos path (numpy only; no dataset needed).
The --dataroot (nuscenes-devkit) path is tested in test_export_devkit.py."""
import json
import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

TOOLS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, TOOLS)

import export_nuscenes as ex  # noqa: E402


def quat_z(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@pytest.mark.parametrize("yaw", [0.0, 0.3, 1.1, math.pi - 1e-9, -0.4, -2.5, 4.3])
def test_quaternion_yaw_of_pure_z_rotation(yaw):
    want = math.atan2(math.sin(yaw), math.cos(yaw))
    assert ex.quaternion_yaw(quat_z(yaw)) == pytest.approx(want, abs=1e-12)
    deg = ex.patch_angle_deg(quat_z(yaw))
    assert 0.0 <= deg < 360.0
    assert deg == pytest.approx(math.degrees(yaw) % 360.0, abs=1e-9)


def test_quaternion_yaw_ignores_pitch_and_roll_like_the_devkit():
    # rotate x-axis: yaw = atan2 of its xy projection, for a tilted rotation too
    q = np.array([0.9, 0.1, -0.2, 0.37])
    q = q / np.linalg.norm(q)
    v = ex.quat_to_matrix(q) @ [1, 0, 0]
    assert ex.quaternion_yaw(q) == pytest.approx(math.atan2(v[1], v[0]))
    R = ex.quat_to_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def test_can_bus_assembly():
    pkl = [1.0, 2.0, 3.0, 0.5, 0.5, 0.5, 0.5] + [0.21, -0.08, 9.79, 0.002, -0.003, 0.04, 5.0, 0.12, 0.0] + [0.0, 0.0]
    t = [611.835, 1642.291, 0.0]
    q = quat_z(-0.5)                     # negative yaw: degrees shifted by 360
    cb = ex.assemble_can_bus(pkl, t, q)
    assert len(cb) == 18
    assert cb[0:3] == t
    assert cb[3:7] == [q[0]] * 4          # the original's quirk: w, four times (ssr-head.md §5.4)
    assert cb[7:16] == pkl[7:16]          # slots 7–15 unchanged
    assert cb[17] == pytest.approx(360.0 - math.degrees(0.5))
    assert cb[16] == pytest.approx(cb[17] / 180.0 * math.pi)
    assert 0.0 <= cb[16] < 2 * math.pi
    # no CAN data: zeros in 7–15
    cb = ex.assemble_can_bus(None, t, quat_z(1.1))
    assert cb[7:16] == [0.0] * 9 and cb[17] == pytest.approx(math.degrees(1.1))
    with pytest.raises(ValueError):
        ex.assemble_can_bus([0.0] * 17, t, q)


def test_can_bus_matches_the_reference_generator():
    from reference.generator import make_can_bus
    pos, yaw = (611.835, 1642.291, 0.0), 4.3
    want = make_can_bus(pos, yaw)
    # the exporter gets the ego pose's rotation (w, x, y, z); both write its w four times in 3–6
    got = ex.assemble_can_bus(want, pos, quat_z(yaw))
    assert got[3:7] == want[3:7] == [math.cos(yaw / 2)] * 4
    assert got[:3] + got[7:] == pytest.approx(want[:3] + want[7:], abs=1e-9)


def test_can_bus_w_is_not_normalised_as_numpy_does_it():
    # float(Quaternion(q)) is q[0] as stored; pyquaternion normalises only for the rotation matrix
    q = [0.5, 0.5, 0.5, 0.50001]
    cb = ex.assemble_can_bus(None, [0.0, 0.0, 0.0], q)
    assert cb[3:7] == [0.5] * 4


def test_can_bus_from_messages_quirk():
    msgs = [{"accel": [i, 0, 0], "orientation": [1, 0, 0, 0], "pos": [10 * i, 0, 0], "rotation_rate": [0, 0, i],
             "utime": 100 * i, "vel": [i, 0, 0]} for i in range(5)]
    v = ex.can_bus_from_messages(msgs, 250)
    assert v[0] == 20.0                   # pos from the last message with utime <= t (i = 2)
    assert v[7] == 3.0 and v[12] == 3.0 and v[13] == 3.0   # accel/rot/vel from the first after (i = 3)
    v = ex.can_bus_from_messages(msgs, 10_000)
    assert v[0] == 40.0 and v[7] == 4.0
    assert ex.can_bus_from_messages([], 0) == [0.0] * 18


def test_can_bus_from_messages_takes_the_key_order_of_the_last_message():
    # slots 7–15 in the order of the message's keys after utime/pos/orientation (ssr-head.md §5.4)
    m = {"utime": 5, "pos": [1, 2, 3], "orientation": [1, 0, 0, 0], "vel": [7, 8, 9], "accel": [1, 1, 1],
         "rotation_rate": [4, 5, 6]}
    assert ex.can_bus_from_messages([m], 10)[7:16] == [7, 8, 9, 1, 1, 1, 4, 5, 6]


def test_resolve_image_keeps_the_nuscenes_tail():
    # a dataroot whose own path contains "samples/" (the old bug: …/samples/samples/…)
    root = "/data/nuscenes_samples"
    for vad in ("./data/nuscenes/samples/CAM_FRONT/x.jpg", "/old/nuscenes_samples/samples/CAM_FRONT/x.jpg",
                "data\\nuscenes\\samples\\CAM_FRONT\\x.jpg", "/data/nuscenes_samples/samples/CAM_FRONT/x.jpg"):
        assert ex.resolve_image(vad, root) == "/data/nuscenes_samples/samples/CAM_FRONT/x.jpg", vad
    assert ex.resolve_image("x/sweeps/CAM_BACK/y.jpg", root) == "/data/nuscenes_samples/sweeps/CAM_BACK/y.jpg"
    assert ex.resolve_image("images/a.jpg", root) == "/data/nuscenes_samples/images/a.jpg"
    assert ex.resolve_image("/abs/a.jpg", root) == "/abs/a.jpg"
    assert ex.resolve_image("./data/nuscenes/samples/CAM_FRONT/x.jpg", None) == "./data/nuscenes/samples/CAM_FRONT/x.jpg"


def test_find_can_bus_dir(tmp_path):
    root = tmp_path / "data" / "nuscenes"
    root.mkdir(parents=True)
    assert ex.find_can_bus_dir(str(root), None) is None
    beside = tmp_path / "data" / "can_bus"
    beside.mkdir()
    assert ex.find_can_bus_dir(str(root), None) == str(beside)
    (root / "can_bus").mkdir()
    assert ex.find_can_bus_dir(str(root), None) == str(root / "can_bus")      # inside first
    other = tmp_path / "x" / "can_bus"
    other.mkdir(parents=True)
    assert ex.find_can_bus_dir(str(root), str(other)) == str(other)
    assert ex.find_can_bus_dir(str(root), str(other.parent)) == str(other)     # VAD's --canbus ./data
    (tmp_path / "wrong").mkdir()
    with pytest.raises(ex.ExportError, match="--can-bus .*wrong"):
        ex.find_can_bus_dir(str(root), str(tmp_path / "wrong"))


def test_lidar2img_hand_case_same_as_rust():
    # the hand case of tests/scene_input.rs::lidar2img_equals_hand_computation
    K = [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]]
    R = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    t = [0.0, 1.0, -0.5]
    want = np.array([[400.0, 320.0, 0.0, -320.0], [0.0, 180.0, -400.0, -380.0], [0.0, 1.0, 0.0, -1.0], [0, 0, 0, 1]])
    assert np.allclose(ex.lidar2img(K, R, t, 1600, 900), want, atol=1e-12)
    p = ex.lidar2img(K, R, t, 1600, 900) @ [0.0, 11.0, -0.5, 1.0]
    assert p[0] / p[2] == pytest.approx(320.0) and p[1] / p[2] == pytest.approx(180.0)


def test_lidar2img_matches_reference_rig():
    from reference.generator import _RIG, _rot_x, _rot_z, build_lidar2img
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    want = build_lidar2img()
    for c, (_n, az, t, pitch, roll, (fx, fy, cx, cy)) in enumerate(_RIG):
        R = _rot_z(math.radians(az)) @ base @ _rot_x(pitch) @ _rot_z(roll)
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        assert np.allclose(ex.lidar2img(K, R, t, 1600, 900), want[c], rtol=1e-12, atol=1e-9)


def test_sensor2lidar_identity_ego_motion():
    # no ego motion between camera and lidar timestamps: R_cl = R_l2eᵀ R_c2e, t_cl = R_l2eᵀ (t_c2e − t_l2e)
    c2e_q, l2e_q = quat_z(0.3), quat_z(-1.0)
    c2e_t, l2e_t = [1.0, 0.2, 1.5], [0.9, 0.0, 1.8]
    pose_q, pose_t = quat_z(2.0), [100.0, 50.0, 0.0]
    R, t = ex.sensor2lidar(c2e_t, c2e_q, pose_t, pose_q, pose_t, pose_q, l2e_t, l2e_q)
    Rl = ex.quat_to_matrix(l2e_q)
    assert np.allclose(R, Rl.T @ ex.quat_to_matrix(c2e_q))
    assert np.allclose(t, Rl.T @ (np.array(c2e_t) - l2e_t))
    # ego moved 2 m forward (ego x) between the lidar and the camera timestamps
    R_e = ex.quat_to_matrix(pose_q)
    cam_pose_t = np.array(pose_t) + R_e @ [2.0, 0.0, 0.0]
    R2, t2 = ex.sensor2lidar(c2e_t, c2e_q, cam_pose_t, pose_q, pose_t, pose_q, l2e_t, l2e_q)
    assert np.allclose(R2, R)
    assert np.allclose(t2, Rl.T @ (np.array(c2e_t) + [2.0, 0.0, 0.0] - l2e_t))


def test_command_rules():
    assert ex.command_from_onehot([1, 0, 0]) == "right"
    assert ex.command_from_onehot([0, 1, 0]) == "left"
    assert ex.command_from_onehot([0, 0, 1]) == "straight"
    with pytest.raises(ValueError):
        ex.command_from_onehot([0, 0, 0])
    assert ex.command_from_future(2.0) == "right" and ex.command_from_future(-2.5) == "left"
    assert ex.command_from_future(1.9) == "straight"


def synthetic_info(i, scene="scene-tok-a"):
    rng = np.random.default_rng(i)
    cams = {}
    for c, name in enumerate(ex.CAMERA_NAMES):
        az = c * math.pi / 3
        R = np.array([[math.cos(az), 0, -math.sin(az)], [math.sin(az), 0, math.cos(az)], [0, -1, 0]])
        cams[name] = {"data_path": f"./data/nuscenes/samples/{name}/n015-{i}-{name}.jpg", "type": name,
                      "cam_intrinsic": np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]),
                      "sensor2lidar_rotation": R, "sensor2lidar_translation": np.array([0.01 * c, 0.7, -0.3])}
    n = 5
    boxes = np.zeros((n, 7))
    boxes[:, 0] = [1.0, 20.0, -3.0, 2.0, 0.0]        # box 1 outside x range
    boxes[:, 1] = [5.0, 0.0, -29.0, 10.0, 30.0]      # box 4 on the y border (strict) → dropped
    boxes[:, 2] = 0.5
    boxes[:, 3:6] = [1.9, 4.5, 1.6]
    boxes[:, 6] = [0.1, 0.0, 7.0, -4.0, 0.0]
    return {
        "token": f"sample-{i}", "scene_token": scene, "timestamp": 1533151603547590 + 500000 * i,
        "ego2global_translation": [600.0 + i, 1600.0, 0.0], "ego2global_rotation": quat_z(1.1),
        "can_bus": np.concatenate([np.zeros(7), rng.normal(size=9), np.zeros(2)]),
        "cams": cams,
        "gt_ego_fut_trajs": np.tile([[0.0, 2.5]], (6, 1)).astype(np.float32),
        "gt_ego_fut_masks": np.ones(6, dtype=np.float32), "gt_ego_fut_cmd": np.array([0, 1, 0.0]),
        "fut_valid_flag": True,
        "gt_boxes": boxes, "gt_names": np.array(["car", "car", "pedestrian", "movable_object.debris", "car"]),
        "gt_velocity": np.array([[1.0, 0.0], [0, 0], [np.nan, np.nan], [0, 0], [0, 0]]),
        "num_lidar_pts": np.array([10, 5, 3, 4, 0]),
        "gt_agent_fut_trajs": rng.normal(size=(n, 6, 2)), "gt_agent_fut_masks": np.ones((n, 6)),
        "gt_agent_fut_goal": np.arange(n, dtype=float), "gt_agent_lcf_feat": rng.normal(size=(n, 9)),
        "gt_agent_fut_yaw": rng.normal(size=(n, 6)),
    }


def write_pkl(tmp_path, infos):
    pkl = tmp_path / "infos.pkl"
    with open(pkl, "wb") as fh:
        pickle.dump({"infos": infos, "metadata": {"version": "v1.0-trainval"}}, fh)
    return pkl


def make_images(root, infos):
    for info in infos:
        for name, cam in info["cams"].items():
            p = root / "samples" / name / os.path.basename(cam["data_path"])
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"jpeg")


def test_info_pickle_to_scene_json(tmp_path, capsys):
    infos = [synthetic_info(i) for i in range(3)] + [synthetic_info(9, scene="other")]
    pkl = write_pkl(tmp_path, infos)
    root = tmp_path / "nuscenes_samples"          # contains "samples/": paths must not double it
    make_images(root, infos)
    out = tmp_path / "scene"
    assert ex.main(["--infos", str(pkl), "--dataroot", str(root), "--scenes", "scene-tok-a", "--out", str(out)]) == 0
    assert "warning" not in capsys.readouterr().err
    scene = json.loads((out / "scene.json").read_text())
    assert scene["version"] == 1 and len(scene["frames"]) == 3
    f = scene["frames"][1]
    assert f["token"] == "sample-1" and f["scene_token"] == "scene-tok-a"
    assert f["timestamp_us"] == 1533151603547590 + 500000
    assert f["command"] == "left"
    assert [c["name"] for c in f["cameras"]] == ex.CAMERA_NAMES
    assert f["cameras"][2]["image"] == str(root / "samples/CAM_FRONT_LEFT/n015-1-CAM_FRONT_LEFT.jpg")
    assert np.allclose(f["cameras"][0]["intrinsic"], infos[1]["cams"]["CAM_FRONT"]["cam_intrinsic"])
    assert f["can_bus"][0:3] == [601.0, 1600.0, 0.0]
    assert f["can_bus"][3:7] == [math.cos(1.1 / 2)] * 4
    assert f["can_bus"][7:16] == pytest.approx(list(infos[1]["can_bus"][7:16]))
    assert f["can_bus"][17] == pytest.approx(math.degrees(1.1))
    gt = f["gt"]
    assert np.asarray(gt["ego_fut_trajs"]).shape == (6, 2) and gt["fut_valid_flag"] is True
    # boxes 0 and 2 survive (1: x out of range, 3: not a detection class, 4: no lidar points)
    b = np.asarray(gt["gt_bboxes_3d"])
    assert b.shape == (2, 9)
    assert b[0, 2] == pytest.approx(0.5 - 0.8)                  # bottom centre
    assert b[1, 6] == pytest.approx(7.0 - 2 * math.pi)          # limit_yaw
    assert b[1, 7:9].tolist() == [0.0, 0.0]                     # NaN velocity → 0
    a = np.asarray(gt["gt_attr_labels"])
    assert a.shape == (2, 34)
    assert np.allclose(a[1, 0:12], infos[1]["gt_agent_fut_trajs"][2].reshape(12))
    assert a[1, 18] == 2.0
    assert np.allclose(a[1, 19:28], infos[1]["gt_agent_lcf_feat"][2])


def test_non_finite_values_are_rejected():
    info = synthetic_info(0)
    info["cams"]["CAM_BACK"]["cam_intrinsic"] = np.full((3, 3), np.nan)
    with pytest.raises(ValueError, match="CAM_BACK.intrinsic"):
        ex.infos_to_scene([info])
    info = synthetic_info(0)
    del info["cams"]["CAM_BACK_LEFT"]
    with pytest.raises(ValueError, match="CAM_BACK_LEFT"):
        ex.infos_to_scene([info])


def test_info_pickle_missing_image_is_an_error(tmp_path, capsys):
    infos = [synthetic_info(i) for i in range(2)]
    root = tmp_path / "nusc"
    make_images(root, infos)
    os.remove(root / "samples" / "CAM_BACK" / "n015-1-CAM_BACK.jpg")
    out = tmp_path / "scene"
    assert ex.main(["--infos", str(write_pkl(tmp_path, infos)), "--dataroot", str(root), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "frame sample-1 camera CAM_BACK: image not found" in err and "1 image(s) missing" in err
    assert not out.exists()


def test_info_pickle_without_can_data_is_counted(tmp_path, capsys):
    infos = [synthetic_info(i) for i in range(3)]
    infos[1]["can_bus"] = np.zeros(18)            # VAD writes zeros for scenes without CAN data
    del infos[2]["can_bus"]
    root = tmp_path / "nusc"
    make_images(root, infos)
    assert ex.main(["--infos", str(write_pkl(tmp_path, infos)), "--dataroot", str(root),
                    "--out", str(tmp_path / "scene")]) == 0
    err = capsys.readouterr().err
    assert "zeros for 2 of 3 frames" in err and "scene-tok-a: 2 frame(s), no CAN values in the info pkl" in err


def test_devkit_missing_gives_a_clear_error(tmp_path):
    try:
        import nuscenes  # noqa: F401
        pytest.skip("nuscenes-devkit is installed")
    except ImportError:
        pass
    r = subprocess.run([sys.executable, os.path.join(TOOLS, "export_nuscenes.py"), "--dataroot", str(tmp_path),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode != 0 and "nuscenes-devkit" in r.stderr and "scripts/setup.sh --python" in r.stderr
