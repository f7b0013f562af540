#!/usr/bin/env python3
"""Export nuScenes keyframes to the ssr-gpu scene directory format (io.md §4).

Two sources:

  python tools/export_nuscenes.py --infos vad_nuscenes_infos_temporal_val.pkl --dataroot data/nuscenes --out DIR
  python tools/export_nuscenes.py --dataroot data/nuscenes --version v1.0-mini --out DIR [--scenes scene-0103 …]

* ``--infos``: VAD's info pickle (``{'infos': [...], 'metadata': ...}`` or a bare list), as written
  by VAD's ``vad_nuscenes_converter.py``. Calibration (``cam_intrinsic``, ``sensor2lidar_*``),
  ``can_bus`` slots 7–15 and the ground truth come from it unchanged.
* ``--dataroot`` alone: the official nuscenes-devkit (``pip install nuscenes-devkit``, imported only
  then). Calibration is built as ssr-head.md §5.3 describes, can_bus slots 7–15 from the CAN bus
  expansion (``can_bus/`` under the dataroot) as §5.4 describes, and the ego ground truth of §5.5.
  Agent ground truth (boxes, attributes) is exported only from ``--infos``.

The can_bus written is the **absolute** vector the model sees (the "after get_data_info" column of
ssr-head.md §5.4): slots 0–2 ``ego2global_translation`` and 3–6 ``ego2global_rotation`` (w, x, y, z)
of the LIDAR_TOP keyframe, 7–15 as in the info pkl, 16/17 the yaw in radians/degrees in [0, 2π) /
[0, 360). Image paths are written absolute (default) or the images are copied / symlinked into
DIR (``--images copy|symlink``).

The pure functions (quaternion_yaw, assemble_can_bus, lidar2img, info_to_frame, …) need only numpy
and are tested in tools/tests/test_export.py.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import shutil
import sys

import numpy as np

CAMERA_NAMES = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT",
                "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
COMMANDS = ["right", "left", "straight"]           # one-hot index 0, 1, 2 (ssr-head.md §2.3)
CLASSES = ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
           "motorcycle", "bicycle", "pedestrian", "traffic_cone"]
PC_RANGE = (-15.0, -30.0, -2.0, 15.0, 30.0, 2.0)
MODEL_W, MODEL_H = 640.0, 360.0


# ------------------------------------------------------------------------------------------------
# geometry

def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z) (normalised first, as pyquaternion does)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=np.float64)


def quaternion_yaw(q) -> float:
    """nuScenes ``quaternion_yaw``: atan2 of the rotated x axis, radians in (−π, π]."""
    v = quat_to_matrix(q) @ np.array([1.0, 0.0, 0.0])
    return math.atan2(v[1], v[0])


def patch_angle_deg(q) -> float:
    """Yaw in degrees in [0, 360) (bev-encoder.md §1.2: +360 if negative)."""
    deg = quaternion_yaw(q) / math.pi * 180.0
    if deg < 0:
        deg += 360.0
    return deg


def assemble_can_bus(info_can_bus, ego2global_translation, ego2global_rotation) -> list:
    """The absolute 18-d can_bus the model sees (ssr-head.md §5.4 "after get_data_info").

    Slots 7–15 come from ``info_can_bus`` (the info pkl / CAN bus vector; ``None`` → zeros);
    0–2, 3–6, 16, 17 are overwritten from the LIDAR_TOP keyframe's ego2global pose."""
    cb = np.zeros(18, dtype=np.float64) if info_can_bus is None else np.array(info_can_bus, dtype=np.float64).copy()
    if cb.shape != (18,):
        raise ValueError(f"can_bus must have 18 values, got {cb.shape}")
    t = np.asarray(ego2global_translation, dtype=np.float64)
    q = np.asarray(ego2global_rotation, dtype=np.float64)
    if t.shape != (3,) or q.shape != (4,):
        raise ValueError("ego2global_translation must be [3] and ego2global_rotation [4] (w, x, y, z)")
    cb[0:3] = t
    cb[3:7] = q
    deg = patch_angle_deg(q)
    cb[16] = deg / 180.0 * math.pi
    cb[17] = deg
    return [float(v) for v in cb]


