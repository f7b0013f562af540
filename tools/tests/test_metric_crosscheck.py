"""tools/metric_reference.py: its rasteriser against OpenCV 4.7's cells (fixture) and hand cases,
and its metric on small cases with known answers. The Rust-vs-Python comparison on random cases is
tests/eval_metrics.rs::cross_check_against_python_reference_on_random_cases."""
import json
import math
import os

import numpy as np

import metric_reference as M

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _fill(h, w, pts):
    g = np.zeros((h, w), np.uint8)
    M.fill_poly(g, pts)
    return g


def test_fill_matches_opencv_4_7_fixture():
    with open(os.path.join(REPO, "tests", "golden", "eval", "fillpoly_cv47.json")) as fh:
        doc = json.load(fh)
    assert doc["opencv"].startswith("4.7.")
    bad = []
    for i, c in enumerate(doc["cases"]):
        want = np.zeros((c["h"], c["w"]), np.uint8)
        for r, c0, c1 in c["spans"]:
            want[r, c0:c1 + 1] = 1
        got = _fill(c["h"], c["w"], [tuple(p) for p in c["pts"]])
        if not np.array_equal(got, want):
            bad.append(i)
    assert not bad, f"cases differing from OpenCV 4.7: {bad}"


def test_fill_hand_cases():
    g = _fill(6, 8, [(2, 1), (5, 1), (5, 3), (2, 3)])
    assert g.sum() == 12 and g[1:4, 2:6].all()
    g = _fill(6, 7, [(3, 0), (5, 2), (3, 4), (1, 2)])
    assert [list(np.flatnonzero(r)) for r in g[:5]] == [[3], [2, 3, 4], [1, 2, 3, 4, 5], [2, 3, 4], [3]]
    g = _fill(3, 8, [(0, 0), (6, 1), (0, 1)])
    assert [list(np.flatnonzero(r)) for r in g[:2]] == [[0, 1, 2, 3], [0, 1, 2, 3, 4, 5, 6]]
    assert _fill(5, 5, [(3, 3)] * 4).sum() == 1


def test_ego_footprint_is_32_cells():
    assert len(M.EGO) == 32
    assert sorted(set(M.EGO[:, 0])) == list(range(97, 105))
    assert sorted(set(M.EGO[:, 1])) == list(range(98, 102))


def _car(x0, x1, y0, y1, masks=(1,) * 6):
    box = [(x0 + x1) / 2, (y0 + y1) / 2, 0, y1 - y0, x1 - x0, 1.5, -math.pi / 2, 0, 0]
    att = [0.0] * 12 + list(masks) + [0.0] * 9 + [17.0] + [0.0] * 6
    return box, att


def test_metric_known_answers():
    gt = np.array([[0.0, t + 1.0] for t in range(6)])
    pred = np.array([[6.0, t + 1.0] for t in range(6)])
    b1, a1 = _car(5, 7, -10, 20)
    b2, a2 = _car(-1, 1, -10, 20, masks=(0, 0, 0, 1, 1, 1))
    occ = M.occupancy([b1, b2], [a1, a2])
    m, steps = M.sample_metrics(pred, gt, occ)
    assert steps["gt_coll"] == [0, 0, 0, 1, 1, 1]
    assert steps["obj_box_coll"] == [1, 1, 1, 0, 0, 0]
    assert (m["plan_obj_box_col_1s"], m["plan_obj_box_col_2s"], m["plan_obj_box_col_3s"]) == (1.0, 0.75, 0.5)
    assert (m["plan_obj_box_col_stp3_1s"], m["plan_obj_box_col_stp3_2s"], m["plan_obj_box_col_stp3_3s"]) == (1.0, 0.0, 0.0)
    assert abs(m["plan_L2_1s"] - 6.0) < 1e-12 and abs(m["plan_L2_stp3_3s"] - 6.0) < 1e-12
