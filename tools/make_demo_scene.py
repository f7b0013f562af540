#!/usr/bin/env python3
"""Generate the bundled demo scene (assets/demo_scene/): 3 keyframes of one scene, 6 cameras,
800×450 JPEGs ray-cast from a procedural world (sky, a three-lane road with dashed markings, a
few box-shaped cars and buildings), and a scene.json (io.md §4).

Calibration: the nuScenes-like rig of tools/reference/generator.py (`_RIG`, the rig of the golden
recipe) with the intrinsics halved for 800×450, so that the model's lidar2img
(S = diag(640/800, 360/450)) equals the golden recipe's frame-1 matrices (checked by
tests/scene_input.rs). The ego drives 2.6 m per frame (0.5 s) along the road; can_bus is the
absolute vector of bev-encoder.md §1.2 (built with export_nuscenes.assemble_can_bus).

Ground truth (`gt`, io.md §4.4), synthetic and consistent with the ego motion: the ego future
follows one path along the road (EGO_PATH_Y, 0.5 s apart) whose first steps are the displacements
between the keyframes (2.6 m each), after which the ego brakes to a stop behind the car ahead;
each frame's `ego_fut_trajs` are that path's next six steps as per-step offsets in its LiDAR frame
(x right, y forward). The agents are the cars of the world, parked (zero future offsets).

    python tools/make_demo_scene.py [--out assets/demo_scene] [--quality 72]

Deterministic: the same numpy/Pillow give the same bytes.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

TOOLS = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, TOOLS)

from export_nuscenes import CAMERA_NAMES, assemble_can_bus  # noqa: E402
from reference.generator import _RIG, _rot_x, _rot_z  # noqa: E402

W, H = 800, 450
GROUND_Z = -1.84           # LIDAR_TOP height above the road (m)
STEP_M = 2.6               # ego displacement per frame
SCENE_TOKEN = "demo-scene-0001"
BASE_TS = 1533151603547590
YAW0 = 1.1                 # global heading of the road (rad)
POS0 = np.array([611.835, 1642.291, 0.0])

# boxes in road coordinates (x lateral, y along the road, z up from the road), (min, max), colour
CARS = [((-1.0, 14.0, 0.0), (1.0, 18.5, 1.6), (180, 30, 30)),      # ahead in our lane
        ((2.6, 6.0, 0.0), (4.5, 10.6, 1.5), (30, 60, 170)),        # right lane
        ((-4.6, -12.0, 0.0), (-2.7, -7.4, 1.7), (220, 220, 225)),  # behind-left
        ((-4.5, 26.0, 0.0), (-2.6, 30.6, 1.5), (40, 140, 60))]
# The ego's position along the road (m) at 0.5 s steps from frame 1: the keyframes (2.6 m apart),
# then braking to a stop 1.5 m behind the car ahead (its rear at 14 m, the ego's front 2.04 m
# ahead of the LiDAR).
EGO_PATH_Y = [0.0, 2.6, 5.2, 7.2, 8.7, 9.7, 10.2, 10.4, 10.5]
# 1-based nuScenes category index of vehicle.car (a vehicle category of the metric, 14-23).
CAR_CATEGORY = 17

BUILDINGS = [((9.0, -40.0, 0.0), (20.0, -5.0, 9.0), (170, 150, 120)),
             ((9.0, 3.0, 0.0), (22.0, 30.0, 14.0), (140, 140, 155)),
             ((-24.0, -20.0, 0.0), (-10.0, 12.0, 11.0), (160, 120, 100)),
             ((-22.0, 20.0, 0.0), (-9.0, 60.0, 7.0), (120, 130, 110))]


def rig():
    """Per camera: K (800×450), sensor2lidar R (3×3), t (3)."""
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    out = []
    for name, az, t, pitch, roll, (fx, fy, cx, cy) in _RIG:
        R = _rot_z(math.radians(az)) @ base @ _rot_x(pitch) @ _rot_z(roll)
        K = np.array([[fx / 2, 0.0, cx / 2], [0.0, fy / 2, cy / 2], [0.0, 0.0, 1.0]])
        out.append((name, K, R, np.array(t, dtype=np.float64)))
    return out


def render(K, R, t, ego_y):
    """Ray-cast one image. Road frame = LiDAR frame shifted by ego_y along y (lidar z = road z + GROUND_Z)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    d = d_cam @ R.T                                   # ray directions in the lidar frame
    o = np.array([t[0], t[1] + ego_y, t[2] - GROUND_Z])   # origin in road coordinates
    img = np.zeros((H, W, 3))
    # sky: gradient with elevation
    elev = d[..., 2] / np.linalg.norm(d, axis=-1)
    sky_t = np.clip(elev * 3.0, 0.0, 1.0)[..., None]
    img[:] = (1 - sky_t) * np.array([200, 215, 235]) + sky_t * np.array([70, 120, 200])
    depth = np.full((H, W), np.inf)
    # ground
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -o[2] / d[..., 2]
    hit = (d[..., 2] < 0) & (tg > 0)
    gx, gy = o[0] + tg * d[..., 0], o[1] + tg * d[..., 1]
    ground = np.where((np.abs(gx) < 5.25)[..., None], np.array([85, 85, 90]), np.array([95, 130, 70]))
    ground = np.where(((np.abs(gx) > 5.25) & (np.abs(gx) < 7.5))[..., None], np.array([150, 150, 145]), ground)
    dash = (np.mod(gy, 9.0) < 3.0) & (np.abs(np.abs(gx) - 1.75) < 0.08)
    edge = np.abs(np.abs(gx) - 5.1) < 0.1
    ground = np.where((dash | edge)[..., None], np.array([235, 235, 225]), ground)
    fog = np.clip(tg / 120.0, 0, 1)[..., None]
    ground = (1 - fog) * ground + fog * np.array([180, 190, 200])
    img = np.where(hit[..., None], ground, img)
    depth = np.where(hit, tg, depth)
    # boxes (slab method), shaded by the face that was hit
    for lo, hi, col in CARS + BUILDINGS:
        lo, hi = np.array(lo), np.array(hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        tn = np.nanmax(tmin, axis=-1)
        tf = np.nanmin(tmax, axis=-1)
        h = (tn <= tf) & (tn > 0) & (tn < depth)
        face = np.argmax(tmin, axis=-1)
        shade = np.choose(face, [0.8, 0.65, 1.0])[..., None]
        c = np.array(col) * shade
        img = np.where(h[..., None], c, img)
        depth = np.where(h, tn, depth)
    return np.clip(img, 0, 255).astype(np.uint8)


def ground_truth(k):
    """The `gt` object of frame k (io.md §4.4), in frame k's LiDAR frame."""
    ego_y = STEP_M * k
    assert abs(EGO_PATH_Y[k] - ego_y) < 1e-9, "the path starts with the keyframes"
    offsets = [[0.0, round(EGO_PATH_Y[k + t + 1] - EGO_PATH_Y[k + t], 6)] for t in range(6)]
    boxes, attrs = [], []
    for lo, hi, _ in CARS:
        cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2 - ego_y
        w, length, h = hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]
        # parked along the road: LiDAR yaw pi/2, box convention yaw = -yaw_lidar - pi/2
        boxes.append([round(cx, 6), round(cy, 6), GROUND_Z, round(w, 6), round(length, 6), round(h, 6), -math.pi, 0.0, 0.0])
        a = [0.0] * 12 + [1.0] * 6 + [0.0] * 16
        a[27] = float(CAR_CATEGORY)
        attrs.append(a)
    return {"ego_fut_trajs": offsets, "ego_fut_masks": [1] * 6, "fut_valid_flag": True,
            "gt_bboxes_3d": boxes, "gt_attr_labels": attrs}


