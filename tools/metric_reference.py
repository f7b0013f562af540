#!/usr/bin/env python3
"""Independent reference of the open-loop planning metrics (ssr-head.md §6, io.md §4/§5).

Written from the specification only, with numpy; it shares no code with the Rust implementation
(`src/eval/`) and uses neither OpenCV nor scikit-image. The polygon fill is a plain scanline fill
that follows OpenCV 4.7's `fillPoly` rules (8-connected outline + even-odd interior in 16.16 fixed
point), written out below.

    python3 tools/metric_reference.py --predictions PRED.json --scene DIR [--scene DIR2 ...] --out OUT.json

OUT.json has the same `per_sample` entries and `protocols` as `ssr-gpu eval --out`, so the two can
be compared number by number (tests/eval_metrics.rs does that on random synthetic cases).
"""
import argparse
import json
import math
import os
import sys

import numpy as np

GRID = 200                      # cells per side, 0.5 m, x, y in [-50, 50]
STEPS = 6
HORIZONS = (1, 2, 3)            # seconds; n = 2k steps
VEHICLE = set(range(14, 24))    # nuScenes category indices drawn into the vehicle grid
HUMAN = set(range(2, 9))        # ... and into the pedestrian grid
XY_SHIFT = 16
XY_ONE = 1 << XY_SHIFT


# --------------------------------------------------------------------------------------------
# integer helpers (C semantics)

