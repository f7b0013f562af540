//! Open-loop planning metrics (ssr-head.md §6): hand-built cases with known answers, the
//! OpenCV-4.7 rasteriser against its fixture, the `eval` command line, and a cross-check against
//! the independent Python implementation (tools/metric_reference.py) on random cases.

use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};
use std::process::Command as Proc;

use serde_json::{json, Value};
use ssr_gpu::eval::metrics::{box_coll, centre_coll, ego_footprint, EGO_CC, EGO_RR};
use ssr_gpu::eval::occupancy::{agent_polygon, draw_line, fill_poly, occupancy, to_pixel, Mask, GRID};
use ssr_gpu::eval::scene_gt::{Agent, Command, EvalFrame, FrameGt, STEPS};
use ssr_gpu::eval::{build_report, score_frame};

type Traj = [[f64; 2]; STEPS];

const REPO: &str = env!("CARGO_MANIFEST_DIR");

/// A static agent (no motion) with box yaw `yaw` (box convention) and all future masks 1.
fn agent(x: f64, y: f64, l: f64, w: f64, yaw: f64, category: i64) -> Agent {
    Agent {
        x,
        y,
        w,
        l,
        yaw,
        fut_offsets: [[0.0; 2]; STEPS],
        fut_masks: [true; STEPS],
        category,
        fut_yaw_deltas: [0.0; STEPS],
    }
}

/// An axis-aligned static car covering x ∈ [x0, x1], y ∈ [y0, y1] (box yaw −π/2 → θ₀ = 0, so l
/// runs along x).
fn car_rect(x0: f64, x1: f64, y0: f64, y1: f64) -> Agent {
    agent((x0 + x1) / 2.0, (y0 + y1) / 2.0, x1 - x0, y1 - y0, -FRAC_PI_2, 17)
}

fn offsets_of(pos: &Traj) -> Traj {
    let mut out = [[0.0; 2]; STEPS];
    let mut prev = [0.0, 0.0];
    for t in 0..STEPS {
        out[t] = [pos[t][0] - prev[0], pos[t][1] - prev[1]];
        prev = pos[t];
    }
    out
}

/// GT ego: straight ahead along x = 0, 1 m per step (offsets exact in binary).
fn straight_gt() -> Traj {
    std::array::from_fn(|t| [0.0, (t + 1) as f64])
}

