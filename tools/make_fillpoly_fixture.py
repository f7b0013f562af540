#!/usr/bin/env python3
"""Writes tests/golden/eval/fillpoly_cv47.json: polygons and the cells OpenCV 4.7's cv2.fillPoly sets.

The fixture pins the rasteriser of the metric (ssr-head.md §6.3, io.md §4: "OpenCV 4.7's fillPoly
rules") to the real library. It needs opencv-python-headless==4.7.0.72 (and numpy<2 for that
wheel), which is not part of tools/requirements.txt: run it in a separate environment, e.g.

    python3 -m venv /tmp/cv47 && /tmp/cv47/bin/pip install numpy==1.26.4 opencv-python-headless==4.7.0.72
    /tmp/cv47/bin/python tools/make_fillpoly_fixture.py

The Rust test (tests/eval_metrics.rs) and the Python test (tools/tests/test_metric_crosscheck.py)
check their own rasterisers against this file; neither needs OpenCV.
"""
import json
import math
import os

import cv2
import numpy as np

assert cv2.__version__.startswith("4.7."), cv2.__version__
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(REPO, "tests", "golden", "eval", "fillpoly_cv47.json")


def box(rng, cx, cy, l, w):
    th = rng.uniform(-math.pi, math.pi)
    pts = []
    for ax, ay in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)):
        x = cx + ax * math.cos(th) - ay * math.sin(th)
        y = cy + ax * math.sin(th) + ay * math.cos(th)
        pts.append([int(np.round(x)), int(np.round(y))])
    return pts


def main():
    rng = np.random.default_rng(47)
    cases = []
    for i in range(300):
        h = w = 200
        if i < 150:        # agent-sized rotated boxes inside the grid
            pts = box(rng, *rng.uniform(5, 195, 2), *rng.uniform(0.5, 25, 2))
        elif i < 200:      # boxes crossing the borders (clipped outline, clipped spans)
            pts = box(rng, *rng.uniform(-15, 215, 2), *rng.uniform(5, 60, 2))
        elif i < 250:      # arbitrary polygons, self-intersections allowed (even-odd)
            n = int(rng.integers(3, 8))
            c = rng.integers(0, 200, 2)
            pts = (c + rng.integers(-20, 21, (n, 2))).tolist()
        else:              # small grids, degenerate and thin polygons
            h, w = (int(v) for v in rng.integers(3, 15, 2))
            n = int(rng.integers(1, 6))
            pts = rng.integers(-6, 20, (n, 2)).tolist()
            if i % 5 == 0:
                pts = [pts[0]] * max(n, 2)
            if i % 7 == 0 and n >= 2:
                pts = [pts[0], pts[1], pts[0]]
        img = np.zeros((h, w), np.uint8)
        cv2.fillPoly(img, [np.array(pts, np.int32)], 1)
        spans = []
        for r in range(h):
            cols = np.flatnonzero(img[r])
            if len(cols) == 0:
                continue
            start = prev = int(cols[0])
            for c in cols[1:]:
                c = int(c)
                if c != prev + 1:
                    spans.append([r, start, prev])
                    start = c
                prev = c
            spans.append([r, start, prev])
        cases.append({"h": h, "w": w, "pts": [[int(a), int(b)] for a, b in pts], "spans": spans,
                      "cells": int(img.sum())})
    doc = {"what": "cv2.fillPoly(img, [pts as (col, row) int32], 1) on a zero uint8 image of h x w; "
                   "spans are [row, first col, last col] runs of set cells",
           "opencv": cv2.__version__, "cases": cases}
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as fh:
        json.dump(doc, fh, separators=(",", ":"))
        fh.write("\n")
    print(f"wrote {OUT}: {len(cases)} cases, {sum(c['cells'] for c in cases)} cells")


if __name__ == "__main__":
    main()
