#!/usr/bin/env python3
"""Export nuScenes keyframes to the ssr-gpu scene directory format (io.md §4).

Two sources:

  .venv/bin/python tools/export_nuscenes.py --infos vad_nuscenes_infos_temporal_val.pkl --dataroot data/nuscenes --out DIR
  .venv-devkit/bin/python tools/export_nuscenes.py --dataroot data/nuscenes --version v1.0-mini --out DIR \
      [--can-bus data/can_bus] [--scenes scene-0103 …]

* ``--infos``: VAD's info pickle (``{'infos': [...], 'metadata': ...}`` or a bare list), as written
  by VAD's ``vad_nuscenes_converter.py``. Calibration (``cam_intrinsic``, ``sensor2lidar_*``),
  ``can_bus`` slots 7–15 and the ground truth come from it unchanged. Image paths are re-rooted at
  ``--dataroot`` (their ``samples/<CHANNEL>/<file>`` tail kept).
* ``--dataroot`` alone: the official nuscenes-devkit (imported only then; it pins numpy < 2, so it
  lives in its own venv, ``.venv-devkit``, made by ``bash scripts/setup.sh --python``). Calibration
  is built as ssr-head.md §5.3 describes, can_bus slots 7–15 from the CAN bus expansion's ``pose``
  messages as §5.4 describes, and the ego ground truth of §5.5. The expansion is looked for in
  ``DATAROOT/can_bus``, then beside the dataroot (``DATAROOT/../can_bus``: SSR's ``data/can_bus``
  next to ``data/nuscenes``), or given with ``--can-bus DIR``. Agent ground truth (boxes,
  attributes) is exported only from ``--infos``.

The can_bus written is the **absolute** vector the model sees (the "after get_data_info" column of
ssr-head.md §5.4): slots 0–2 ``ego2global_translation`` of the LIDAR_TOP keyframe, 3–6 the scalar
part w of its ``ego2global_rotation`` **four times** (the original's quirk, which the trained model
saw), 7–15 as in the info pkl, 16/17 the yaw in radians/degrees in [0, 2π) / [0, 360). Frames whose
slots 7–15 are zeros (no CAN data) are counted in a warning on stderr. Every image path is checked:
a missing image is an error naming the frame and camera (exit 1, nothing written). Image paths are
written absolute (default) or the images are copied / symlinked into DIR (``--images copy|symlink``).

The pure functions (quaternion_yaw, assemble_can_bus, lidar2img, info_to_frame, …) need only numpy
and are tested in tools/tests/test_export.py; the devkit path in tools/tests/test_export_devkit.py.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import re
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
CAN_POSE_KEYS = ("accel", "orientation", "pos", "rotation_rate", "utime", "vel")   # a CAN `pose` message


class ExportError(ValueError):
    """Bad input, reported as `error: …` with exit status 1 (nothing written)."""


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
    0–2, 3–6, 16, 17 are overwritten from the LIDAR_TOP keyframe's ego2global pose. Slots 3–6 get
    the rotation's scalar part w four times: the original does ``can_bus[3:7] = Quaternion(…)``,
    which numpy fills with ``float(q)`` = w (not normalised), and the trained model only saw that."""
    cb = np.zeros(18, dtype=np.float64) if info_can_bus is None else np.array(info_can_bus, dtype=np.float64).copy()
    if cb.shape != (18,):
        raise ValueError(f"can_bus must have 18 values, got {cb.shape}")
    t = np.asarray(ego2global_translation, dtype=np.float64)
    q = np.asarray(ego2global_rotation, dtype=np.float64)
    if t.shape != (3,) or q.shape != (4,):
        raise ValueError("ego2global_translation must be [3] and ego2global_rotation [4] (w, x, y, z)")
    cb[0:3] = t
    cb[3:7] = q[0]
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
    """An image path re-rooted at the dataroot. nuScenes names every image
    ``samples/<CHANNEL>/<file>`` or ``sweeps/<CHANNEL>/<file>`` relative to its dataroot, and VAD
    stores it behind its own root ('./data/nuscenes/samples/CAM_FRONT/x.jpg'). With a dataroot,
    those last three components are joined to it; whatever the prefix (or the dataroot's own
    path, e.g. '…/nuscenes_samples/') contains does not matter. Other relative paths are joined to
    the dataroot, absolute ones kept. Without a dataroot the path is kept as it is."""
    p = data_path.replace("\\", "/")
    if dataroot:
        parts = [c for c in p.split("/") if c]
        if len(parts) >= 3 and parts[-3] in ("samples", "sweeps"):
            return os.path.join(dataroot, *parts[-3:])
        if not os.path.isabs(p):
            return os.path.join(dataroot, p)
    return p