def main(argv=None):
    ap = argparse.ArgumentParser(description="generate assets/demo_scene")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(TOOLS), "assets", "demo_scene"))
    ap.add_argument("--quality", type=int, default=72)
    a = ap.parse_args(argv)
    from PIL import Image

    cams = rig()
    frames = []
    for k in range(3):
        ego_y = STEP_M * k
        yaw = YAW0 + 0.01 * k
        pos = POS0 + ego_y * np.array([math.cos(YAW0), math.sin(YAW0), 0.0])
        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        pkl_cb = [0.0] * 7 + [0.21, -0.08, 9.79, 0.002, -0.003, 0.02, 5.2, 0.05, 0.0] + [0.0, 0.0]
        token = f"demo-sample-{k + 1:04d}"
        cam_entries = []
        for name, K, R, t in cams:
            rel = f"images/{name}/{token}.jpg"
            path = os.path.join(a.out, rel)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            Image.fromarray(render(K, R, t, ego_y)).save(path, quality=a.quality, optimize=True)
            cam_entries.append({"name": name, "image": rel, "intrinsic": K.tolist(),
                                "sensor2lidar_rotation": R.tolist(), "sensor2lidar_translation": t.tolist()})
        assert [c["name"] for c in cam_entries] == CAMERA_NAMES
        frames.append({"token": token, "scene_token": SCENE_TOKEN, "timestamp_us": BASE_TS + 500000 * k,
                       "command": "straight",
                       "can_bus": assemble_can_bus(pkl_cb, pos.tolist(), q),
                       "cameras": cam_entries,
                       "gt": ground_truth(k)})
    with open(os.path.join(a.out, "scene.json"), "w") as fh:
        json.dump({"version": 1, "frames": frames}, fh, indent=1, allow_nan=False)
    total = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(a.out) for f in fs)
    print(f"wrote {a.out}: 3 frames × 6 cameras, {total / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
