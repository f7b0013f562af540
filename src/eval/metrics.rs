//! Per-sample planning metrics and their aggregation (ssr-head.md §6.2, §6.4, §6.5), with the
//! original's quirks kept on purpose (trap 20):
//!
//! * ego box: the fixed 32-cell footprint rr ∈ 97..=104 × cc ∈ 98..=101, no heading rotation;
//!   cell indices truncated toward zero, then **clipped** to [0, 199] before the (then always
//!   true) in-bounds mask, so a plan that leaves the grid tests the border cells;
//! * centre point: `trunc((24.875 − y)/0.5)`, `trunc((24.875 + x)/0.5)` — the −bx/2 = 24.875
//!   offset inherited from STP3/VAD —, bounds-checked after the truncation;
//! * a step where the GT trajectory itself collides counts 0 for the prediction but stays in the
//!   denominator;
//! * MAX ("stp3", UniAD-style) = the value at the last step of the horizon, not a max;
//! * only samples with `fut_valid_flag` enter the averages; collision rates are reported ×100.

use super::occupancy::{Occupancy, GRID};
use super::scene_gt::STEPS;

/// Horizons in seconds; horizon k uses the first n = 2k steps.
pub const HORIZONS: [usize; 3] = [1, 2, 3];
/// Ego footprint rows (offsets added to 200 − 2y).
pub const EGO_RR: std::ops::RangeInclusive<i64> = 97..=104;
/// Ego footprint columns (offsets added to 2x).
pub const EGO_CC: std::ops::RangeInclusive<i64> = 98..=101;

/// The 32 (rr, cc) cells of the ego box (4.084 m × 1.85 m, centre 0.5 m forward), as the
/// original's skimage `polygon` rasterised them once: rows 96.416…104.584 → 97..=104,
/// cols 97.65…101.35 → 98..=101.
pub fn ego_footprint() -> Vec<(i64, i64)> {
    EGO_RR.flat_map(|r| EGO_CC.map(move |c| (r, c))).collect()
}

/// Converts a finite float to an index by truncation toward zero, then clips it to the grid.
#[inline]
fn trunc_clip(v: f64) -> usize {
    v.trunc().clamp(0.0, (GRID - 1) as f64) as usize
}

/// `box_coll(traj)`: for each step, does any footprint cell hit the occupancy of that step?
pub fn box_coll(traj: &[[f64; 2]; STEPS], occ: &Occupancy) -> [bool; STEPS] {
    let mut out = [false; STEPS];
    for t in 0..STEPS {
        let [x, y] = traj[t];
        'cells: for rr in EGO_RR {
            for cc in EGO_CC {
                let r = trunc_clip(200.0 - (2.0 * y + rr as f64));
                let c = trunc_clip(2.0 * x + cc as f64);
                if occ.at(t, r, c) {
                    out[t] = true;
                    break 'cells;
                }
            }
        }
    }
    out
}

/// Centre-point test (before the GT mask): the cell `trunc((24.875 − y)/0.5)`,
/// `trunc((24.875 + x)/0.5)` if it lies in the grid.
pub fn centre_coll(traj: &[[f64; 2]; STEPS], occ: &Occupancy) -> [bool; STEPS] {
    let mut out = [false; STEPS];
    for t in 0..STEPS {
        let [x, y] = traj[t];
        let row = ((24.875 - y) / 0.5).trunc();
        let col = ((24.875 + x) / 0.5).trunc();
        let inside = (0.0..GRID as f64).contains(&row) && (0.0..GRID as f64).contains(&col);
        out[t] = inside && occ.at(t, row as usize, col as usize);
    }
    out
}

/// The 18 per-sample values of `compute_planner_metric_stp3`, one per (quantity, protocol, horizon).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HorizonValues {
    /// AVG: mean L2 over the first n steps; MAX: L2 at step n−1 (metres).
    pub l2: f64,
    /// Box collision (0..1): AVG mean over t < n of `obj_box_coll`; MAX `obj_box_coll[n−1]`.
    pub box_col: f64,
    /// Centre-point collision (0..1), same protocols.
    pub centre_col: f64,
}

/// Everything computed for one sample.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleMetrics {
    pub l2: [f64; STEPS],
    pub gt_coll: [bool; STEPS],
    pub obj_box_coll: [bool; STEPS],
    pub obj_coll: [bool; STEPS],
    /// Indexed by horizon (1 s, 2 s, 3 s).
    pub avg: [HorizonValues; 3],
    pub max: [HorizonValues; 3],
}

