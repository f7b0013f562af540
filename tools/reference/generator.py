"""Deterministic synthetic data generator (the cross-language "Generator contract").

The contract is defined in tests/README.md ("Generator contract"); src/synthetic.rs is
the Rust twin. Everything here is vectorised numpy on uint64 (wrapping arithmetic) and float64.

Public API:
  rng_uniform(seed, key, n)            -> float64 array u_i in [0, 1), i = 0..n-1
  generate_weight(entry, seed)         -> np.ndarray (float32 or int64) of entry["shape"]
  generate_frame_image(img_entry, seed)-> float32 [6, 3, 384, 640]
  weight_recipe(model_state_dict)      -> list of recipe entries (lo/hi/base per key)
  frame_recipes(...)                   -> list of frame entries (lidar2img, can_bus, command, img)
  checksum(values)                     -> {"sum", "abs_sum", "first"}
"""
from __future__ import annotations

import math

import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
MIX_M1 = 0xBF58476D1CE4E5B9
MIX_M2 = 0x94D049BB133111EB
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3

IMG_H, IMG_W = 384, 640  # padded model input
CONTENT_H = 360          # rows >= 360 are zero padding


# --------------------------------------------------------------------------------------------
# RNG
# --------------------------------------------------------------------------------------------
def mix_int(z: int) -> int:
    """splitmix64 finaliser on a Python int (wrapping u64)."""
    z &= MASK64
    z = ((z ^ (z >> 30)) * MIX_M1) & MASK64
    z = ((z ^ (z >> 27)) * MIX_M2) & MASK64
    return z ^ (z >> 31)