fn frame(token: &str, gt_pos: &Traj, agents: Vec<Agent>, valid: bool) -> EvalFrame {
    EvalFrame {
        token: token.into(),
        command: Command::Straight,
        gt: FrameGt { ego_fut_trajs: offsets_of(gt_pos), ego_fut_masks: [true; STEPS], fut_valid: valid, agents },
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

// ------------------------------------------------------------------------------------------------
// L2

#[test]
fn prediction_equal_to_gt_scores_zero() {
    let gt = straight_gt();
    let f = frame("a", &gt, vec![car_rect(5.0, 7.0, -10.0, 20.0)], true);
    let s = score_frame(&f, &gt, Path::new("x"));
    assert!(s.metrics.l2.iter().all(|&v| v == 0.0));
    for h in 0..3 {
        assert_eq!(s.metrics.avg[h].l2, 0.0);
        assert_eq!(s.metrics.max[h].l2, 0.0);
        assert_eq!(s.metrics.avg[h].box_col, 0.0);
        assert_eq!(s.metrics.max[h].box_col, 0.0);
    }
    assert_eq!(s.metrics.gt_coll, [false; STEPS]);
}

#[test]
fn constant_offset_gives_known_l2_in_both_protocols() {
    let gt = straight_gt();
    let pred: Traj = std::array::from_fn(|t| [gt[t][0] + 0.3, gt[t][1] + 0.4]);
    let s = score_frame(&frame("a", &gt, vec![], true), &pred, Path::new("x"));
    for t in 0..STEPS {
        assert!(close(s.metrics.l2[t], 0.5), "step {t}: {}", s.metrics.l2[t]);
    }
    for h in 0..3 {
        assert!(close(s.metrics.avg[h].l2, 0.5));
        assert!(close(s.metrics.max[h].l2, 0.5));
    }
    // growing offset: L2_t = 0.1 (t + 1) → AVG = mean of the first 2k, MAX = value at step 2k − 1
    let pred: Traj = std::array::from_fn(|t| [gt[t][0], gt[t][1] + 0.1 * (t + 1) as f64]);
    let s = score_frame(&frame("a", &gt, vec![], true), &pred, Path::new("x"));
    let (avg, max) = ([0.15, 0.25, 0.35], [0.2, 0.4, 0.6]);
    for h in 0..3 {
        assert!((s.metrics.avg[h].l2 - avg[h]).abs() < 1e-9, "AVG {h}: {}", s.metrics.avg[h].l2);
        assert!((s.metrics.max[h].l2 - max[h]).abs() < 1e-9, "MAX {h}: {}", s.metrics.max[h].l2);
    }
}

// ------------------------------------------------------------------------------------------------
// collisions

/// Prediction 6 m to the right of the GT, along the same forward motion.
fn right_pred() -> Traj {
    std::array::from_fn(|t| [6.0, (t + 1) as f64])
}

fn expected_avg_max(coll: [bool; STEPS]) -> ([f64; 3], [f64; 3]) {
    let mut avg = [0.0; 3];
    let mut max = [0.0; 3];
    for h in 0..3 {
        let n = 2 * (h + 1);
        avg[h] = coll[..n].iter().filter(|&&c| c).count() as f64 / n as f64;
        max[h] = if coll[n - 1] { 1.0 } else { 0.0 };
    }
    (avg, max)
}

#[test]
fn agent_on_the_planned_path_from_step_k_collides_from_k_on() {
    let gt = straight_gt();
    for k in 0..STEPS {
        // a long car along the predicted path (x ∈ [5, 7]), present only from step k on
        let mut a = car_rect(5.0, 7.0, -10.0, 20.0);
        for t in 0..STEPS {
            a.fut_masks[t] = t >= k;
        }
        let s = score_frame(&frame("a", &gt, vec![a], true), &right_pred(), Path::new("x"));
        let want: [bool; STEPS] = std::array::from_fn(|t| t >= k);
        assert_eq!(s.metrics.obj_box_coll, want, "k = {k}");
        assert_eq!(s.metrics.gt_coll, [false; STEPS]);
        let (avg, max) = expected_avg_max(want);
        for h in 0..3 {
            assert!(close(s.metrics.avg[h].box_col, avg[h]), "k {k} AVG {h}");
            assert!(close(s.metrics.max[h].box_col, max[h]), "k {k} MAX {h}");
        }
    }
}

#[test]
fn steps_where_the_gt_collides_count_zero_but_stay_in_the_denominator() {
    let gt = straight_gt();
    let on_pred = car_rect(5.0, 7.0, -10.0, 20.0);
    // another car on the GT path (x ∈ [−1, 1]) from step 3 on
    let mut on_gt = car_rect(-1.0, 1.0, -10.0, 20.0);
    on_gt.fut_masks = [false, false, false, true, true, true];
    let s = score_frame(&frame("a", &gt, vec![on_pred, on_gt], true), &right_pred(), Path::new("x"));
    assert_eq!(s.metrics.gt_coll, [false, false, false, true, true, true]);
    assert_eq!(s.metrics.obj_box_coll, [true, true, true, false, false, false]);
    // AVG: 2/2, 3/4 (not 3/3), 3/6; MAX: steps 1, 3, 5
    let avg = [1.0, 0.75, 0.5];
    let max = [1.0, 0.0, 0.0];
    for h in 0..3 {
        assert!(close(s.metrics.avg[h].box_col, avg[h]), "AVG {h}: {}", s.metrics.avg[h].box_col);
        assert!(close(s.metrics.max[h].box_col, max[h]), "MAX {h}");
    }
}

#[test]
fn masked_agent_steps_are_not_occupied_but_advance_the_motion() {
    let gt = straight_gt();
    let mut a = car_rect(5.0, 7.0, -10.0, 20.0);
    a.fut_masks = [true, true, false, false, true, true];
    let s = score_frame(&frame("a", &gt, vec![a], true), &right_pred(), Path::new("x"));
    assert_eq!(s.metrics.obj_box_coll, [true, true, false, false, true, true]);
    assert_eq!(s.occupied_cells[2], 0);
    assert_eq!(s.occupied_cells[3], 0);

    // a pedestrian that moves +x 1 m per step, masked on steps 0–2: at step 3 it is 4 m further
    let mut p = agent(-20.0, 10.0, 0.4, 0.4, -FRAC_PI_2, 3);
    p.fut_offsets = [[1.0, 0.0]; STEPS];
    p.fut_masks = [false, false, false, true, true, true];
    let occ = occupancy(&[p]);
    for t in 0..3 {
        assert_eq!(occ.steps[t].count(), 0);
    }
    for t in 3..STEPS {
        let (c, r) = to_pixel(-20.0 + (t + 1) as f64, 10.0);
        assert!(occ.at(t, r as usize, c as usize), "step {t}");
    }
}

#[test]
fn pedestrians_are_occupancy_and_other_categories_are_ignored() {
    for (cat, occupied) in
        [(1, false), (2, true), (8, true), (9, false), (13, false), (14, true), (23, true), (24, false)]
    {
        let occ = occupancy(&[agent(0.0, 10.0, 2.0, 2.0, 0.0, cat)]);
        assert_eq!(occ.steps[0].count() > 0, occupied, "category {cat}");
    }
}

#[test]
fn invalid_samples_are_scored_but_not_averaged() {
    let gt = straight_gt();
    let good: Traj = std::array::from_fn(|t| [gt[t][0] + 0.3, gt[t][1] + 0.4]);
    let bad: Traj = std::array::from_fn(|t| [gt[t][0] + 6.0, gt[t][1] + 8.0]);
    let s1 = score_frame(&frame("valid", &gt, vec![], true), &good, Path::new("x"));
    let s2 = score_frame(&frame("invalid", &gt, vec![car_rect(5.0, 7.0, -10.0, 20.0)], false), &bad, Path::new("x"));
    let r = build_report(vec![s1, s2], None, vec![]);
    assert_eq!(r.samples.len(), 2);
    assert_eq!(r.n_valid(), 1);
    let o = r.overall.unwrap();
    for h in 0..3 {
        assert!(close(o.avg.l2_m[h], 0.5));
        assert!(close(o.max.l2_m[h], 0.5));
        assert_eq!(o.avg.cr_pct[h], 0.0);
    }
    // only invalid samples: no summary at all
    let s3 = score_frame(&frame("invalid", &gt, vec![], false), &bad, Path::new("x"));
    assert!(build_report(vec![s3], None, vec![]).overall.is_none());
}

#[test]
fn ego_footprint_is_the_32_cells_of_the_original() {
    let fp = ego_footprint();
    assert_eq!(fp.len(), 32);
    assert_eq!(EGO_RR, 97..=104);
    assert_eq!(EGO_CC, 98..=101);
    // the same set from the rectangle: cells whose centre lies strictly inside rows
    // (−2.042 + 0.5 + 49.75)/0.5 … (2.042 + 0.5 + 49.75)/0.5, cols (∓0.925 + 49.75)/0.5
    let (r0, r1) = ((-4.084 / 2.0 + 0.5 + 49.75) / 0.5, (4.084 / 2.0 + 0.5 + 49.75) / 0.5);
    let (c0, c1) = ((-1.85 / 2.0 + 49.75) / 0.5, (1.85 / 2.0 + 49.75) / 0.5);
    let mut from_rect = vec![];
    for r in 0..GRID as i64 {
        for c in 0..GRID as i64 {
            if (r as f64) > r0 && (r as f64) < r1 && (c as f64) > c0 && (c as f64) < c1 {
                from_rect.push((r, c));
            }
        }
    }
    assert_eq!(fp, from_rect);
    // a single occupied cell is hit exactly when it is one of the 32 cells at the origin
    let mut hits = 0;
    for r in 90..112 {
        for c in 90..110 {
            let mut occ = occupancy(&[]);
            occ.steps[0].cells[r * GRID + c] = 1;
            if box_coll(&[[0.0; 2]; STEPS], &occ)[0] {
                hits += 1;
                // at the origin, r = 200 − rr and c = cc
                assert!(EGO_RR.contains(&(200 - r as i64)) && EGO_CC.contains(&(c as i64)), "({r}, {c})");
            }
        }
    }
    assert_eq!(hits, 32);
}

#[test]
fn cell_indices_are_truncated_not_rounded() {
    // a one-column wall at grid column 151 (x ≈ 25.6 m), rows of y ∈ [−10, 10]
    let wall = agent(25.625, 0.0, 0.15, 20.0, -FRAC_PI_2, 17);
    let occ = occupancy(&[wall]);
    assert!(occ.at(0, 100, 151) && !occ.at(0, 100, 150) && !occ.at(0, 100, 152));
    // x = 24.85: 2x + cc = 147.7 … 150.7 → columns 147–150 (rounding would reach 151)
    assert!(!box_coll(&[[24.85, 0.0]; STEPS], &occ)[0]);
    // x = 25.35: 2x + 101 = 151.7 → column 151
    assert!(box_coll(&[[25.35, 0.0]; STEPS], &occ)[0]);
}

#[test]
fn out_of_grid_plans_are_clipped_to_the_border_before_the_test() {
    // a car on the right border column (x ∈ [49, 51] → columns 198, 199), y ∈ [−10, 10]
    let occ = occupancy(&[car_rect(49.0, 51.0, -10.0, 10.0)]);
    assert!(occ.at(0, 100, 199));
    // a plan at x = 200 m is far outside; its cells clip to column 199 and still collide
    assert!(box_coll(&[[200.0, 0.0]; STEPS], &occ)[0]);
    // ... whereas the centre-point test is bounds-checked and sees nothing
    assert!(!centre_coll(&[[200.0, 0.0]; STEPS], &occ)[0]);
}

#[test]
fn centre_point_test_uses_the_24_875_offset_and_truncation() {
    // prediction at (6, 3): row = trunc((24.875 − 3)/0.5) = 43, col = trunc((24.875 + 6)/0.5) = 61,
    // i.e. the cell of (−19.25, 28.25) m, not the one under the ego
    let gt = straight_gt();
    let pred: Traj = [[6.0, 3.0]; STEPS];
    let ped = agent(-19.25, 28.25, 0.6, 0.6, -FRAC_PI_2, 2);
    let occ = occupancy(&[ped.clone()]);
    assert!(occ.at(0, 43, 61));
    assert_eq!(centre_coll(&pred, &occ), [true; STEPS]);
    assert_eq!(box_coll(&pred, &occ), [false; STEPS]);
    let s = score_frame(&frame("a", &gt, vec![ped], true), &pred, Path::new("x"));
    assert_eq!(s.metrics.obj_coll, [true; STEPS]);
    assert_eq!(s.metrics.obj_box_coll, [false; STEPS]);
    // truncation toward zero: y = 25 gives (24.875 − 25)/0.5 = −0.25 → row 0 (floor would be −1,
    // out of the grid); col = trunc(49.75) = 49
    let ped0 = agent(-25.25, 49.75, 0.3, 0.3, -FRAC_PI_2, 2);
    let occ = occupancy(&[ped0]);
    assert!(occ.at(0, 0, 49));
    assert!(centre_coll(&[[0.0, 25.0]; STEPS], &occ)[0]);
    // masked by a colliding GT: counted 0
    let wall = car_rect(-1.0, 1.0, -10.0, 20.0);
    let s = score_frame(
        &frame("a", &gt, vec![agent(-19.25, 28.25, 0.6, 0.6, -FRAC_PI_2, 2), wall], true),
        &pred,
        Path::new("x"),
    );
    assert_eq!(s.metrics.gt_coll, [true; STEPS]);
    assert_eq!(s.metrics.obj_coll, [false; STEPS]);
}

#[test]
fn pixel_rounding_is_half_to_even() {
    // (x + 50)/0.5 = 100.5 → 100; 101.5 → 102
    assert_eq!(to_pixel(0.25, 0.0).0, 100);
    assert_eq!(to_pixel(0.75, 0.0).0, 102);
    // row = (50 − y)/0.5: y = 0.25 → 99.5 → 100; y = −0.25 → 100.5 → 100
    assert_eq!(to_pixel(0.0, 0.25).1, 100);
    assert_eq!(to_pixel(0.0, -0.25).1, 100);
    // box yaw −π/2 → θ₀ = 0: the l side runs along +x
    let p = agent_polygon(0.0, 0.0, 0.0, 4.0, 2.0);
    assert_eq!(p, [(104, 98), (96, 98), (96, 102), (104, 102)]);
}

// ------------------------------------------------------------------------------------------------
// rasteriser

fn cells_of(m: &Mask) -> Vec<(usize, usize)> {
    m.cells_rc()
}

fn rows_to_cells(rows: &[(usize, &[usize])]) -> Vec<(usize, usize)> {
    let mut v: Vec<(usize, usize)> = rows.iter().flat_map(|(r, cs)| cs.iter().map(move |&c| (*r, c))).collect();
    v.sort();
    v
}

#[test]
fn fill_axis_aligned_rectangle_includes_the_border() {
    let mut m = Mask::new(6, 8);
    fill_poly(&mut m, &[(2, 1), (5, 1), (5, 3), (2, 3)]);
    let want: Vec<_> = (1..=3).flat_map(|r| (2..=5).map(move |c| (r, c))).collect();
    assert_eq!(cells_of(&m), want);
}

#[test]
fn fill_diamond() {
    // outline: three 45° lines per side; interior rows 1–3 from the even-odd spans; the bottom
    // vertex row (4) is outline only
    let mut m = Mask::new(6, 7);
    fill_poly(&mut m, &[(3, 0), (5, 2), (3, 4), (1, 2)]);
    let want = rows_to_cells(&[(0, &[3]), (1, &[2, 3, 4]), (2, &[1, 2, 3, 4, 5]), (3, &[2, 3, 4]), (4, &[3])]);
    assert_eq!(cells_of(&m), want);
}

#[test]
fn fill_rotated_rectangle() {
    // sides (4, 2) and (−1, 2). Outline: D→A (0,2),(0,1),(1,0); A→B (1,0),(2,0),(3,1),(4,1),(5,2);
    // B→C (4,4),(4,3),(5,2); C→D (0,2),(1,2),(2,3),(3,3),(4,4). Interior (x in 16.16, slopes
    // −0.5, 2, −0.5, 2): row 0 x = 1..1, row 1 x = 0.5..3 → 1..3, row 2 x = 0..5, row 3 x = 2..4.5
    // → 2..4, row 4 none.
    let mut m = Mask::new(6, 7);
    fill_poly(&mut m, &[(1, 0), (5, 2), (4, 4), (0, 2)]);
    let want =
        rows_to_cells(&[(0, &[1, 2]), (1, &[0, 1, 2, 3, 4]), (2, &[0, 1, 2, 3, 4, 5]), (3, &[2, 3, 4]), (4, &[4])]);
    assert_eq!(cells_of(&m), want);
}

#[test]
fn fill_thin_and_degenerate_polygons() {
    // sliver triangle: the interior covers only column 0 of row 0; the rest is outline
    let mut m = Mask::new(3, 8);
    fill_poly(&mut m, &[(0, 0), (6, 1), (0, 1)]);
    assert_eq!(cells_of(&m), rows_to_cells(&[(0, &[0, 1, 2, 3]), (1, &[0, 1, 2, 3, 4, 5, 6])]));
    // all vertices on one row: a line
    let mut m = Mask::new(4, 6);
    fill_poly(&mut m, &[(1, 2), (4, 2), (4, 2), (1, 2)]);
    assert_eq!(cells_of(&m), rows_to_cells(&[(2, &[1, 2, 3, 4])]));
    // all vertices equal: one cell
    let mut m = Mask::new(5, 5);
    fill_poly(&mut m, &[(3, 3); 4]);
    assert_eq!(cells_of(&m), vec![(3, 3)]);
    // partly outside on the left: clipped
    let mut m = Mask::new(4, 4);
    fill_poly(&mut m, &[(-3, 1), (4, 1), (4, 2), (-3, 2)]);
    assert_eq!(cells_of(&m), rows_to_cells(&[(1, &[0, 1, 2, 3]), (2, &[0, 1, 2, 3])]));
    // entirely outside: nothing
    let mut m = Mask::new(4, 4);
    fill_poly(&mut m, &[(10, 10), (20, 10), (20, 20)]);
    assert_eq!(m.count(), 0);
    // a line drawn right to left equals the one drawn left to right
    let (mut a, mut b) = (Mask::new(10, 10), Mask::new(10, 10));
    draw_line(&mut a, (1, 2), (8, 5));
    draw_line(&mut b, (8, 5), (1, 2));
    assert_eq!(a, b);
}

#[test]
fn fill_matches_opencv_4_7_fixture() {
    let path = Path::new(REPO).join("tests/golden/eval/fillpoly_cv47.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(doc["opencv"].as_str().unwrap().starts_with("4.7."));
    let cases = doc["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 300);
    let mut bad = vec![];
    for (i, c) in cases.iter().enumerate() {
        let (h, w) = (c["h"].as_u64().unwrap() as usize, c["w"].as_u64().unwrap() as usize);
        let pts: Vec<(i64, i64)> =
            c["pts"].as_array().unwrap().iter().map(|p| (p[0].as_i64().unwrap(), p[1].as_i64().unwrap())).collect();
        let mut want = Mask::new(h, w);
        for s in c["spans"].as_array().unwrap() {
            let (r, c0, c1) =
                (s[0].as_u64().unwrap() as usize, s[1].as_u64().unwrap() as usize, s[2].as_u64().unwrap() as usize);
            for col in c0..=c1 {
                want.cells[r * w + col] = 1;
            }
        }
        assert_eq!(want.count() as u64, c["cells"].as_u64().unwrap());
        let mut got = Mask::new(h, w);
        fill_poly(&mut got, &pts);
        if got != want {
            bad.push(format!("case {i} {pts:?}: {} cells, OpenCV {}", got.count(), want.count()));
        }
    }
    assert!(bad.is_empty(), "{} of 300 differ from OpenCV 4.7:\n{}", bad.len(), bad.join("\n"));
}

// ------------------------------------------------------------------------------------------------
// files and the command line

fn agent_json(a: &Agent) -> (Value, Value) {
    let mut attr = vec![0.0; 34];
    for t in 0..STEPS {
        attr[2 * t] = a.fut_offsets[t][0];
        attr[2 * t + 1] = a.fut_offsets[t][1];
        attr[12 + t] = if a.fut_masks[t] { 1.0 } else { 0.0 };
        attr[28 + t] = a.fut_yaw_deltas[t];
    }
    attr[27] = a.category as f64;
    (json!([a.x, a.y, 0.0, a.w, a.l, 1.5, a.yaw, 0.0, 0.0]), json!(attr))
}

fn frame_json(
    token: &str,
    command: &str,
    gt_pos: &Traj,
    agents: &[Agent],
    valid: Option<bool>,
    masks: [u8; STEPS],
) -> Value {
    let (boxes, attrs): (Vec<Value>, Vec<Value>) = agents.iter().map(agent_json).unzip();
    let mut gt = json!({
        "ego_fut_trajs": offsets_of(gt_pos),
        "ego_fut_masks": masks,
        "gt_bboxes_3d": boxes,
        "gt_attr_labels": attrs,
    });
    if let Some(v) = valid {
        gt["fut_valid_flag"] = json!(v);
    }
    json!({"token": token, "scene_token": "s", "command": command, "gt": gt})
}

fn write_scene(dir: &Path, frames: Vec<Value>) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("scene.json"),
        serde_json::to_string_pretty(&json!({"version": 1, "frames": frames})).unwrap(),
    )
    .unwrap();
    dir.to_path_buf()
}

fn write_preds(path: &Path, preds: &[(&str, Traj)]) {
    let m: serde_json::Map<String, Value> = preds.iter().map(|(t, p)| (t.to_string(), json!(p))).collect();
    std::fs::write(path, serde_json::to_string(&json!({"predictions": m})).unwrap()).unwrap();
}

fn bin() -> Proc {
    Proc::new(env!("CARGO_BIN_EXE_ssr-gpu"))
}

/// A 3-frame scene: f0 straight, exact; f1 left, 0.5 m off and colliding from step 2; f2 right,
/// invalid (a zero ego mask, no fut_valid_flag).
fn demo_scene(dir: &Path) -> (PathBuf, PathBuf) {
    let gt = straight_gt();
    let mut car = car_rect(5.0, 7.0, -10.0, 20.0);
    car.fut_masks = [false, false, true, true, true, true];
    let off: Traj = std::array::from_fn(|t| [gt[t][0] + 0.3, gt[t][1] + 0.4]);
    let scene = write_scene(
        &dir.join("scene"),
        vec![
            frame_json("f0", "straight", &gt, &[], None, [1; 6]),
            frame_json("f1", "left", &gt, &[car.clone()], Some(true), [1; 6]),
            frame_json("f2", "right", &gt, &[car], None, [1, 1, 1, 1, 1, 0]),
        ],
    );
    let preds = dir.join("pred.json");
    write_preds(&preds, &[("f0", gt), ("f1", right_pred()), ("f2", off)]);
    (scene, preds)
}

#[test]
fn cli_eval_writes_json_and_png() {
    let tmp = tempfile::tempdir().unwrap();
    let (scene, preds) = demo_scene(tmp.path());
    let out = tmp.path().join("metrics.json");
    let png = tmp.path().join("l2.png");
    let o = bin()
        .args(["eval", "--predictions"])
        .arg(&preds)
        .arg("--scene")
        .arg(&scene)
        .arg("--out")
        .arg(&out)
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "stdout:\n{stdout}\nstderr:\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("AVG") && stdout.contains("MAX") && stdout.contains("L2 (m)") && stdout.contains("CR (%)"),
        "{stdout}"
    );
    assert!(stdout.contains("straight") && stdout.contains("turns"), "{stdout}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["n_samples"], 3);
    assert_eq!(v["n_valid"], 2);
    let toks: Vec<&str> = v["per_sample"].as_array().unwrap().iter().map(|s| s["token"].as_str().unwrap()).collect();
    assert_eq!(toks, ["f0", "f1", "f2"]);
    assert_eq!(v["per_sample"][2]["valid"], false);
    // f0: L2 0, f1: L2 6.0 at every step → mean 3.0 in both protocols
    for p in ["AVG", "MAX"] {
        for k in ["1s", "2s", "3s", "avg"] {
            assert!((v["protocols"][p]["L2_m"][k].as_f64().unwrap() - 3.0).abs() < 1e-9, "{p} {k}");
        }
    }
    // f1 collides from step 2: AVG per sample 0/2, 2/4, 4/6 → over 2 samples ×100: 0, 25, 33.3
    let cr = &v["protocols"]["AVG"]["CR_pct"];
    assert!((cr["1s"].as_f64().unwrap() - 0.0).abs() < 1e-9);
    assert!((cr["2s"].as_f64().unwrap() - 25.0).abs() < 1e-9);
    assert!((cr["3s"].as_f64().unwrap() - 100.0 / 3.0).abs() < 1e-9);
    // MAX: steps 1, 3, 5 → 0, 1, 1 → 0 %, 50 %, 50 %
    let cr = &v["protocols"]["MAX"]["CR_pct"];
    assert_eq!(cr["1s"].as_f64().unwrap(), 0.0);
    assert_eq!(cr["2s"].as_f64().unwrap(), 50.0);
    assert_eq!(cr["3s"].as_f64().unwrap(), 50.0);
    assert_eq!(v["per_command"]["straight"]["n_valid"], 1);
    assert_eq!(v["per_command"]["turns"]["n_valid"], 1);
    assert_eq!(v["per_command"]["turns"]["protocols"]["MAX"]["CR_pct"]["3s"].as_f64().unwrap(), 100.0);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // no temporary files left behind
    let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().contains(".tmp-")), "{left:?}");
}