def check_images(scene: dict):
    """Every image the scene names must be a file; the missing ones are listed by frame and camera."""
    missing = [(f["token"], c["name"], c["image"]) for f in scene["frames"] for c in f["cameras"]
               if not os.path.isfile(c["image"])]
    if missing:
        lines = [f"frame {tok} camera {cam}: image not found: {path}" for tok, cam, path in missing[:6]]
        more = f"\n  … and {len(missing) - 6} more" if len(missing) > 6 else ""
        raise ExportError(f"{len(missing)} image(s) missing (check --dataroot):\n  " + "\n  ".join(lines) + more)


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
        raise SystemExit("error: the --dataroot path needs the official nuscenes-devkit, which pins numpy < 2 and "
                         "so has its own venv: run `bash scripts/setup.sh --python`, then "
                         "`.venv-devkit/bin/python tools/export_nuscenes.py --dataroot …` "
                         f"(or pass --infos FILE.pkl) [{e}]")
    return NuScenes


def can_bus_from_messages(pose_msgs, sample_timestamp) -> list:
    """ssr-head.md §5.4 converter quirk: pos/orientation from the last pose with utime ≤ t (the
    first message if none is), accel/rotation_rate/vel from the loop variable (the first message
    after t, or the last one), in the message's key order. Returns the 18-d info-pkl vector (slots
    16/17 zero); no messages give 18 zeros."""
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
    for k in last:                      # keys of `last`, values of the loop variable, as the converter
        if k not in ("utime", "pos", "orientation"):
            vec += list(loop_var[k])
    vec += [0.0, 0.0]
    if len(vec) != 18:
        raise ValueError(f"unexpected CAN pose message layout ({len(vec)} values)")
    return [float(v) for v in vec]


def find_can_bus_dir(dataroot: str, explicit: str | None) -> str | None:
    """The CAN bus expansion folder: ``--can-bus DIR`` (the ``can_bus`` folder itself, or a folder
    holding it as VAD's ``--canbus ./data``), else ``DATAROOT/can_bus``, else ``DATAROOT/../can_bus``
    (SSR's data/can_bus beside data/nuscenes). None when there is none. The devkit reads the
    expansion from a folder named ``can_bus``, so that is what is returned."""
    if explicit:
        for cand in (os.path.join(explicit, "can_bus"), explicit):
            if os.path.isdir(cand) and os.path.basename(os.path.normpath(cand)) == "can_bus":
                return os.path.abspath(cand)
        raise ExportError(f"--can-bus {explicit}: not a folder named can_bus, nor one holding can_bus/ "
                          "(the nuScenes CAN bus expansion unpacks as can_bus/scene-NNNN_pose.json …)")
    root = os.path.abspath(dataroot)
    for cand in (os.path.join(root, "can_bus"), os.path.join(os.path.dirname(root), "can_bus")):
        if os.path.isdir(cand):
            return cand
    return None


def scene_pose_messages(can, can_dir: str | None, scene_name: str):
    """(CAN `pose` messages of a scene, None) or (None, why there are none). Scenes on the devkit's
    blacklist, scenes the expansion lacks and empty message lists have none (the converter writes
    zeros for them); a file that is there but unreadable or of another layout is an error."""
    if can is None:
        return None, "no CAN bus expansion found"
    if not re.match(r"^scene-\d{4}$", scene_name):
        return None, "scene name is not of the form scene-NNNN, which the expansion uses"
    if int(scene_name[-4:]) in can.can_blacklist:
        return None, "no CAN data (on the devkit's CAN blacklist)"
    path = os.path.join(can_dir, f"{scene_name}_pose.json")
    if not os.path.isfile(path):
        return None, f"not in the expansion (no {os.path.basename(path)})"
    try:
        msgs = can.get_messages(scene_name, "pose", print_warnings=False)
    except (ValueError, OSError, AssertionError) as e:
        raise ExportError(f"{path}: cannot read the CAN pose messages: {e}") from None
    if not isinstance(msgs, list):
        raise ExportError(f"{path}: expected a list of pose messages, got {type(msgs).__name__}")
    for j, m in enumerate(msgs):
        if not isinstance(m, dict) or set(m) != set(CAN_POSE_KEYS):
            got = sorted(m) if isinstance(m, dict) else type(m).__name__
            raise ExportError(f"{path}: message {j}: expected the keys {list(CAN_POSE_KEYS)}, got {got}")
    if not msgs:
        return None, "no pose messages"
    return msgs, None