def lidar2img(K, sensor2lidar_rotation, sensor2lidar_translation, width, height) -> np.ndarray:
    """S·K4·lidar2cam, S = diag(640/W, 360/H, 1, 1) (bev-encoder.md §1.2; same formula as the
    engine's src/io/scene.rs)."""
    R = np.linalg.inv(np.asarray(sensor2lidar_rotation, dtype=np.float64))
    t = np.asarray(sensor2lidar_translation, dtype=np.float64)
    l2c = np.eye(4)
    l2c[:3, :3] = R
    l2c[:3, 3] = -R @ t
    K4 = np.eye(4)
    K4[:3, :3] = np.asarray(K, dtype=np.float64)
    S = np.diag([MODEL_W / width, MODEL_H / height, 1.0, 1.0])
    return S @ K4 @ l2c


def sensor2lidar(c2e_t, c2e_q, e2g_cam_t, e2g_cam_q, e2g_lid_t, e2g_lid_q, l2e_t, l2e_q):
    """Camera → keyframe-LiDAR (R_cl, t_cl) including ego motion (ssr-head.md §5.3)."""
    R_c2e, R_e2g_c, R_e2g_l, R_l2e = (quat_to_matrix(q) for q in (c2e_q, e2g_cam_q, e2g_lid_q, l2e_q))
    t_c2e, t_e2g_c, t_e2g_l, t_l2e = (np.asarray(v, dtype=np.float64) for v in (c2e_t, e2g_cam_t, e2g_lid_t, l2e_t))
    R = R_l2e.T @ R_e2g_l.T @ R_e2g_c @ R_c2e
    t = R_l2e.T @ (R_e2g_l.T @ (R_e2g_c @ t_c2e + t_e2g_c - t_e2g_l) - t_l2e)
    return R, t