/// Runs `eval` on a broken input: must fail, name what it should, and write no output file.
fn expect_failure(scene: &Path, preds: &Path, needles: &[&str]) {
    let out = scene.parent().unwrap().join("never.json");
    let o = bin()
        .args(["eval", "--predictions"])
        .arg(preds)
        .arg("--scene")
        .arg(scene)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected failure; stderr: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "stderr lacks {n:?}:\n{stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!out.exists(), "an output file was written on failure");
}

#[test]
fn cli_eval_rejects_bad_input_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let (scene, preds) = demo_scene(tmp.path());
    let sj = scene.join("scene.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&sj).unwrap()).unwrap();
    let set = |f: &dyn Fn(&mut Value)| {
        let mut d = doc.clone();
        f(&mut d);
        std::fs::write(&sj, serde_json::to_string_pretty(&d).unwrap()).unwrap();
    };
    // missing gt
    set(&|d| {
        d["frames"][1].as_object_mut().unwrap().remove("gt");
    });
    expect_failure(&scene, &preds, &["scene.json", "\"f1\"", "gt"]);
    // wrong array lengths
    set(&|d| {
        d["frames"][1]["gt"]["ego_fut_trajs"].as_array_mut().unwrap().pop();
    });
    expect_failure(&scene, &preds, &["scene.json", "\"f1\"", "ego_fut_trajs", "expected 6"]);
    set(&|d| {
        d["frames"][2]["gt"]["gt_attr_labels"][0].as_array_mut().unwrap().pop();
    });
    expect_failure(&scene, &preds, &["\"f2\"", "gt_attr_labels[0]", "34"]);
    set(&|d| {
        d["frames"][0]["gt"]["ego_fut_masks"] = json!([1, 1, 1, 1, 1, 0.5]);
    });
    expect_failure(&scene, &preds, &["\"f0\"", "ego_fut_masks[5]"]);
    // non-finite numbers (as Python's json.dump writes them)
    set(&|_| {});
    let text = std::fs::read_to_string(&sj).unwrap();
    let nan = text.replacen("1.5,", "NaN,", 1); // the z-size of the first box of f1
    std::fs::write(&sj, &nan).unwrap();
    expect_failure(&scene, &preds, &["scene.json", "\"f1\"", "gt.gt_bboxes_3d[0][5]", "non-finite"]);
    // malformed JSON
    std::fs::write(&sj, &text[..text.len() / 2]).unwrap();
    expect_failure(&scene, &preds, &["scene.json", "malformed JSON"]);
    std::fs::write(&sj, &text).unwrap();
    // a prediction token not in the scene
    let p2 = tmp.path().join("pred2.json");
    write_preds(&p2, &[("f0", straight_gt()), ("f1", straight_gt()), ("f2", straight_gt()), ("zz", straight_gt())]);
    expect_failure(&scene, &p2, &["pred2.json", "\"zz\"", "no frame"]);
    // a frame without prediction
    write_preds(&p2, &[("f0", straight_gt()), ("f1", straight_gt())]);
    expect_failure(&scene, &p2, &["pred2.json", "\"f2\""]);
    // a prediction of the wrong shape, and a non-finite one
    std::fs::write(&p2, r#"{"predictions": {"f0": [[0,1],[0,2]], "f1": [], "f2": []}}"#).unwrap();
    expect_failure(&scene, &p2, &["pred2.json", "\"f0\"", "expected 6"]);
    std::fs::write(&p2, r#"{"predictions": {"f0": [[0,1],[0,2],[0,3],[0,4],[0,5],[Infinity,6]]}}"#).unwrap();
    expect_failure(&scene, &p2, &["pred2.json", "\"f0\"", "[5][0]", "non-finite"]);
    // --weights together with --predictions is refused
    let o = bin()
        .args(["eval", "--weights", "w.safetensors", "--predictions"])
        .arg(&preds)
        .arg("--scene")
        .arg(&scene)
        .output()
        .unwrap();
    assert!(!o.status.success());
}

// ------------------------------------------------------------------------------------------------
// cross-check against tools/metric_reference.py

struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        // splitmix64
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unif(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    fn int(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as i64
    }
    fn chance(&mut self, p: f64) -> bool {
        self.unif(0.0, 1.0) < p
    }
    /// Multiples of 0.25 hit the half-way cases of the rounding and the truncation.
    fn q(&mut self, v: f64) -> f64 {
        (v * 4.0).round() / 4.0
    }
}

fn random_agent(rng: &mut Rng, near: bool) -> Agent {
    let cat = if rng.chance(0.7) {
        rng.int(14, 23)
    } else if rng.chance(0.7) {
        rng.int(2, 8)
    } else {
        rng.int(0, 25)
    };
    let ped = (2..=8).contains(&cat);
    let (mut x, mut y) =
        if near { (rng.unif(-3.0, 3.0), rng.unif(-2.0, 20.0)) } else { (rng.unif(-14.9, 14.9), rng.unif(-29.9, 29.9)) };
    let (mut l, mut w) =
        if ped { (rng.unif(0.3, 1.0), rng.unif(0.3, 1.0)) } else { (rng.unif(3.0, 6.0), rng.unif(1.5, 2.6)) };
    if rng.chance(0.05) {
        l = rng.unif(8.0, 40.0); // buses, trailers, walls
    }
    let mut yaw = rng.unif(-std::f64::consts::PI, std::f64::consts::PI);
    if rng.chance(0.25) {
        x = rng.q(x);
        y = rng.q(y);
        l = rng.q(l).max(0.25);
        w = rng.q(w).max(0.25);
        yaw = -FRAC_PI_2 + [0.0, FRAC_PI_2, std::f64::consts::PI][rng.int(0, 2) as usize];
    }
    let speed = if rng.chance(0.1) { 25.0 } else { rng.unif(0.0, 8.0) };
    let dir = rng.unif(-std::f64::consts::PI, std::f64::consts::PI);
    let mut a = agent(x, y, l, w, yaw, cat);
    for t in 0..STEPS {
        a.fut_offsets[t] =
            [speed * 0.5 * dir.cos() + rng.unif(-0.3, 0.3), speed * 0.5 * dir.sin() + rng.unif(-0.3, 0.3)];
        a.fut_masks[t] = rng.chance(0.85);
        a.fut_yaw_deltas[t] = rng.unif(-0.3, 0.3);
    }
    a
}

fn random_case(rng: &mut Rng, i: usize) -> (Value, Traj) {
    let v = rng.unif(0.0, 15.0);
    let drift = rng.unif(-0.6, 0.6);
    let mut gt: Traj = [[0.0; 2]; STEPS];
    let (mut x, mut y) = (0.0, 0.0);
    for t in 0..STEPS {
        x += drift * (t as f64 + 1.0) * 0.3;
        y += v * 0.5;
        if i % 4 == 0 {
            x = rng.q(x);
            y = rng.q(y);
        }
        gt[t] = [x, y];
    }
    let sigma = if rng.chance(0.15) { 0.0 } else { rng.unif(0.1, 3.0) };
    let mut pred: Traj = std::array::from_fn(|t| {
        let s = sigma * (t as f64 + 1.0) / 3.0;
        [gt[t][0] + rng.unif(-s, s), gt[t][1] + rng.unif(-s, s)]
    });
    if rng.chance(0.05) {
        pred[5] = [rng.unif(-300.0, 300.0), rng.unif(-300.0, 300.0)]; // far outside the grid
    }
    if i % 4 == 1 {
        for p in pred.iter_mut() {
            *p = [rng.q(p[0]), rng.q(p[1])];
        }
    }
    let n = rng.int(0, 25) as usize;
    let mut agents: Vec<Agent> = (0..n)
        .map(|_| {
            let near = rng.chance(0.5);
            random_agent(rng, near)
        })
        .collect();
    if rng.chance(0.3) {
        // an agent on the cell the centre-point test reads for step t (the 24.875 quirk puts it
        // far from the ego: around (x/2 − 37.5, y/2 + 37.5) m)
        let t = rng.int(0, 5) as usize;
        let [x, y] = pred[t];
        let (row, col) = (((24.875 - y) / 0.5).trunc(), ((24.875 + x) / 0.5).trunc());
        let mut a = random_agent(rng, false);
        a.x = (col + 0.5) * 0.5 - 50.0 - a.fut_offsets[..=t].iter().map(|o| o[0]).sum::<f64>();
        a.y = 50.0 - (row + 0.5) * 0.5 - a.fut_offsets[..=t].iter().map(|o| o[1]).sum::<f64>();
        a.fut_masks[t] = true;
        agents.push(a);
    }
    let mut masks = [1u8; STEPS];
    if rng.chance(0.15) {
        masks[rng.int(0, 5) as usize] = 0;
    }
    let valid = match rng.int(0, 3) {
        0 => Some(true),
        1 => Some(rng.chance(0.7)),
        _ => None,
    };
    let cmd = ["straight", "left", "right"][rng.int(0, 2) as usize];
    (frame_json(&format!("tok{i:04}"), cmd, &gt, &agents, valid, masks), pred)
}

fn python3() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn cross_check_against_python_reference_on_random_cases() {
    let py = python3();
    let probe = Proc::new(&py).args(["-c", "import numpy; print(numpy.__version__)"]).output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "the metric cross-check needs {py} with numpy (pip install numpy, see tools/requirements.txt): {}",
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => {
            panic!("the metric cross-check needs {py} with numpy (set PYTHON=... to choose the interpreter): {e}")
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x5EED_2025);
    let mut scenes = vec![];
    let mut preds: Vec<(String, Traj)> = vec![];
    let per_scene = 60;
    for s in 0..4 {
        let mut frames = vec![];
        for i in 0..per_scene {
            let (f, p) = random_case(&mut rng, s * per_scene + i);
            preds.push((f["token"].as_str().unwrap().to_string(), p));
            frames.push(f);
        }
        scenes.push(write_scene(&tmp.path().join(format!("scene{s}")), frames));
    }
    let pred_path = tmp.path().join("pred.json");
    let pr: Vec<(&str, Traj)> = preds.iter().map(|(t, p)| (t.as_str(), *p)).collect();
    write_preds(&pred_path, &pr);

    let rust = ssr_gpu::eval::evaluate_files(&pred_path, &scenes).unwrap();
    let rj = ssr_gpu::eval::to_json(&rust);
    let py_out = tmp.path().join("py.json");
    let mut cmd = Proc::new(&py);
    cmd.arg(Path::new(REPO).join("tools/metric_reference.py")).arg("--predictions").arg(&pred_path);
    for s in &scenes {
        cmd.arg("--scene").arg(s);
    }
    let o = cmd.arg("--out").arg(&py_out).output().unwrap();
    assert!(o.status.success(), "metric_reference.py failed: {}", String::from_utf8_lossy(&o.stderr));
    let pj: Value = serde_json::from_str(&std::fs::read_to_string(&py_out).unwrap()).unwrap();

    assert_eq!(rj["n_samples"], pj["n_samples"]);
    assert_eq!(rj["n_valid"], pj["n_valid"]);
    let (rs, ps) = (rj["per_sample"].as_array().unwrap(), pj["per_sample"].as_array().unwrap());
    assert!(rs.len() >= 200);
    assert_eq!(rs.len(), ps.len());
    let keys: Vec<String> = ssr_gpu::eval::metrics::HORIZONS
        .iter()
        .flat_map(|k| {
            [
                format!("plan_L2_{k}s"),
                format!("plan_obj_box_col_{k}s"),
                format!("plan_obj_col_{k}s"),
                format!("plan_L2_stp3_{k}s"),
                format!("plan_obj_box_col_stp3_{k}s"),
                format!("plan_obj_col_stp3_{k}s"),
            ]
        })
        .collect();
    let mut max_diff = 0.0f64;
    let (mut n_coll, mut n_gt_coll, mut n_ctr) = (0, 0, 0);
    for (r, p) in rs.iter().zip(ps) {
        let tok = r["token"].as_str().unwrap();
        assert_eq!(r["token"], p["token"]);
        assert_eq!(r["valid"], p["valid"], "{tok}");
        for k in &keys {
            let (a, b) = (r[k].as_f64().unwrap(), p[k].as_f64().unwrap());
            max_diff = max_diff.max((a - b).abs());
            assert!((a - b).abs() <= 1e-6, "{tok} {k}: rust {a} python {b}");
        }
        for k in ["gt_coll", "obj_box_coll", "obj_coll", "occupied_cells", "occupied_index_sum"] {
            assert_eq!(r["steps"][k], p["steps"][k], "{tok} steps.{k}");
        }
        for t in 0..STEPS {
            let (a, b) = (r["steps"]["l2"][t].as_f64().unwrap(), p["steps"]["l2"][t].as_f64().unwrap());
            assert!((a - b).abs() <= 1e-6, "{tok} l2[{t}]");
        }
        n_coll += r["steps"]["obj_box_coll"].as_array().unwrap().iter().filter(|v| v.as_i64() == Some(1)).count();
        n_gt_coll += r["steps"]["gt_coll"].as_array().unwrap().iter().filter(|v| v.as_i64() == Some(1)).count();
        n_ctr += r["steps"]["obj_coll"].as_array().unwrap().iter().filter(|v| v.as_i64() == Some(1)).count();
    }
    for proto in ["AVG", "MAX"] {
        for m in ["L2_m", "CR_pct", "CR_centre_pct"] {
            for k in ["1s", "2s", "3s", "avg"] {
                let (a, b) =
                    (rj["protocols"][proto][m][k].as_f64().unwrap(), pj["protocols"][proto][m][k].as_f64().unwrap());
                assert!((a - b).abs() <= 1e-6, "{proto} {m} {k}: rust {a} python {b}");
            }
        }
    }
    for cmdname in ["straight", "left", "right", "turns"] {
        assert_eq!(rj["per_command"][cmdname]["n_valid"], pj["per_command"][cmdname]["n_valid"]);
    }
    // the random cases must exercise the collision paths
    assert!(
        n_coll > 20 && n_gt_coll > 20 && n_ctr > 0,
        "weak cases: {n_coll} box, {n_gt_coll} GT, {n_ctr} centre collisions"
    );
    eprintln!(
        "cross-check: {} samples ({} valid), max |rust − python| over the 18 per-sample keys {max_diff:.3e}; \
         {n_coll} predicted box collisions, {n_gt_coll} GT collisions, {n_ctr} centre-point collisions (steps)",
        rs.len(),
        rj["n_valid"]
    );
}