impl SampleMetrics {
    /// `(key, value)` with the original's key names (`plan_L2_1s`, `plan_obj_box_col_stp3_3s`, …);
    /// collisions as fractions, not percent.
    pub fn original_keys(&self) -> Vec<(String, f64)> {
        let mut out = Vec::with_capacity(18);
        for (hi, k) in HORIZONS.iter().enumerate() {
            out.push((format!("plan_L2_{k}s"), self.avg[hi].l2));
            out.push((format!("plan_obj_box_col_{k}s"), self.avg[hi].box_col));
            out.push((format!("plan_obj_col_{k}s"), self.avg[hi].centre_col));
            out.push((format!("plan_L2_stp3_{k}s"), self.max[hi].l2));
            out.push((format!("plan_obj_box_col_stp3_{k}s"), self.max[hi].box_col));
            out.push((format!("plan_obj_col_stp3_{k}s"), self.max[hi].centre_col));
        }
        out
    }
}

fn b2f(b: bool) -> f64 {
    if b {
        1.0
    } else {
        0.0
    }
}

/// Metrics of one sample: `pred` and `gt` are positions (cumulative), same frame.
pub fn sample_metrics(pred: &[[f64; 2]; STEPS], gt: &[[f64; 2]; STEPS], occ: &Occupancy) -> SampleMetrics {
    let mut l2 = [0.0; STEPS];
    for t in 0..STEPS {
        let dx = pred[t][0] - gt[t][0];
        let dy = pred[t][1] - gt[t][1];
        l2[t] = (dx * dx + dy * dy).sqrt();
    }
    let gt_coll = box_coll(gt, occ);
    let pb = box_coll(pred, occ);
    let pc = centre_coll(pred, occ);
    let mut obj_box_coll = [false; STEPS];
    let mut obj_coll = [false; STEPS];
    for t in 0..STEPS {
        obj_box_coll[t] = pb[t] && !gt_coll[t];
        obj_coll[t] = pc[t] && !gt_coll[t];
    }
    let mut avg = [HorizonValues::default(); 3];
    let mut max = [HorizonValues::default(); 3];
    for (hi, k) in HORIZONS.iter().enumerate() {
        let n = 2 * k;
        let nf = n as f64;
        avg[hi] = HorizonValues {
            l2: l2[..n].iter().sum::<f64>() / nf,
            box_col: obj_box_coll[..n].iter().map(|&b| b2f(b)).sum::<f64>() / nf,
            centre_col: obj_coll[..n].iter().map(|&b| b2f(b)).sum::<f64>() / nf,
        };
        max[hi] = HorizonValues { l2: l2[n - 1], box_col: b2f(obj_box_coll[n - 1]), centre_col: b2f(obj_coll[n - 1]) };
    }
    SampleMetrics { l2, gt_coll, obj_box_coll, obj_coll, avg, max }
}

/// Dataset-level values of one protocol: per horizon and the mean of the three ("avg").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProtocolSummary {
    /// L2 in metres, [1 s, 2 s, 3 s].
    pub l2_m: [f64; 3],
    /// Box collision rate in percent.
    pub cr_pct: [f64; 3],
    /// Centre-point collision rate in percent.
    pub cr_centre_pct: [f64; 3],
}

fn mean3(v: &[f64; 3]) -> f64 {
    (v[0] + v[1] + v[2]) / 3.0
}

impl ProtocolSummary {
    pub fn l2_avg(&self) -> f64 {
        mean3(&self.l2_m)
    }
    pub fn cr_avg(&self) -> f64 {
        mean3(&self.cr_pct)
    }
    pub fn cr_centre_avg(&self) -> f64 {
        mean3(&self.cr_centre_pct)
    }
}

/// Both protocols over a set of (valid) samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub avg: ProtocolSummary,
    pub max: ProtocolSummary,
}

/// Dataset `evaluate`: the sum of each key over the given samples divided by their count;
/// collision rates ×100. `None` for an empty set.
pub fn aggregate<'a>(samples: impl IntoIterator<Item = &'a SampleMetrics>) -> Option<Summary> {
    let mut n = 0usize;
    let mut acc = [[HorizonValues::default(); 3]; 2];
    for s in samples {
        n += 1;
        for (p, vals) in [&s.avg, &s.max].into_iter().enumerate() {
            for hi in 0..3 {
                acc[p][hi].l2 += vals[hi].l2;
                acc[p][hi].box_col += vals[hi].box_col;
                acc[p][hi].centre_col += vals[hi].centre_col;
            }
        }
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let summ = |a: &[HorizonValues; 3]| ProtocolSummary {
        l2_m: [0, 1, 2].map(|h| a[h].l2 / nf),
        cr_pct: [0, 1, 2].map(|h| a[h].box_col / nf * 100.0),
        cr_centre_pct: [0, 1, 2].map(|h| a[h].centre_col / nf * 100.0),
    };
    Some(Summary { n, avg: summ(&acc[0]), max: summ(&acc[1]) })
}