def command_from_onehot(v) -> str:
    """First nonzero entry: 0 right, 1 left, 2 straight."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    nz = np.flatnonzero(a)
    if a.shape != (3,) or nz.size == 0:
        raise ValueError(f"command must be a nonzero one-hot [3], got {a.tolist()}")
    return COMMANDS[int(nz[0])]


def command_from_future(fut_positions_x_last: float) -> str:
    """VAD's rule from the last (6th) future position's x: ≥ 2 m right, ≤ −2 m left, else straight."""
    if fut_positions_x_last >= 2.0:
        return "right"
    if fut_positions_x_last <= -2.0:
        return "left"
    return "straight"


def limit_yaw(yaw, offset=0.5, period=2 * math.pi):
    return yaw - np.floor(yaw / period + offset) * period


# ------------------------------------------------------------------------------------------------
# info dict → scene.json frame

def _list(a, shape=None):
    a = np.asarray(a, dtype=np.float64)
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"expected shape {tuple(shape)}, got {a.shape}")
    return a.tolist()


def gt_from_info(info) -> dict | None:
    """io.md §4 ``gt`` from a VAD info dict, after the test pipeline's agent filters
    (ssr-head.md §6.1): num_lidar_pts > 0, centre strictly inside the ±15 m × ±30 m BEV, class in
    the 10 detection classes, yaw wrapped by limit_yaw; z moved to the box bottom (origin
    (0.5, 0.5, 0.5) → (0.5, 0.5, 0)); NaN velocities → 0."""
    if "gt_ego_fut_trajs" not in info:
        return None
    gt = {
        "ego_fut_trajs": _list(np.asarray(info["gt_ego_fut_trajs"]).reshape(6, 2)),
        "ego_fut_masks": _list(np.asarray(info["gt_ego_fut_masks"]).reshape(6)),
    }
    if "fut_valid_flag" in info:
        gt["fut_valid_flag"] = bool(info["fut_valid_flag"])
    if "gt_boxes" in info:
        boxes = np.asarray(info["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        n = boxes.shape[0]
        names = list(info.get("gt_names", ["car"] * n))
        vel = np.nan_to_num(np.asarray(info.get("gt_velocity", np.zeros((n, 2))), dtype=np.float64).reshape(n, 2))
        npts = np.asarray(info.get("num_lidar_pts", np.ones(n)), dtype=np.float64).reshape(n)
        labels = np.array([CLASSES.index(x) if x in CLASSES else -1 for x in names], dtype=np.int64)
        x, y = boxes[:, 0], boxes[:, 1]
        mask = (npts > 0) & (labels >= 0) & (x > PC_RANGE[0]) & (y > PC_RANGE[1]) & (x < PC_RANGE[3]) & (y < PC_RANGE[4])
        b = boxes[mask].copy()
        b[:, 2] -= 0.5 * b[:, 5]
        b[:, 6] = limit_yaw(b[:, 6])
        gt["gt_bboxes_3d"] = _list(np.concatenate([b, vel[mask]], axis=1).reshape(-1, 9))
        if "gt_agent_fut_trajs" in info:
            parts = [np.asarray(info["gt_agent_fut_trajs"], dtype=np.float64).reshape(n, 12),
                     np.asarray(info["gt_agent_fut_masks"], dtype=np.float64).reshape(n, 6),
                     np.asarray(info["gt_agent_fut_goal"], dtype=np.float64).reshape(n, 1),
                     np.asarray(info["gt_agent_lcf_feat"], dtype=np.float64).reshape(n, 9),
                     np.asarray(info["gt_agent_fut_yaw"], dtype=np.float64).reshape(n, 6)]
            gt["gt_attr_labels"] = _list(np.concatenate(parts, axis=1)[mask].reshape(-1, 34))
    return gt


def resolve_image(data_path: str, dataroot: str | None) -> str:
    """VAD stores paths like './data/nuscenes/samples/CAM_FRONT/x.jpg': with a dataroot, keep the
    part from 'samples/' (or 'sweeps/') and join it to the dataroot."""
    p = data_path.replace("\\", "/")
    if dataroot:
        for key in ("samples/", "sweeps/"):
            i = p.find(key)
            if i >= 0:
                return os.path.join(dataroot, p[i:])
        if not os.path.isabs(p):
            return os.path.join(dataroot, p)
    return p


def info_to_frame(info: dict, dataroot: str | None = None) -> dict:
    """One io.md §4 frame from a VAD info dict (image paths resolved, not yet made relative)."""
    cams = info["cams"]
    missing = [c for c in CAMERA_NAMES if c not in cams]
    if missing:
        raise ValueError(f"sample {info.get('token')}: cameras missing: {missing}")
    if "gt_ego_fut_cmd" in info:
        command = command_from_onehot(info["gt_ego_fut_cmd"])
    else:
        command = "straight"
    frame = {
        "token": str(info["token"]),
        "scene_token": str(info["scene_token"]),
        "timestamp_us": int(info["timestamp"]),
        "command": command,
        "can_bus": assemble_can_bus(info.get("can_bus"), info["ego2global_translation"], info["ego2global_rotation"]),
        "cameras": [{
            "name": c,
            "image": resolve_image(cams[c]["data_path"], dataroot),
            "intrinsic": _list(cams[c]["cam_intrinsic"], (3, 3)),
            "sensor2lidar_rotation": _list(cams[c]["sensor2lidar_rotation"], (3, 3)),
            "sensor2lidar_translation": _list(np.asarray(cams[c]["sensor2lidar_translation"]).reshape(-1), (3,)),
        } for c in CAMERA_NAMES],
    }
    gt = gt_from_info(info)
    if gt is not None:
        frame["gt"] = gt
    return frame


def validate_frame(frame: dict):
    """Finite numbers and the right lengths, so the engine never sees NaN."""
    def finite(name, v):
        a = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frame {frame['token']}: {name} has non-finite values")
    finite("can_bus", frame["can_bus"])
    if len(frame["can_bus"]) != 18:
        raise ValueError(f"frame {frame['token']}: can_bus must have 18 values")
    for cam in frame["cameras"]:
        for k in ("intrinsic", "sensor2lidar_rotation", "sensor2lidar_translation"):
            finite(f"{cam['name']}.{k}", cam[k])


def infos_to_scene(infos, dataroot=None, scenes=None, max_frames=None) -> dict:
    """scene.json content from a list of info dicts (order kept; optional scene-token filter)."""
    frames = []
    for info in infos:
        if scenes and info["scene_token"] not in scenes and info.get("scene_name") not in scenes:
            continue
        f = info_to_frame(info, dataroot)
        validate_frame(f)
        frames.append(f)
        if max_frames and len(frames) >= max_frames:
            break
    if not frames:
        raise ValueError("no frames selected")
    return {"version": 1, "frames": frames}


def load_infos(path: str) -> list:
    with open(path, "rb") as fh:
        data = pickle.load(fh)
    infos = data["infos"] if isinstance(data, dict) and "infos" in data else data
    if not isinstance(infos, list):
        raise ValueError(f"{path}: expected a list of infos or a dict with 'infos'")
    return infos


# ------------------------------------------------------------------------------------------------
# nuscenes-devkit path

def _devkit():
    try:
        from nuscenes.nuscenes import NuScenes  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit("error: the nuScenes path needs the official devkit: pip install nuscenes-devkit "
                         f"(or pass --infos FILE.pkl) [{e}]")
    return NuScenes


def can_bus_from_messages(pose_msgs, sample_timestamp) -> list:
    """ssr-head.md §5.4 converter quirk: pos/orientation from the last pose with utime ≤ t,
    accel/rotation_rate/vel from the loop variable (first message after t, or the last one).
    Returns the 18-d info-pkl vector (slots 16/17 zero)."""
    if not pose_msgs:
        return [0.0] * 18
    last = pose_msgs[0]
    i = 0
    for i, m in enumerate(pose_msgs):
        if m["utime"] > sample_timestamp:
            break
        last = m
    loop_var = pose_msgs[i]
    vec = list(last["pos"]) + list(last["orientation"])
    rest = {k: v for k, v in loop_var.items() if k not in ("utime", "pos", "orientation")}
    for v in rest.values():
        vec += list(v)
    vec += [0.0, 0.0]
    if len(vec) != 18:
        raise ValueError(f"unexpected CAN pose message layout ({len(vec)} values)")
    return [float(v) for v in vec]


def infos_from_devkit(dataroot, version, scene_names=None):  # pragma: no cover - needs the dataset
    NuScenes = _devkit()
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    try:
        from nuscenes.can_bus.can_bus_api import NuScenesCanBus
        can = NuScenesCanBus(dataroot=dataroot)
    except Exception:  # no CAN expansion: zeros (§5.4)
        can = None
    infos = []
    for scene in nusc.scene:
        if scene_names and scene["name"] not in scene_names:
            continue
        try:
            pose_msgs = can.get_messages(scene["name"], "pose") if can else []
        except Exception:
            pose_msgs = []
        tok = scene["first_sample_token"]
        samples = []
        while tok:
            s = nusc.get("sample", tok)
            samples.append(s)
            tok = s["next"]
        for k, s in enumerate(samples):
            lid = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
            l_cs = nusc.get("calibrated_sensor", lid["calibrated_sensor_token"])
            l_pose = nusc.get("ego_pose", lid["ego_pose_token"])
            info = {"token": s["token"], "scene_token": s["scene_token"], "scene_name": scene["name"],
                    "timestamp": s["timestamp"], "ego2global_translation": l_pose["translation"],
                    "ego2global_rotation": l_pose["rotation"],
                    "can_bus": can_bus_from_messages(pose_msgs, s["timestamp"]), "cams": {}}
            for c in CAMERA_NAMES:
                sd = nusc.get("sample_data", s["data"][c])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                R, t = sensor2lidar(cs["translation"], cs["rotation"], pose["translation"], pose["rotation"],
                                    l_pose["translation"], l_pose["rotation"], l_cs["translation"], l_cs["rotation"])
                info["cams"][c] = {"data_path": os.path.join(dataroot, sd["filename"]),
                                   "cam_intrinsic": cs["camera_intrinsic"],
                                   "sensor2lidar_rotation": R, "sensor2lidar_translation": t}
            # ego GT (§5.5): LIDAR_TOP origin at the next 6 keyframes in the current lidar frame
            R_e2g, R_l2e = quat_to_matrix(l_pose["rotation"]), quat_to_matrix(l_cs["rotation"])
            t_e2g, t_l2e = np.asarray(l_pose["translation"]), np.asarray(l_cs["translation"])
            pos = [np.zeros(3)]
            masks = []
            for j in range(1, 7):
                if k + j < len(samples):
                    fl = nusc.get("sample_data", samples[k + j]["data"]["LIDAR_TOP"])
                    fcs = nusc.get("calibrated_sensor", fl["calibrated_sensor_token"])
                    fp = nusc.get("ego_pose", fl["ego_pose_token"])
                    g = quat_to_matrix(fp["rotation"]) @ np.asarray(fcs["translation"]) + np.asarray(fp["translation"])
                    pos.append(R_l2e.T @ (R_e2g.T @ (g - t_e2g) - t_l2e))
                    masks.append(1.0)
                else:
                    pos.append(pos[-1])
                    masks.append(0.0)
            pos = np.stack(pos)
            info["gt_ego_fut_trajs"] = (pos[1:, :2] - pos[:-1, :2])
            info["gt_ego_fut_masks"] = np.array(masks)
            info["fut_valid_flag"] = bool(k + 6 < len(samples))
            cmd = command_from_future(pos[6, 0])
            info["gt_ego_fut_cmd"] = np.eye(3)[COMMANDS.index(cmd)]
            infos.append(info)
    return infos


# ------------------------------------------------------------------------------------------------
# writing

def place_images(scene: dict, out_dir: str, mode: str):
    """Rewrite image paths: 'absolute' keeps them (made absolute); 'copy'/'symlink' put the files
    under out_dir/images/<camera>/ and write relative paths."""
    for f in scene["frames"]:
        for cam in f["cameras"]:
            src = os.path.abspath(cam["image"])
            if mode == "absolute":
                cam["image"] = src
                continue
            rel = os.path.join("images", cam["name"], os.path.basename(src))
            dst = os.path.join(out_dir, rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            if not os.path.exists(dst):
                if mode == "copy":
                    shutil.copyfile(src, dst)
                else:
                    os.symlink(src, dst)
            cam["image"] = rel.replace(os.sep, "/")


def write_scene(scene: dict, out_dir: str):
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "scene.json"), "w") as fh:
        json.dump(scene, fh, indent=1, allow_nan=False)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--infos", help="VAD info pickle")
    ap.add_argument("--dataroot", help="nuScenes dataroot (images; the devkit path without --infos)")
    ap.add_argument("--version", default="v1.0-mini", help="devkit version (default v1.0-mini)")
    ap.add_argument("--scenes", nargs="*", help="scene names or tokens to keep")
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--images", choices=["absolute", "copy", "symlink"], default="absolute")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.infos:
        infos = load_infos(a.infos)
    elif a.dataroot:
        infos = infos_from_devkit(a.dataroot, a.version, a.scenes)
    else:
        ap.error("give --infos FILE.pkl or --dataroot DIR")
    scene = infos_to_scene(infos, a.dataroot, a.scenes, a.max_frames)
    place_images(scene, a.out, a.images)
    write_scene(scene, a.out)
    print(f"wrote {len(scene['frames'])} frames to {os.path.join(a.out, 'scene.json')}")


if __name__ == "__main__":
    sys.exit(main())