def infos_from_devkit(dataroot, version, scene_names=None, can_bus_option=None):
    """Info dicts built from the devkit tables (VAD converter semantics, ssr-head.md §5.3–5.5), with
    the CAN bus expansion that find_can_bus_dir finds (said on stderr). A scene without CAN pose
    messages gets zeros in slots 7–15 and its info the reason under ``can_bus_missing``."""
    NuScenes = _devkit()
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    if not os.path.isdir(os.path.join(dataroot, version)):
        raise ExportError(f"{os.path.join(dataroot, version)}: no such folder: --dataroot must hold the "
                          f"tables of --version {version} (v1.0-mini, v1.0-trainval, …)")
    can_bus = find_can_bus_dir(dataroot, can_bus_option)
    if can_bus is None:
        root = os.path.abspath(dataroot)
        print(f"warning: no CAN bus expansion in {os.path.join(root, 'can_bus')} nor "
              f"{os.path.join(os.path.dirname(root), 'can_bus')}", file=sys.stderr)
    else:
        print(f"CAN bus expansion: {can_bus}", file=sys.stderr)
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    can = NuScenesCanBus(dataroot=os.path.dirname(can_bus)) if can_bus else None
    infos = []
    for scene in nusc.scene:
        if scene_names and scene["name"] not in scene_names and scene["token"] not in scene_names:
            continue
        pose_msgs, missing = scene_pose_messages(can, can_bus, scene["name"])
        tok = scene["first_sample_token"]
        samples = []
        while tok:
            s = nusc.get("sample", tok)
            samples.append(s)
            tok = s["next"]
        outside = 0                     # keyframes before the first / after the last CAN message
        for k, s in enumerate(samples):
            lid = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
            l_cs = nusc.get("calibrated_sensor", lid["calibrated_sensor_token"])
            l_pose = nusc.get("ego_pose", lid["ego_pose_token"])
            info = {"token": s["token"], "scene_token": s["scene_token"], "scene_name": scene["name"],
                    "timestamp": s["timestamp"], "ego2global_translation": l_pose["translation"],
                    "ego2global_rotation": l_pose["rotation"],
                    "can_bus": can_bus_from_messages(pose_msgs, s["timestamp"]), "cams": {}}
            if missing:
                info["can_bus_missing"] = missing
            elif not pose_msgs[0]["utime"] <= s["timestamp"] <= pose_msgs[-1]["utime"]:
                outside += 1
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
            # stored as float32, as the converter's info pkl has them (ssr-head.md §5.5)
            info["gt_ego_fut_trajs"] = (pos[1:, :2] - pos[:-1, :2]).astype(np.float32)
            info["gt_ego_fut_masks"] = np.array(masks, dtype=np.float32)
            info["fut_valid_flag"] = bool(k + 6 < len(samples))
            cmd = command_from_future(pos[6, 0])
            info["gt_ego_fut_cmd"] = np.eye(3)[COMMANDS.index(cmd)]
            infos.append(info)
        if outside:
            print(f"note: {scene['name']}: {outside} keyframe(s) outside the CAN pose messages' time span use the "
                  "first / last message, as the original converter does", file=sys.stderr)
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


def can_bus_zero_warning(infos, scene: dict) -> str | None:
    """The warning for the frames whose can_bus slots 7–15 (CAN accel, rotation rate, velocity) are
    all zeros, counted per scene with the reason; None when there are none."""
    by_token = {str(i["token"]): i for i in infos}
    per_scene = {}
    for f in scene["frames"]:
        if any(v != 0.0 for v in f["can_bus"][7:16]):
            continue
        info = by_token.get(f["token"], {})
        label = info.get("scene_name") or f["scene_token"]
        why = info.get("can_bus_missing") or "no CAN values in the info pkl"
        n, _ = per_scene.get(label, (0, why))
        per_scene[label] = (n + 1, why)
    if not per_scene:
        return None
    n = sum(c for c, _ in per_scene.values())
    scenes = "; ".join(f"{label}: {c} frame(s), {why}" for label, (c, why) in per_scene.items())
    hint = ""
    if any(why.startswith(("no CAN bus expansion", "not in the expansion")) for _, why in per_scene.values()):
        hint = "; if the expansion is elsewhere, pass --can-bus DIR"
    return (f"warning: can_bus slots 7-15 (CAN accel, rotation rate, velocity) are zeros for {n} of "
            f"{len(scene['frames'])} frames ({scenes}). The model was trained with the real values where "
            f"the CAN bus expansion has them (ssr-head.md §5.4){hint}.")


def write_scene(scene: dict, out_dir: str):
    """scene.json, written whole or not at all (temporary file, then rename)."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "scene.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(scene, fh, indent=1, allow_nan=False)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--infos", help="VAD info pickle")
    ap.add_argument("--dataroot", help="nuScenes dataroot (images; the devkit path without --infos)")
    ap.add_argument("--version", default="v1.0-mini", help="devkit version (default v1.0-mini)")
    ap.add_argument("--can-bus", metavar="DIR",
                    help="the CAN bus expansion folder can_bus/ (devkit path; default: DATAROOT/can_bus, "
                         "then DATAROOT/../can_bus)")
    ap.add_argument("--scenes", nargs="*", help="scene names or tokens to keep")
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--images", choices=["absolute", "copy", "symlink"], default="absolute")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.infos and a.can_bus:
        ap.error("--can-bus is for the devkit path (--dataroot without --infos); "
                 "with --infos, slots 7-15 come from the pkl")
    try:
        if a.infos:
            infos = load_infos(a.infos)
        elif a.dataroot:
            infos = infos_from_devkit(a.dataroot, a.version, a.scenes, a.can_bus)
        else:
            ap.error("give --infos FILE.pkl or --dataroot DIR")
        scene = infos_to_scene(infos, a.dataroot, a.scenes, a.max_frames)
        check_images(scene)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    warning = can_bus_zero_warning(infos, scene)
    if warning:
        print(warning, file=sys.stderr)
    place_images(scene, a.out, a.images)
    write_scene(scene, a.out)
    print(f"wrote {len(scene['frames'])} frames to {os.path.join(a.out, 'scene.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
