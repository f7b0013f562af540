#!/usr/bin/env python3
"""A small synthetic nuScenes dataroot in the official table format, with a CAN bus expansion.

    python tools/make_nuscenes_fixture.py --out DIR [--seed N]

writes

    DIR/nuscenes_samples/            the dataroot; its own path contains "samples/" on purpose
        v1.0-mini/*.json             every table NuScenes() loads (scene, sample, sample_data, ego_pose,
                                     calibrated_sensor, sensor, log, map, sample_annotation, instance,
                                     category, attribute, visibility)
        samples/<CHANNEL>/…          keyframe files: 1600×900 grey JPEGs, LIDAR_TOP stubs (.pcd.bin)
        sweeps/<CHANNEL>/…           one non-keyframe per channel between two keyframes
        maps/<token>.png             tiny map masks (NuScenes() checks that they exist)
    DIR/can_bus/scene-NNNN_pose.json the CAN bus expansion *beside* the dataroot (SSR's data/can_bus
                                     next to data/nuscenes), in the format NuScenesCanBus reads

Three scenes, 27 keyframes, chosen to exercise the exporter (tools/export_nuscenes.py --dataroot):

* scene-0061 (10 keyframes): straight, then a left turn with the heading crossing 0; its CAN pose
  messages start after the 2nd keyframe, and one message has exactly a keyframe's timestamp.
* scene-0103 (9): a left turn with the heading crossing ±π; its CAN data ends before the 8th keyframe.
* scene-0161 (8): a right turn, then straight; on the devkit's CAN blacklist, so NuScenesCanBus
  refuses it although a pose file is there (the exporter must write zeros, not read the file).

Every camera fires at its own offset from the LIDAR_TOP keyframe (tens of ms, as in nuScenes) and has
its own ego pose, interpolated along the trajectory with small pitch and roll. Each scene (log) has
its own calibration. Pure numpy + json + zlib; deterministic from the seed.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import struct
import zlib

import numpy as np

VERSION = "v1.0-mini"
DATAROOT_NAME = "nuscenes_samples"
CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
CHANNELS = CAMERAS + ["LIDAR_TOP"]
IMAGE_W, IMAGE_H = 1600, 900
KEYFRAME_US = 500_000            # 2 Hz keyframes
CAN_STEP_US = 20_000             # 50 Hz CAN pose messages

# Per camera: time offset from the lidar keyframe (µs), mounting position (m, ego frame: x forward,
# y left, z up), azimuth of the optical axis (deg), focal length (px) — nuScenes-like.
CAMERA_RIG = {
    "CAM_FRONT": (12_500, (1.70, 0.02, 1.51), 0.0, 1266.0),
    "CAM_FRONT_RIGHT": (21_000, (1.55, -0.49, 1.50), -55.0, 1260.0),
    "CAM_FRONT_LEFT": (4_000, (1.52, 0.49, 1.51), 55.0, 1257.0),
    "CAM_BACK": (-24_000, (0.03, 0.00, 1.57), 180.0, 809.0),
    "CAM_BACK_LEFT": (-16_500, (1.04, 0.48, 1.56), 110.0, 1256.0),
    "CAM_BACK_RIGHT": (-33_000, (1.04, -0.48, 1.56), -110.0, 1259.0),
}

# name, keyframes, first timestamp (µs), start position, start heading (rad), speed (m/s),
# heading-rate segments [(until s, rad/s)], CAN coverage (first, last) in keyframe units, location
SCENES = [
    dict(name="scene-0061", n=10, t0=1532402927647951, pos0=(411.30, 1180.90), yaw0=-0.42, speed=6.0,
         turn=[(2.0, 0.0), (99.0, 0.25)], can=(1.35, 9.6), can_exact_keyframe=4, location="singapore-onenorth"),
    dict(name="scene-0103", n=9, t0=1533151603547590, pos0=(1622.10, 844.30), yaw0=2.75, speed=4.5,
         turn=[(99.0, 0.3)], can=(-1.0, 6.4), can_exact_keyframe=None, location="boston-seaport"),
    dict(name="scene-0161", n=8, t0=1535385092112405, pos0=(305.70, 1490.20), yaw0=1.2, speed=5.5,
         turn=[(2.0, -0.3), (99.0, 0.0)], can=(-1.0, 8.0), can_exact_keyframe=None, location="singapore-onenorth"),
]


# ------------------------------------------------------------------------------------------------
# small helpers

def token(seed: int, *key) -> str:
    """A 32-hex-digit token, as nuScenes has, deterministic from the seed and a key."""
    return hashlib.md5("/".join([str(seed), *map(str, key)]).encode()).hexdigest()


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_axis(axis: int, angle: float):
    q = np.zeros(4)
    q[0] = math.cos(angle / 2)
    q[1 + axis] = math.sin(angle / 2)
    return q


def quat_zyx(yaw, pitch, roll):
    """Rotation yaw about z, then pitch about y, then roll about x (intrinsic), as (w, x, y, z)."""
    return quat_mul(quat_mul(quat_axis(2, yaw), quat_axis(1, pitch)), quat_axis(0, roll))


# The camera's axes (x right, y down, z forward) in the ego frame for azimuth 0: z → ego x,
# x → ego −y, y → ego −z. As a quaternion: Rz(−90°) · Rx(−90°).
CAM_BASE = quat_mul(quat_axis(2, -math.pi / 2), quat_axis(0, -math.pi / 2))


def grey_jpeg(width: int, height: int) -> bytes:
    """A valid baseline JPEG of uniform grey (128): one component, every 8×8 block DC 0 with no AC,
    coded with one-symbol Huffman tables (one bit for the DC category 0, one for EOB)."""
    def seg(marker, payload):
        return struct.pack(">BBH", 0xFF, marker, len(payload) + 2) + payload
    blocks = ((width + 7) // 8) * ((height + 7) // 8)
    nbits = 2 * blocks
    scan = bytearray(b"\x00" * (nbits // 8))
    if nbits % 8:
        scan.append((1 << (8 - nbits % 8)) - 1)     # zero bits, then 1-padding to the byte
    huff = bytes([1] + [0] * 15) + b"\x00"          # one code of length 1, symbol 0
    return (b"\xff\xd8"
            + seg(0xDB, b"\x00" + bytes([1] * 64))
            + seg(0xC0, struct.pack(">BHHB", 8, height, width, 1) + b"\x01\x11\x00")
            + seg(0xC4, b"\x00" + huff) + seg(0xC4, b"\x10" + huff)
            + seg(0xDA, b"\x01\x01\x00\x00\x3f\x00")
            + bytes(scan) + b"\xff\xd9")


def grey_png(width: int, height: int, value: int = 255) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    raw = b"".join(b"\x00" + bytes([value]) * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


# ------------------------------------------------------------------------------------------------
# trajectories

class Trajectory:
    """Ego motion of one scene on a 1 ms grid (heading-rate segments integrated, constant speed with
    a small oscillation), with small pitch and roll; sampled at any µs timestamp by interpolation."""

    def __init__(self, sc: dict, rng: np.random.Generator):
        self.t0 = sc["t0"] - 600_000                       # CAN messages may start before the scene
        dur_ms = 600 + (sc["n"] + 1) * KEYFRAME_US // 1000
        t = np.arange(dur_ms + 1) / 1000.0                 # s since self.t0
        s = t - 0.6                                        # s since the first keyframe
        omega = np.zeros_like(t)
        prev = -1e9
        for until, rate in sc["turn"]:
            omega[(s >= prev) & (s < until)] = rate
            prev = until
        speed = sc["speed"] * (1.0 + 0.05 * np.sin(0.9 * s + rng.uniform(0, 6)))
        self.yaw = sc["yaw0"] + np.concatenate([[0.0], np.cumsum(omega[:-1]) * 1e-3])
        self.yaw -= np.interp(0.6, t, self.yaw) - sc["yaw0"]   # yaw0 at the first keyframe
        vx, vy = speed * np.cos(self.yaw), speed * np.sin(self.yaw)
        self.x = sc["pos0"][0] + np.concatenate([[0.0], np.cumsum(vx[:-1]) * 1e-3])
        self.y = sc["pos0"][1] + np.concatenate([[0.0], np.cumsum(vy[:-1]) * 1e-3])
        self.speed, self.omega = speed, omega
        ph = rng.uniform(0, 6, size=2)
        self.pitch = 0.012 * np.sin(0.7 * s + ph[0])
        self.roll = 0.008 * np.cos(0.5 * s + ph[1])
        self.t = t

    def at(self, ts_us: int):
        """(translation [3], rotation (w, x, y, z), speed, heading rate) at a timestamp."""
        u = (ts_us - self.t0) / 1e6
        f = {k: float(np.interp(u, self.t, getattr(self, k)))
             for k in ("x", "y", "yaw", "pitch", "roll", "speed", "omega")}
        return [f["x"], f["y"], 0.0], quat_zyx(f["yaw"], f["pitch"], f["roll"]), f["speed"], f["omega"]


# ------------------------------------------------------------------------------------------------
# the dataroot

def make_fixture(out_dir: str, seed: int = 0) -> dict:
    """Writes the fixture under out_dir; returns {'dataroot', 'can_bus', 'version'} (absolute paths)."""
    rng = np.random.default_rng(seed)
    dataroot = os.path.abspath(os.path.join(out_dir, DATAROOT_NAME))
    can_dir = os.path.abspath(os.path.join(out_dir, "can_bus"))
    os.makedirs(os.path.join(dataroot, VERSION), exist_ok=True)
    os.makedirs(can_dir, exist_ok=True)
    jpeg = grey_jpeg(IMAGE_W, IMAGE_H)
    lidar_stub = np.zeros((4, 5), dtype=np.float32).tobytes()   # 4 points (x, y, z, intensity, ring)

    def write(rel, data):
        path = os.path.join(dataroot, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as fh:
            fh.write(data)

    T = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log",
                         "map", "sample_annotation", "instance", "category", "attribute", "visibility")}
    for ch in CHANNELS:
        T["sensor"].append({"token": token(seed, "sensor", ch), "channel": ch,
                            "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
    categories = ["vehicle.car", "human.pedestrian.adult"]
    for c in categories:
        T["category"].append({"token": token(seed, "category", c), "name": c, "description": c})
    attributes = ["vehicle.moving", "pedestrian.moving"]
    for a in attributes:
        T["attribute"].append({"token": token(seed, "attribute", a), "name": a, "description": a})
    for lvl, desc in [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]:
        T["visibility"].append({"token": lvl, "level": desc, "description": f"visibility of whole object is {desc}"})

    logs_by_location = {}
    for si, sc in enumerate(SCENES):
        name = sc["name"]
        logfile = f"n015-2018-0{7 + si}-2{si}-11-22-45+0800"
        log_tok = token(seed, "log", name)
        T["log"].append({"token": log_tok, "logfile": logfile, "vehicle": "n015",
                         "date_captured": f"2018-0{7 + si}-2{si}", "location": sc["location"]})
        logs_by_location.setdefault(sc["location"], []).append(log_tok)
        traj = Trajectory(sc, rng)

        # calibration of this log: LIDAR_TOP ≈ yawed −90° (x right, y forward), cameras around the car
        cs_tok = {ch: token(seed, "calibrated_sensor", name, ch) for ch in CHANNELS}
        tilt = rng.normal(scale=0.004, size=2)
        T["calibrated_sensor"].append({
            "token": cs_tok["LIDAR_TOP"], "sensor_token": token(seed, "sensor", "LIDAR_TOP"),
            "translation": [0.943713 + rng.normal(scale=0.005), rng.normal(scale=0.005), 1.84023],
            "rotation": quat_zyx(-math.pi / 2 + rng.normal(scale=0.002), tilt[0], tilt[1]).tolist(),
            "camera_intrinsic": []})
        for ch in CAMERAS:
            _, pos, az, f = CAMERA_RIG[ch]
            yaw_err, pitch_err, roll_err = rng.normal(scale=0.01, size=3)
            # small mounting errors about the camera's own axes (z optical axis, x right)
            q = quat_mul(quat_mul(quat_axis(2, math.radians(az) + yaw_err), CAM_BASE),
                         quat_mul(quat_axis(2, roll_err), quat_axis(0, pitch_err)))
            fx = f + rng.normal(scale=2.0)
            T["calibrated_sensor"].append({
                "token": cs_tok[ch], "sensor_token": token(seed, "sensor", ch),
                "translation": [p + rng.normal(scale=0.01) for p in pos], "rotation": q.tolist(),
                "camera_intrinsic": [[fx, 0.0, 800.0 + rng.normal(scale=15.0)],
                                     [0.0, fx, 450.0 + rng.normal(scale=15.0)], [0.0, 0.0, 1.0]]})

        # keyframes and one sweep between consecutive keyframes, per channel
        key_ts = [sc["t0"] + k * KEYFRAME_US + (0 if k == 0 else int(rng.integers(-3000, 3000)))
                  for k in range(sc["n"])]
        sample_tok = [token(seed, "sample", name, k) for k in range(sc["n"])]
        for k, ts in enumerate(key_ts):
            T["sample"].append({"token": sample_tok[k], "timestamp": ts, "scene_token": token(seed, "scene", name),
                                "prev": sample_tok[k - 1] if k > 0 else "",
                                "next": sample_tok[k + 1] if k + 1 < sc["n"] else ""})
        for ch in CHANNELS:
            offset = 0 if ch == "LIDAR_TOP" else CAMERA_RIG[ch][0]
            records = []
            for k, ts in enumerate(key_ts):
                times = [(ts, True)]
                if k + 1 < sc["n"]:
                    times.append((ts + KEYFRAME_US // 2, False))
                for t_lid, key in times:
                    t_sd = t_lid + offset + (0 if ch == "LIDAR_TOP" else int(rng.integers(-1500, 1500)))
                    kind = "samples" if key else "sweeps"
                    ext = "pcd.bin" if ch == "LIDAR_TOP" else "jpg"
                    records.append(dict(ts=t_sd, key=key, k=k, filename=f"{kind}/{ch}/{logfile}__{ch}__{t_sd}.{ext}",
                                        tok=token(seed, "sample_data", name, ch, t_sd)))
            for i, r in enumerate(records):
                trans, rot, _, _ = traj.at(r["ts"])
                T["ego_pose"].append({"token": r["tok"], "timestamp": r["ts"], "rotation": rot.tolist(),
                                      "translation": trans})
                T["sample_data"].append({
                    "token": r["tok"], "sample_token": sample_tok[r["k"]], "ego_pose_token": r["tok"],
                    "calibrated_sensor_token": cs_tok[ch], "timestamp": r["ts"],
                    "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg", "is_key_frame": r["key"],
                    "height": 0 if ch == "LIDAR_TOP" else IMAGE_H, "width": 0 if ch == "LIDAR_TOP" else IMAGE_W,
                    "filename": r["filename"],
                    "prev": records[i - 1]["tok"] if i > 0 else "",
                    "next": records[i + 1]["tok"] if i + 1 < len(records) else ""})
                write(r["filename"], lidar_stub if ch == "LIDAR_TOP" else jpeg)

        # two agents per scene, annotated in every keyframe
        for a, cat in enumerate(categories):
            inst_tok = token(seed, "instance", name, a)
            ann_tok = [token(seed, "sample_annotation", name, a, k) for k in range(sc["n"])]
            T["instance"].append({"token": inst_tok, "category_token": token(seed, "category", cat),
                                  "nbr_annotations": sc["n"], "first_annotation_token": ann_tok[0],
                                  "last_annotation_token": ann_tok[-1]})
            for k, ts in enumerate(key_ts):
                trans, rot, _, _ = traj.at(ts)
                yaw = float(np.interp((ts - traj.t0) / 1e6, traj.t, traj.yaw))
                ahead, side = (12.0 + 0.5 * k, 1.5) if a == 0 else (8.0, -4.0 + 0.3 * k)
                T["sample_annotation"].append({
                    "token": ann_tok[k], "sample_token": sample_tok[k], "instance_token": inst_tok,
                    "visibility_token": "4", "attribute_tokens": [token(seed, "attribute", attributes[a])],
                    "translation": [trans[0] + ahead * math.cos(yaw) - side * math.sin(yaw),
                                    trans[1] + ahead * math.sin(yaw) + side * math.cos(yaw), 0.9 - 0.1 * a],
                    "size": [1.9, 4.6, 1.7] if a == 0 else [0.6, 0.7, 1.75],
                    "rotation": quat_axis(2, yaw + 0.05 * a).tolist(),
                    "prev": ann_tok[k - 1] if k > 0 else "", "next": ann_tok[k + 1] if k + 1 < sc["n"] else "",
                    "num_lidar_pts": 40 - 2 * k, "num_radar_pts": 2})

        T["scene"].append({"token": token(seed, "scene", name), "log_token": log_tok, "nbr_samples": sc["n"],
                           "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                           "name": name, "description": f"synthetic test scene {si}"})

        # CAN bus pose messages, in the expansion's layout (keys sorted, as in its files)
        first = sc["t0"] + int(sc["can"][0] * KEYFRAME_US)
        last = sc["t0"] + int(sc["can"][1] * KEYFRAME_US)
        utimes = list(range(first, last + 1, CAN_STEP_US))
        utimes = [u + int(rng.integers(-2000, 2000)) for u in utimes]
        if sc["can_exact_keyframe"] is not None:        # a message at exactly a keyframe's time (≤ rule)
            k = sc["can_exact_keyframe"]
            j = int(np.argmin([abs(u - key_ts[k]) for u in utimes]))
            utimes[j] = key_ts[k]
        x0, y0 = sc["pos0"][0] - 37.5, sc["pos0"][1] + 12.25   # CAN pos is in an odometry frame
        msgs = []
        for u in utimes:
            trans, _, v, om = traj.at(u)
            yaw = float(np.interp((u - traj.t0) / 1e6, traj.t, traj.yaw))
            n = rng.normal(scale=0.02, size=9)
            msgs.append({"accel": [0.1 + n[0], v * om + n[1], 9.81 + n[2]],
                         "orientation": quat_axis(2, yaw).tolist(),
                         "pos": [trans[0] - x0, trans[1] - y0, 0.0],
                         "rotation_rate": [n[3] * 0.1, n[4] * 0.1, om + n[5] * 0.1],
                         "utime": u,
                         "vel": [v + n[6], n[7] * 0.1, 0.0]})
        with open(os.path.join(can_dir, f"{name}_pose.json"), "w") as fh:
            json.dump(msgs, fh)

    for location, log_toks in logs_by_location.items():
        map_tok = token(seed, "map", location)
        T["map"].append({"token": map_tok, "category": "semantic_prior", "log_tokens": log_toks,
                         "filename": f"maps/{map_tok}.png"})
        write(f"maps/{map_tok}.png", grey_png(20, 20))
    for table, rows in T.items():
        with open(os.path.join(dataroot, VERSION, f"{table}.json"), "w") as fh:
            json.dump(rows, fh, indent=0)
    return {"dataroot": dataroot, "can_bus": can_dir, "version": VERSION}


def main(argv=None):
    ap = argparse.ArgumentParser(description="write a small synthetic nuScenes dataroot + CAN bus expansion")
    ap.add_argument("--out", required=True, help="folder for nuscenes_samples/ and can_bus/")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    paths = make_fixture(a.out, a.seed)
    print(f"wrote {paths['dataroot']} ({VERSION}) and {paths['can_bus']}")


if __name__ == "__main__":
    main()