def mix_array(z: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (numpy array arithmetic wraps silently)."""
    z = z.astype(np.uint64, copy=True)
    z ^= z >> np.uint64(30)
    z *= np.uint64(MIX_M1)
    z ^= z >> np.uint64(27)
    z *= np.uint64(MIX_M2)
    z ^= z >> np.uint64(31)
    return z


def fnv1a64(name: str) -> int:
    h = FNV_OFFSET
    for b in name.encode("utf-8"):
        h ^= b
        h = (h * FNV_PRIME) & MASK64
    return h


def key_base(seed: int, key: str) -> int:
    return mix_int(((seed * GOLDEN) & MASK64) ^ fnv1a64(key))


def rng_bits(seed: int, key: str, n: int) -> np.ndarray:
    """x_i = mix(base + (i + 1) * GOLDEN), i = 0..n-1, as uint64."""
    base = np.uint64(key_base(seed, key))
    i1 = np.arange(1, n + 1, dtype=np.uint64)
    return mix_array(base + i1 * np.uint64(GOLDEN))


def rng_uniform(seed: int, key: str, n: int) -> np.ndarray:
    """u_i = (x_i >> 40) * 2^-24, exact in float64, in [0, 1)."""
    x = rng_bits(seed, key, n)
    return (x >> np.uint64(40)).astype(np.float64) * (2.0 ** -24)


# --------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------
def generate_weight(name: str, entry: dict, seed: int) -> np.ndarray:
    shape = tuple(entry["shape"])
    n = int(np.prod(shape)) if shape else 1
    if entry["dtype"] == "I64":
        return np.full(shape, int(entry["lo"]), dtype=np.int64)
    lo, hi = float(entry["lo"]), float(entry["hi"])
    u = rng_uniform(seed, name, n)
    r = lo + (hi - lo) * u
    if "base" in entry and entry["base"] is not None:
        base = np.asarray(entry["base"], dtype=np.float64)
        assert base.size == n, name
        v = base + r
    else:
        v = 0.0 + r
    return v.astype(np.float32).reshape(shape)


def checksum(values: np.ndarray) -> dict:
    """Checksum of a generated tensor: the correctly rounded (math.fsum) float64 sum of its
    float32 values, the same for |values|, and the first 4 values (exact)."""
    f64 = np.asarray(values).reshape(-1).astype(np.float64)
    return {
        "sum": math.fsum(f64.tolist()),
        "abs_sum": math.fsum(np.abs(f64).tolist()),
        "first": [float(x) for x in f64[:4]],
    }


def _fan(shape):
    if len(shape) == 4:
        rf = shape[2] * shape[3]
        return shape[1] * rf, shape[0] * rf
    if len(shape) == 2:
        return shape[1], shape[0]
    return shape[0], shape[0]


def _grid_bias(num_heads: int, groups: int, points: int, perturb: float):
    """The deformable attentions' original grid initialisation of sampling_offsets.bias:
    per head h a direction (cos, sin)(2*pi*h/M) scaled so that its larger |component| is 1,
    repeated over `groups` (TSA: the 2 queue slots; SCA: 1 level) and multiplied by (p + 1)
    for point p. Flat layout [head, group, point, xy]."""
    vals = []
    for h in range(num_heads):
        th = h * (2.0 * math.pi / num_heads)
        c, s = math.cos(th), math.sin(th)
        m = max(abs(c), abs(s))
        c, s = c / m, s / m
        for _g in range(groups):
            for p in range(points):
                vals.append(c * (p + 1))
                vals.append(s * (p + 1))
    return vals, -perturb, perturb


def _entry_for(name: str, shape) -> dict:
    """lo/hi (and base) for one state-dict key, at the scale of the original initialisation
    (or of trained statistics for BN), never trivially zero or constant (except the few
    constants the original itself has)."""
    shape = list(shape)
    n = int(np.prod(shape)) if shape else 1
    e = {"shape": shape, "dtype": "F32"}
    leaf = name.rsplit(".", 1)[-1]

    def u(lo, hi):
        e["lo"], e["hi"] = float(lo), float(hi)
        return e

    if leaf == "num_batches_tracked":
        e["dtype"] = "I64"
        return u(0, 0)

    # ---------------- backbone / neck ----------------
    if name.startswith("img_backbone."):
        if leaf == "weight" and len(shape) == 4:       # conv: kaiming uniform (ReLU gain)
            fan_in, _ = _fan(shape)
            b = math.sqrt(6.0 / fan_in)
            return u(-b, b)
        # BatchNorm
        mod = name.rsplit(".", 2)[-2]
        last_bn = mod == "bn3"
        if leaf == "weight":
            return u(0.15, 0.35) if last_bn else u(0.8, 1.2)
        if leaf == "bias":
            return u(-0.1, 0.1) if last_bn else u(-0.2, 0.2)
        if leaf == "running_mean":
            return u(-0.2, 0.6) if not name.endswith("img_backbone.bn1.running_mean") else u(-0.3, 0.3)
        if leaf == "running_var":
            return u(0.5, 1.5)
    if name.startswith("img_neck."):
        if leaf == "weight":                             # xavier uniform (mmdet FPN init)
            fan_in, fan_out = _fan(shape)
            b = math.sqrt(6.0 / (fan_in + fan_out))
            return u(-b, b)
        return u(-0.05, 0.05)

    # ---------------- deformable attentions ----------------
    if ".attentions.0.sampling_offsets.bias" in name and ".encoder." in name:   # TSA
        vals, lo, hi = _grid_bias(8, 2, 4, 0.1)
        e["base"] = vals
        return u(lo, hi)
    if ".deformable_attention.sampling_offsets.bias" in name:                  # SCA
        vals, lo, hi = _grid_bias(8, 1, 8, 0.1)
        e["base"] = vals
        return u(lo, hi)
    if "sampling_offsets.weight" in name:
        return u(-0.01, 0.01)
    if "attention_weights.weight" in name:
        return u(-0.04, 0.04)
    if "attention_weights.bias" in name:
        return u(-0.3, 0.3)

    # ---------------- embeddings ----------------
    if name.endswith("positional_encoding.row_embed.weight") or name.endswith(
            "positional_encoding.col_embed.weight"):
        return u(0.0, 1.0)                              # mmdet LearnedPositionalEncoding: uniform_
    if name.endswith(("bev_embedding.weight", "navi_embedding.weight", "way_point.weight",
                      "ego_query.weight", "query_embedding.weight",
                      "map_instance_embedding.weight", "map_pts_embedding.weight",
                      "transformer.level_embeds", "transformer.cams_embeds")):
        return u(-1.7, 1.7)                             # ~ N(0, 1) scale
    if name.endswith("code_weights"):
        base = [1.0] * 8 + [0.2, 0.2] if shape == [10] else [1.0] * n
        e["base"] = base
        return u(0.0, 0.0)                              # exact constants, as in the original

    # ---------------- norms ----------------
    is_norm = (".norms." in name or "can_bus_mlp.norm" in name or "tokenlearner.layer_norm" in name
               or name.startswith("tokenfuser.norm")
               or (len(shape) == 1 and _is_ln_in_branch(name)))
    if is_norm:
        if leaf == "weight":
            return u(0.85, 1.15)
        return u(-0.1, 0.1)

    # ---------------- planning output layer: realistic per-step deltas ----------------
    if name == "pts_bbox_head.ego_fut_decoder.4.bias":
        e["base"] = [0.05, 1.6]                        # (dx, dy): ~3 m/s forward per 0.5 s step
        return u(-0.1, 0.1)
    if name == "pts_bbox_head.ego_fut_decoder.4.weight":
        return u(-0.15, 0.15)

    # ---------------- TokenLearner MLP: larger than the default bound so that the 16 attention
    # maps are clearly non-uniform (a trained TokenLearner is peaked) ----------------
    if name == "pts_bbox_head.tokenlearner.mlp.fc1.weight":
        return u(-0.15, 0.15)
    if name == "pts_bbox_head.tokenlearner.mlp.fc2.weight":
        return u(-0.5, 0.5)

    # ---------------- generic linears ----------------
    if leaf in ("in_proj_weight",):
        b = math.sqrt(6.0 / (shape[0] + shape[1]))   # xavier (torch MHA)
        return u(-b, b)
    if leaf == "in_proj_bias":
        return u(-0.05, 0.05)
    if leaf == "weight" and len(shape) == 2:
        fan_in, fan_out = shape[1], shape[0]
        if any(k in name for k in ("value_proj", "output_proj")):
            b = math.sqrt(6.0 / (fan_in + fan_out))   # xavier (BEVFormer init)
        else:
            b = 1.0 / math.sqrt(fan_in)               # torch Linear default bound
        return u(-b, b)
    if leaf == "bias" and len(shape) == 1:
        return u(-0.05, 0.05)
    raise KeyError(f"no generator rule for {name} {shape}")


def _is_ln_in_branch(name: str) -> bool:
    # LayerNorms inside the unused cls/traj_cls/map_cls branches: Sequential indices 1 and 4
    parts = name.split(".")
    return any(p.endswith("cls_branches") for p in parts) and parts[-2] in ("1", "4")


def weight_recipe(named_shapes) -> list:
    """named_shapes: iterable of (key, shape) in state_dict order."""
    out = []
    for name, shape in named_shapes:
        e = _entry_for(name, list(shape))
        ent = {"name": name}
        ent.update(e)
        out.append(ent)
    return out


def add_weight_checks(entries: list, seed: int):
    for e in entries:
        v = generate_weight(e["name"], e, seed)
        e["check"] = checksum(v)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
def generate_frame_image(img: dict, seed: int) -> np.ndarray:
    _, _, gh, gw = img["grid"]
    n_cam, n_ch = img["grid"][0], img["grid"][1]
    lo, hi = float(img["lo"]), float(img["hi"])
    u = rng_uniform(seed, img["key"], n_cam * n_ch * gh * gw)
    g = (lo + (hi - lo) * u).reshape(n_cam, n_ch, gh, gw)
    y = np.arange(CONTENT_H)
    sy = (y * (gh - 1)).astype(np.float64) / 359.0
    y0 = np.minimum(np.floor(sy).astype(np.int64), gh - 2)
    fy = sy - y0
    x = np.arange(IMG_W)
    sx = (x * (gw - 1)).astype(np.float64) / 639.0
    x0 = np.minimum(np.floor(sx).astype(np.int64), gw - 2)
    fx = sx - x0
    g00 = g[:, :, y0][:, :, :, x0]
    g01 = g[:, :, y0][:, :, :, x0 + 1]
    g10 = g[:, :, y0 + 1][:, :, :, x0]
    g11 = g[:, :, y0 + 1][:, :, :, x0 + 1]
    fxb = fx[None, None, None, :]
    fyb = fy[None, None, :, None]
    v = (1.0 - fyb) * ((1.0 - fxb) * g00 + fxb * g01) + fyb * ((1.0 - fxb) * g10 + fxb * g11)
    out = np.zeros((n_cam, n_ch, IMG_H, IMG_W), dtype=np.float32)
    out[:, :, :CONTENT_H, :] = v.astype(np.float32)
    return out


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# nuScenes-like rig (LIDAR_TOP frame: x right, y forward, z up). Per camera: azimuth of the optical
# axis measured from +y towards -x (left positive), position (x, y, z) in the lidar frame,
# small pitch/roll, intrinsics (fx, fy, cx, cy) of the 1600x900 image.
_RIG = [
    ("CAM_FRONT",        0.0,    (0.01, 0.77, -0.32), 0.010, -0.004, (1266.4, 1266.4, 816.3, 491.5)),
    ("CAM_FRONT_RIGHT", -55.0,   (0.49, 0.59, -0.33), -0.006, 0.003, (1260.8, 1260.8, 807.9, 495.3)),
    ("CAM_FRONT_LEFT",   55.0,   (-0.49, 0.60, -0.31), 0.004, 0.006, (1272.6, 1272.6, 826.6, 479.8)),
    ("CAM_BACK",         180.0,  (0.01, -0.99, -0.29), -0.012, 0.002, (809.2, 809.2, 829.2, 481.8)),
    ("CAM_BACK_LEFT",    110.0,  (-0.48, -0.42, -0.31), 0.007, -0.005, (1256.7, 1256.7, 817.8, 451.9)),
    ("CAM_BACK_RIGHT",  -110.0,  (0.48, -0.41, -0.30), -0.003, 0.004, (1259.5, 1259.5, 807.3, 501.2)),
]


def build_lidar2img(jitter: float = 0.0) -> np.ndarray:
    """6 x 4 x 4 lidar2img = S . K4 . lidar2cam (bev-encoder.md §1.2, ssr-head.md §5.3)."""
    S = np.diag([0.4, 0.4, 1.0, 1.0])
    mats = []
    for _name, az_deg, t, pitch, roll, (fx, fy, cx, cy) in _RIG:
        # camera axes (x right, y down, z forward) expressed in the lidar frame for az = 0
        base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        R_cl = _rot_z(math.radians(az_deg) + jitter) @ base @ _rot_x(pitch) @ _rot_z(roll)
        t_cl = np.array(t, dtype=np.float64)
        R_inv = np.linalg.inv(R_cl)
        lidar2cam = np.eye(4)
        lidar2cam[:3, :3] = R_inv
        lidar2cam[:3, 3] = -R_inv @ t_cl
        K4 = np.eye(4)
        K4[:3, :3] = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        mats.append(S @ K4 @ lidar2cam)
    return np.stack(mats)


def make_can_bus(pos, yaw_rad, vel=5.0, accel=(0.21, -0.08, 9.79), rot_rate=(0.002, -0.003, 0.04)):
    """Absolute 18-d can_bus in the layout after get_data_info (bev-encoder.md §1.2)."""
    yaw_rad = yaw_rad % (2.0 * math.pi)
    q = (math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0))  # (w, x, y, z)
    # yaw recovered like nuScenes quaternion_yaw: atan2 of the rotated x axis
    w, x, y, z = q
    vx = 1.0 - 2.0 * (y * y + z * z)
    vy = 2.0 * (x * y + w * z)
    yaw = math.atan2(vy, vx)
    deg = yaw / math.pi * 180.0
    if deg < 0:
        deg += 360.0
    # can_bus[3:7]: the original's get_data_info assigns the Quaternion to the slice, which numpy
    # fills with float(q) = w four times; the trained model only ever saw [w, w, w, w] there
    # (ssr-head.md §5.4, io.md §2).
    cb = [float(pos[0]), float(pos[1]), float(pos[2]), w, w, w, w, *accel, *rot_rate,
          float(vel), 0.12, 0.0, deg / 180.0 * math.pi, deg]
    return cb


def frame_recipes(n_frames: int, grid_hw=(24, 40), lo=-2.0, hi=2.5) -> list:
    """Frame 1: scene A at rest pose; frame 2: same scene, ~2.6 m forward with a small yaw change;
    frame 3: a different scene (state reset)."""
    gh, gw = grid_hw
    l2i = build_lidar2img()
    yaw1 = 1.1
    pos1 = (611.835, 1642.291, 0.0)
    yaw2 = yaw1 + 0.035
    step = 2.6
    pos2 = (pos1[0] + step * math.cos(yaw1 + 0.0175), pos1[1] + step * math.sin(yaw1 + 0.0175), 0.012)
    yaw3 = 4.3
    pos3 = (1822.4, 873.56, 0.0)
    specs = [
        ("frame1", "sample-0001", "scene-a", make_can_bus(pos1, yaw1), [0.0, 0.0, 1.0], l2i),
        ("frame2", "sample-0002", "scene-a", make_can_bus(pos2, yaw2, vel=5.2), [0.0, 0.0, 1.0], l2i),
        ("frame3", "sample-0101", "scene-b", make_can_bus(pos3, yaw3, vel=3.1), [0.0, 1.0, 0.0],
         build_lidar2img(jitter=0.002)),
    ]
    out = []
    for name, token, scene, cb, cmd, mats in specs[:n_frames]:
        out.append({
            "name": name,
            "token": token,
            "scene_token": scene,
            "lidar2img": [[[float(v) for v in row] for row in m] for m in mats],
            "can_bus": [float(v) for v in cb],
            "command": [float(v) for v in cmd],
            "img": {"key": f"{name}.img", "grid": [6, 3, gh, gw], "lo": float(lo), "hi": float(hi)},
        })
    return out


def add_frame_checks(frames: list, seed: int):
    for f in frames:
        f["img"]["check"] = checksum(generate_frame_image(f["img"], seed))