def c_div(a, b):
    """C/C++ integer division: the quotient truncated toward zero."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


# --------------------------------------------------------------------------------------------
# OpenCV-4.7-style rasterisation, written from the rules:
#  * outline: every edge drawn as an 8-connected Bresenham line, left to right, after clipping
#    the segment to the image with integer Cohen-Sutherland steps (quotients truncated);
#  * interior: each non-horizontal edge, top vertex (x0, y0) to bottom (x1, y1), is active on rows
#    y0 <= y < y1 with x(y) = (x0 << 16) + (y - y0) * dx, dx = trunc(((x1 - x0) << 16) / (y1 - y0));
#    on each row the active x's are sorted and paired; a pair (a <= b) fills the columns
#    ceil(a / 2^16) ..= floor(b / 2^16), clipped to the image.

def clip_segment(w, h, x1, y1, x2, y2):
    """Clip a segment to [0, w-1] x [0, h-1]. Returns None if nothing is left."""
    right, bottom = w - 1, h - 1

    def code(x, y):
        return (x < 0) + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8

    def xcode(x):
        return (x < 0) + (x > right) * 2

    c1, c2 = code(x1, y1), code(x2, y2)
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += c_div((a - y1) * (x2 - x1), (y2 - y1))
            y1 = a
            c1 = xcode(x1)
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += c_div((a - y2) * (x2 - x1), (y2 - y1))
            y2 = a
            c2 = xcode(x2)
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += c_div((a - x1) * (y2 - y1), (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += c_div((a - x2) * (y2 - y1), (x2 - x1))
                x2 = a
                c2 = 0
    if (c1 | c2) != 0:
        return None
    return x1, y1, x2, y2


def draw_line(grid, p, q):
    h, w = grid.shape
    x1, y1 = p
    x2, y2 = q
    if not (0 <= x1 < w and 0 <= x2 < w and 0 <= y1 < h and 0 <= y2 < h):
        c = clip_segment(w, h, x1, y1, x2, y2)
        if c is None:
            return
        x1, y1, x2, y2 = c
    if x2 < x1:                                   # always walk left to right
        x1, y1, x2, y2 = x2, y2, x1, y1
    ddx, ddy = x2 - x1, y2 - y1
    sy = 1 if ddy >= 0 else -1
    ddy = abs(ddy)
    if ddy > ddx:                                 # y is the major axis
        major, minor = ddy, ddx
        step_major, step_minor = (0, sy), (1, 0)
    else:
        major, minor = ddx, ddy
        step_major, step_minor = (1, 0), (0, sy)
    err = major - 2 * minor
    x, y = x1, y1
    for _ in range(major + 1):
        if 0 <= x < w and 0 <= y < h:
            grid[y, x] = 1
        diag = err < 0
        err += -2 * minor + (2 * major if diag else 0)
        x += step_major[0] + (step_minor[0] if diag else 0)
        y += step_major[1] + (step_minor[1] if diag else 0)


def fill_poly(grid, pts):
    """Fill one polygon given as [(col, row), ...] integer vertices (outline + interior)."""
    h, w = grid.shape
    n = len(pts)
    edges = []
    for i in range(n):
        p0, p1 = pts[i - 1], pts[i]
        draw_line(grid, p0, p1)
        if p0[1] == p1[1]:
            continue
        top, bot = (p0, p1) if p0[1] < p1[1] else (p1, p0)
        dx = c_div((p1[0] - p0[0]) << XY_SHIFT, p1[1] - p0[1])
        edges.append((top[1], bot[1], top[0] << XY_SHIFT, dx))
    if len(edges) < 2:
        return
    y_min = min(e[0] for e in edges)
    y_max = max(e[1] for e in edges)
    xs = [e[2] for e in edges] + [e[2] + (e[1] - e[0]) * e[3] for e in edges]
    if y_max < 0 or y_min >= h or max(xs) < 0 or min(xs) >= (w << XY_SHIFT):
        return
    for y in range(max(y_min, 0), min(y_max, h)):
        act = sorted(e[2] + (y - e[0]) * e[3] for e in edges if e[0] <= y < e[1])
        for k in range(0, len(act) - 1, 2):
            a, b = act[k], act[k + 1]
            c0 = (a + XY_ONE - 1) >> XY_SHIFT
            c1 = b >> XY_SHIFT
            if c0 < w and c1 >= 0:
                c0, c1 = max(c0, 0), min(c1, w - 1)
                if c0 <= c1:
                    grid[y, c0:c1 + 1] = 1


# --------------------------------------------------------------------------------------------
# metric (ssr-head.md §6)

def ego_footprint():
    """The 32 (rr, cc) offsets of the ego box: cells whose centre lies inside the rectangle
    rows 96.416..104.584, cols 97.65..101.35 (4.084 m x 1.85 m, +0.5 m forward)."""
    r_lo = (-4.084 / 2 + 0.5 + 49.75) / 0.5
    r_hi = (4.084 / 2 + 0.5 + 49.75) / 0.5
    c_lo = (-1.85 / 2 + 49.75) / 0.5
    c_hi = (1.85 / 2 + 49.75) / 0.5
    rows = [r for r in range(GRID) if r_lo < r < r_hi]
    cols = [c for c in range(GRID) if c_lo < c < c_hi]
    fp = np.array([(r, c) for r in rows for c in cols], dtype=np.int64)
    assert rows == list(range(97, 105)) and cols == list(range(98, 102)) and len(fp) == 32
    return fp


EGO = ego_footprint()


def to_pixel(x, y):
    """(x, y) metres -> (col, row), np.round half-to-even, int32: ((x, -y) - bx + dx/2) / dx."""
    col = np.round(((x + 49.75) + 0.25) / 0.5)
    row = np.round(((-y + 49.75) + 0.25) / 0.5)
    return int(col), int(row)


def occupancy(boxes, attrs):
    veh = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    ped = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    for box, att in zip(boxes, attrs):
        cat = int(att[27])
        if cat in VEHICLE:
            target = veh
        elif cat in HUMAN:
            target = ped
        else:
            continue
        off = np.asarray(att[0:12], dtype=np.float64).reshape(STEPS, 2)
        mask = att[12:18]
        dyaw = np.asarray(att[28:34], dtype=np.float64)
        px, py = float(box[0]), float(box[1])
        yaw = -(float(box[6]) + math.pi / 2)
        w, l = float(box[3]), float(box[4])
        for t in range(STEPS):
            px += off[t, 0]
            py += off[t, 1]
            yaw += dyaw[t]
            if mask[t] != 1:
                continue
            s, c = math.sin(yaw), math.cos(yaw)
            pts = []
            for ax, ay in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)):
                x = px + (ax * c - ay * s)
                y = py + (ax * s + ay * c)
                pts.append(to_pixel(x, y))
            fill_poly(target[t], pts)
    return (veh | ped).astype(bool)


def box_coll(traj, occ):
    out = []
    for t in range(STEPS):
        x, y = traj[t]
        hit = False
        for rr, cc in EGO:
            r = int(np.trunc(200.0 - (2.0 * y + rr)))
            c = int(np.trunc(2.0 * x + cc))
            r = min(max(r, 0), GRID - 1)          # clip first: the in-bounds mask is then all true
            c = min(max(c, 0), GRID - 1)
            if occ[t, r, c]:
                hit = True
                break
        out.append(hit)
    return out


def centre_coll(traj, occ):
    out = []
    for t in range(STEPS):
        x, y = traj[t]
        row = int(np.trunc((24.875 - y) / 0.5))   # -bx/2 = 24.875: the inherited quirk
        col = int(np.trunc((24.875 + x) / 0.5))
        out.append(bool(0 <= row < GRID and 0 <= col < GRID and occ[t, row, col]))
    return out


def sample_metrics(pred, gt_pos, occ):
    pred = np.asarray(pred, dtype=np.float64)
    l2 = [math.hypot(pred[t, 0] - gt_pos[t, 0], pred[t, 1] - gt_pos[t, 1]) for t in range(STEPS)]
    gt_c = box_coll(gt_pos, occ)
    pb = box_coll(pred, occ)
    pc = centre_coll(pred, occ)
    obj_box = [1.0 if (pb[t] and not gt_c[t]) else 0.0 for t in range(STEPS)]
    obj_ctr = [1.0 if (pc[t] and not gt_c[t]) else 0.0 for t in range(STEPS)]
    m = {}
    for k in HORIZONS:
        n = 2 * k
        m[f"plan_L2_{k}s"] = sum(l2[:n]) / n
        m[f"plan_obj_box_col_{k}s"] = sum(obj_box[:n]) / n
        m[f"plan_obj_col_{k}s"] = sum(obj_ctr[:n]) / n
        m[f"plan_L2_stp3_{k}s"] = l2[n - 1]
        m[f"plan_obj_box_col_stp3_{k}s"] = obj_box[n - 1]
        m[f"plan_obj_col_stp3_{k}s"] = obj_ctr[n - 1]
    steps = {
        "l2": l2,
        "gt_coll": [1 if v else 0 for v in gt_c],
        "obj_box_coll": [int(v) for v in obj_box],
        "obj_coll": [int(v) for v in obj_ctr],
        "occupied_cells": [int(occ[t].sum()) for t in range(STEPS)],
        "occupied_index_sum": [int(np.flatnonzero(occ[t]).sum()) for t in range(STEPS)],
    }
    return m, steps


def protocols(rows):
    """rows: list of per-sample metric dicts (valid samples only)."""
    def mean(key):
        return sum(r[key] for r in rows) / len(rows) if rows else None

    out = {}
    for proto, sfx in (("AVG", ""), ("MAX", "stp3_")):
        block = {}
        for name, key, scale in (("L2_m", "plan_L2_" + sfx, 1.0),
                                 ("CR_pct", "plan_obj_box_col_" + sfx, 100.0),
                                 ("CR_centre_pct", "plan_obj_col_" + sfx, 100.0)):
            vals = {}
            for k in HORIZONS:
                v = mean(f"{key}{k}s")
                vals[f"{k}s"] = None if v is None else v * scale
            vals["avg"] = None if not rows else sum(vals[f"{k}s"] for k in HORIZONS) / len(HORIZONS)
            block[name] = vals
        out[proto] = block
    return out


def load_scene(path):
    f = os.path.join(path, "scene.json") if os.path.isdir(path) else path
    with open(f) as fh:
        return json.load(fh)["frames"]


def evaluate(scene_paths, pred_path):
    with open(pred_path) as fh:
        preds = json.load(fh)["predictions"]
    per_sample, valid_rows, by_cmd = [], [], {"straight": [], "left": [], "right": []}
    for sp in scene_paths:
        for fr in load_scene(sp):
            tok, gt = fr["token"], fr["gt"]
            offs = np.asarray(gt["ego_fut_trajs"], dtype=np.float64)
            gt_pos = np.cumsum(offs, axis=0)
            masks = gt["ego_fut_masks"]
            valid = gt.get("fut_valid_flag")
            if valid is None:
                valid = all(m == 1 for m in masks)
            valid = bool(valid)
            occ = occupancy(gt["gt_bboxes_3d"], gt["gt_attr_labels"])
            m, steps = sample_metrics(preds[tok], gt_pos, occ)
            e = {"token": tok, "command": fr["command"], "valid": valid}
            e.update(m)
            e["steps"] = steps
            per_sample.append(e)
            if valid:
                valid_rows.append(m)
                by_cmd[fr["command"]].append(m)
    by_cmd["turns"] = by_cmd["left"] + by_cmd["right"]
    return {
        "n_samples": len(per_sample),
        "n_valid": len(valid_rows),
        "protocols": protocols(valid_rows),
        "per_command": {k: {"n_valid": len(v), "protocols": protocols(v)} for k, v in by_cmd.items()},
        "per_sample": per_sample,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--predictions", required=True)
    ap.add_argument("--scene", action="append", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    rep = evaluate(a.scene, a.predictions)
    with open(a.out, "w") as fh:
        json.dump(rep, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
