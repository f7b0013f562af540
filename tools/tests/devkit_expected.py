"""What tools/export_nuscenes.py --dataroot must write, computed with the nuscenes-devkit itself.

Runs in the devkit's venv (.venv-devkit: numpy < 2, pyquaternion), called by test_export_devkit.py:

    .venv-devkit/bin/python tools/tests/devkit_expected.py --dataroot D --can-bus C --out expected.json

Independent of the exporter (which it does not import): the devkit's tables and API
(NuScenes.get, get_sample_data_path, NuScenesCanBus.get_messages, transform_matrix,
quaternion_yaw) and pyquaternion, following ssr-head.md §5.3–5.5 and bev-encoder.md §1.2. It also
writes, per frame, the facts the test uses to check that the fixture covers what it claims.
"""
import argparse
import json
import os

import numpy as np
from nuscenes.can_bus.can_bus_api import NuScenesCanBus
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def pose_matrix(record, inverse=False):
    """4×4 of an ego_pose / calibrated_sensor record (child → parent, or its inverse)."""
    return transform_matrix(record["translation"], Quaternion(record["rotation"]), inverse=inverse)


def can_extras(msgs, t):
    """Slots 7–15 (ssr-head.md §5.4): accel, rotation_rate, vel of the first message after t, or of
    the last message when none is later; zeros without messages. Also which case t is in."""
    if msgs is None:
        return [0.0] * 9, "no CAN data"
    later = [m for m in msgs if m["utime"] > t]
    m = later[0] if later else msgs[-1]
    case = ("before the first message" if t < msgs[0]["utime"] else
            "after the last message" if not later else
            "at a message" if any(x["utime"] == t for x in msgs) else "inside")
    return list(m["accel"]) + list(m["rotation_rate"]) + list(m["vel"]), case


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--can-bus", required=True, help="the can_bus folder")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    nusc = NuScenes(version=a.version, dataroot=a.dataroot, verbose=False)
    can = NuScenesCanBus(dataroot=os.path.dirname(os.path.abspath(a.can_bus)))
    frames = []
    for scene in nusc.scene:
        try:                                    # the converter's rule: any failure → no CAN data
            msgs = can.get_messages(scene["name"], "pose")
        except Exception:
            msgs = None
        samples = [nusc.get("sample", scene["first_sample_token"])]
        while samples[-1]["next"]:
            samples.append(nusc.get("sample", samples[-1]["next"]))
        for k, s in enumerate(samples):
            lid = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
            l_pose = nusc.get("ego_pose", lid["ego_pose_token"])
            l_cs = nusc.get("calibrated_sensor", lid["calibrated_sensor_token"])
            lidar_from_global = pose_matrix(l_cs, inverse=True) @ pose_matrix(l_pose, inverse=True)

            cams = []
            for c in CAMERAS:
                sd = nusc.get("sample_data", s["data"][c])
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                lidar_from_cam = lidar_from_global @ pose_matrix(pose) @ pose_matrix(cs)
                cams.append({"name": c, "image": os.path.abspath(nusc.get_sample_data_path(sd["token"])),
                             "intrinsic": cs["camera_intrinsic"],
                             "sensor2lidar_rotation": lidar_from_cam[:3, :3].tolist(),
                             "sensor2lidar_translation": lidar_from_cam[:3, 3].tolist(),
                             "dt_us": sd["timestamp"] - lid["timestamp"],
                             "pose_moved_m": float(np.linalg.norm(np.subtract(pose["translation"],
                                                                              l_pose["translation"])))})

            # can_bus after get_data_info: CAN vector, then 0–2, 3–6, 16, 17 from the keyframe pose;
            # `cb[3:7] = Quaternion(...)` is the original statement, numpy fills it with float(q)
            cb = np.zeros(18)
            extras, can_case = can_extras(msgs, s["timestamp"])
            cb[7:16] = extras
            rot = Quaternion(l_pose["rotation"])
            cb[0:3] = l_pose["translation"]
            cb[3:7] = rot
            yaw = quaternion_yaw(rot)
            deg = yaw / np.pi * 180
            if deg < 0:
                deg += 360
            cb[16] = deg / 180 * np.pi
            cb[17] = deg

            # ego GT (§5.5): the LIDAR_TOP origin at this and the next 6 keyframes, in this lidar frame
            pos, masks = [], []
            for j in range(7):
                if k + j < len(samples):
                    f_lid = nusc.get("sample_data", samples[k + j]["data"]["LIDAR_TOP"])
                    origin = (pose_matrix(nusc.get("ego_pose", f_lid["ego_pose_token"]))
                              @ pose_matrix(nusc.get("calibrated_sensor", f_lid["calibrated_sensor_token"]))
                              @ [0.0, 0.0, 0.0, 1.0])
                    pos.append((lidar_from_global @ origin)[:3])
                    masks.append(1.0)
                else:                           # after the scene's end: repeated, mask 0
                    pos.append(pos[-1])
                    masks.append(0.0)
            pos = np.array(pos)
            x_last = float(pos[6, 0])
            command = "right" if x_last >= 2 else "left" if x_last <= -2 else "straight"
            frames.append({
                "token": s["token"], "scene_token": s["scene_token"], "scene_name": scene["name"],
                "timestamp_us": s["timestamp"], "command": command, "can_bus": cb.tolist(), "cameras": cams,
                "gt": {"ego_fut_trajs": (pos[1:, :2] - pos[:-1, :2]).tolist(), "ego_fut_masks": masks[1:],
                       "fut_valid_flag": k + 6 < len(samples)},
                "facts": {"can_case": can_case, "yaw": yaw, "w": rot.w, "last_future_x": x_last},
            })
    with open(a.out, "w") as fh:
        json.dump({"frames": frames, "numpy": np.__version__}, fh)


if __name__ == "__main__":
    main()
