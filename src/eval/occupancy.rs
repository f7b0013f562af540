//! The GT occupancy grid of the metric (ssr-head.md §6.3) and the polygon rasteriser it needs.
//!
//! The rasteriser reproduces the cells that OpenCV 4.7's `cv2.fillPoly(img, [pts], 1)` sets
//! (default 8-connected line type, no sub-pixel shift). Written from these rules:
//!
//! * **Outline.** Every edge (the closing one included, last vertex → first) is drawn as an
//!   8-connected Bresenham line walked left to right, error term starting at `major − 2·minor`,
//!   a diagonal step whenever the error is negative. An edge with an endpoint outside the image
//!   is first clipped (Cohen–Sutherland, y borders first, then x, integer quotients truncated
//!   toward zero); an edge entirely outside draws nothing.
//! * **Interior.** Each non-horizontal edge with top vertex (x₀, y₀) and bottom vertex (x₁, y₁)
//!   is active on the rows y₀ ≤ y < y₁ (the bottom row belongs to the outline only), at the
//!   16.16 fixed-point abscissa `X(y) = (x₀ << 16) + (y − y₀)·dx`, with
//!   `dx = trunc(((x₁ − x₀) << 16) / (y₁ − y₀))` (the slope is truncated once, not re-rounded per
//!   row). On each row the active abscissas are sorted and paired (even–odd rule); the pair
//!   a ≤ b fills the columns `ceil(a / 2¹⁶) ..= floor(b / 2¹⁶)`, clipped to the image. Fewer
//!   than two non-horizontal edges, or a polygon whose bounding box misses the image, fill no
//!   interior.
//!
//! Later OpenCV versions changed the clipped-edge and border handling; the metric follows 4.7.
//! `tests/golden/eval/fillpoly_cv47.json` holds 300 polygons rasterised by the real OpenCV 4.7.0
//! (tools/make_fillpoly_fixture.py); tests/eval_metrics.rs checks this code against it.

use super::scene_gt::{Agent, STEPS};

/// Cells per side of the BEV grid (0.5 m cells, x, y ∈ [−50, 50]).
pub const GRID: usize = 200;
/// Category indices drawn into the vehicle grid.
pub const VEHICLE_CATEGORIES: std::ops::RangeInclusive<i64> = 14..=23;
/// Category indices drawn into the pedestrian grid.
pub const HUMAN_CATEGORIES: std::ops::RangeInclusive<i64> = 2..=8;

const XY_SHIFT: u32 = 16;
const XY_ONE: i128 = 1 << XY_SHIFT;

/// A row-major `h × w` 0/1 image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mask {
    pub h: usize,
    pub w: usize,
    pub cells: Vec<u8>,
}

impl Mask {
    pub fn new(h: usize, w: usize) -> Mask {
        Mask { h, w, cells: vec![0; h * w] }
    }
    #[inline]
    pub fn get(&self, row: usize, col: usize) -> bool {
        self.cells[row * self.w + col] != 0
    }
    #[inline]
    fn set_checked(&mut self, x: i128, y: i128) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.cells[y as usize * self.w + x as usize] = 1;
        }
    }
    pub fn count(&self) -> usize {
        self.cells.iter().filter(|&&c| c != 0).count()
    }
    /// The set cells as (row, col), row-major order.
    pub fn cells_rc(&self) -> Vec<(usize, usize)> {
        (0..self.h * self.w).filter(|&i| self.cells[i] != 0).map(|i| (i / self.w, i % self.w)).collect()
    }
    /// Sum of the flat indices of the set cells (a cheap fingerprint for cross-checks).
    pub fn index_sum(&self) -> u64 {
        (0..self.cells.len()).filter(|&i| self.cells[i] != 0).map(|i| i as u64).sum()
    }
    /// Cell-wise OR.
    pub fn or_assign(&mut self, other: &Mask) {
        for (a, b) in self.cells.iter_mut().zip(&other.cells) {
            *a |= *b;
        }
    }
}

/// C/C++ integer division (truncation toward zero) — what Rust's `/` does on integers.
#[inline]
fn cdiv(a: i128, b: i128) -> i128 {
    a / b
}

/// Clips the segment to `[0, w−1] × [0, h−1]` with OpenCV's integer Cohen–Sutherland steps.
/// `None` when nothing of it is left.
pub fn clip_segment(w: i128, h: i128, p1: (i128, i128), p2: (i128, i128)) -> Option<((i128, i128), (i128, i128))> {
    let (right, bottom) = (w - 1, h - 1);
    let (mut x1, mut y1) = p1;
    let (mut x2, mut y2) = p2;
    let code = |x: i128, y: i128| -> u32 {
        (x < 0) as u32 + (x > right) as u32 * 2 + (y < 0) as u32 * 4 + (y > bottom) as u32 * 8
    };
    let xcode = |x: i128| -> u32 { (x < 0) as u32 + (x > right) as u32 * 2 };
    let mut c1 = code(x1, y1);
    let mut c2 = code(x2, y2);
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 12 != 0 {
            let a = if c1 < 8 { 0 } else { bottom };
            x1 += cdiv((a - y1) * (x2 - x1), y2 - y1);
            y1 = a;
            c1 = xcode(x1);
        }
        if c2 & 12 != 0 {
            let a = if c2 < 8 { 0 } else { bottom };
            x2 += cdiv((a - y2) * (x2 - x1), y2 - y1);
            y2 = a;
            c2 = xcode(x2);
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let a = if c1 == 1 { 0 } else { right };
                y1 += cdiv((a - x1) * (y2 - y1), x2 - x1);
                x1 = a;
                c1 = 0;
            }
            if c2 != 0 {
                let a = if c2 == 1 { 0 } else { right };
                y2 += cdiv((a - x2) * (y2 - y1), x2 - x1);
                x2 = a;
                c2 = 0;
            }
        }
    }
    if (c1 | c2) != 0 {
        None
    } else {
        Some(((x1, y1), (x2, y2)))
    }
}

/// 8-connected line from `p` to `q` (points are (col, row)), clipped to the image.
pub fn draw_line(m: &mut Mask, p: (i64, i64), q: (i64, i64)) {
    let (w, h) = (m.w as i128, m.h as i128);
    let (mut a, mut b) = ((p.0 as i128, p.1 as i128), (q.0 as i128, q.1 as i128));
    let inside = |pt: (i128, i128)| pt.0 >= 0 && pt.0 < w && pt.1 >= 0 && pt.1 < h;
    if !(inside(a) && inside(b)) {
        match clip_segment(w, h, a, b) {
            Some((c, d)) => {
                a = c;
                b = d;
            }
            None => return,
        }
    }
    if b.0 < a.0 {
        std::mem::swap(&mut a, &mut b);
    }
    let ddx = b.0 - a.0;
    let ddy = b.1 - a.1;
    let sy: i128 = if ddy >= 0 { 1 } else { -1 };
    let ddy = ddy.abs();
    // (major, minor) lengths and the unit steps along them
    let (major, minor, step_major, step_minor) =
        if ddy > ddx { (ddy, ddx, (0, sy), (1, 0)) } else { (ddx, ddy, (1, 0), (0, sy)) };
    let mut err = major - 2 * minor;
    let (mut x, mut y) = a;
    for _ in 0..=major {
        m.set_checked(x, y);
        let diag = err < 0;
        err += -2 * minor + if diag { 2 * major } else { 0 };
        x += step_major.0 + if diag { step_minor.0 } else { 0 };
        y += step_major.1 + if diag { step_minor.1 } else { 0 };
    }
}

/// `cv2.fillPoly(mask, [pts], 1)` for one polygon of (col, row) vertices: outline plus interior.
pub fn fill_poly(m: &mut Mask, pts: &[(i64, i64)]) {
    let (w, h) = (m.w as i128, m.h as i128);
    let n = pts.len();
    if n == 0 {
        return;
    }
    // (y_top, y_bottom, x_top in 16.16, dx in 16.16)
    let mut edges: Vec<(i128, i128, i128, i128)> = Vec::with_capacity(n);
    for i in 0..n {
        let p0 = pts[(i + n - 1) % n];
        let p1 = pts[i];
        draw_line(m, p0, p1);
        let (x0, y0, x1, y1) = (p0.0 as i128, p0.1 as i128, p1.0 as i128, p1.1 as i128);
        if y0 == y1 {
            continue;
        }
        let dx = cdiv((x1 - x0) << XY_SHIFT, y1 - y0);
        if y0 < y1 {
            edges.push((y0, y1, x0 << XY_SHIFT, dx));
        } else {
            edges.push((y1, y0, x1 << XY_SHIFT, dx));
        }
    }
    if edges.len() < 2 {
        return;
    }
    let y_min = edges.iter().map(|e| e.0).min().unwrap();
    let y_max = edges.iter().map(|e| e.1).max().unwrap();
    let mut x_min = i128::MAX;
    let mut x_max = i128::MIN;
    for e in &edges {
        let end = e.2 + (e.1 - e.0) * e.3;
        x_min = x_min.min(e.2).min(end);
        x_max = x_max.max(e.2).max(end);
    }
    if y_max < 0 || y_min >= h || x_max < 0 || x_min >= (w << XY_SHIFT) {
        return;
    }
    let mut active: Vec<i128> = Vec::with_capacity(edges.len());
    for y in y_min.max(0)..y_max.min(h) {
        active.clear();
        active.extend(edges.iter().filter(|e| e.0 <= y && y < e.1).map(|e| e.2 + (y - e.0) * e.3));
        active.sort_unstable();
        for pair in active.chunks_exact(2) {
            let c0 = (pair[0] + XY_ONE - 1) >> XY_SHIFT;
            let c1 = pair[1] >> XY_SHIFT;
            if c0 < w && c1 >= 0 {
                let (c0, c1) = (c0.max(0) as usize, c1.min(w - 1) as usize);
                let row = y as usize * m.w;
                if c0 <= c1 {
                    m.cells[row + c0..=row + c1].fill(1);
                }
            }
        }
    }
}

/// Metres → (col, row) of the grid: `((x, −y) − bx + dx/2) / dx` with bx = −49.75, dx = 0.5,
/// rounded half to even (`np.round`), then int32.
pub fn to_pixel(x: f64, y: f64) -> (i64, i64) {
    let col = (((x + 49.75) + 0.25) / 0.5).round_ties_even();
    let row = (((-y + 49.75) + 0.25) / 0.5).round_ties_even();
    (col as i32 as i64, row as i32 as i64)
}

/// The four box corners of an agent at step `t` as grid vertices, in the order (+l/2, +w/2),
/// (−l/2, +w/2), (−l/2, −w/2), (+l/2, −w/2), rotated counter-clockwise by `yaw`.
pub fn agent_polygon(px: f64, py: f64, yaw: f64, l: f64, w: f64) -> [(i64, i64); 4] {
    let (s, c) = (yaw.sin(), yaw.cos());
    let corners = [(l / 2.0, w / 2.0), (-l / 2.0, w / 2.0), (-l / 2.0, -w / 2.0), (l / 2.0, -w / 2.0)];
    corners.map(|(ax, ay)| {
        let x = px + (ax * c - ay * s);
        let y = py + (ax * s + ay * c);
        to_pixel(x, y)
    })
}

/// Future occupancy of the GT agents: one 200 × 200 grid per step, vehicles OR pedestrians.
#[derive(Clone, Debug)]
pub struct Occupancy {
    pub steps: Vec<Mask>,
}

impl Occupancy {
    #[inline]
    pub fn at(&self, t: usize, row: usize, col: usize) -> bool {
        self.steps[t].get(row, col)
    }
}

/// `PlanningMetric.get_label` (ssr-head.md §6.3): for every agent and every future step whose
/// mask is 1, the box at the centre + cumulative offsets, yaw θ₀ + cumulative yaw deltas with
/// θ₀ = −(box yaw + π/2), filled into the vehicle grid (categories 14–23) or the pedestrian grid
/// (2–8); other categories are ignored. Masked steps still advance the cumulative sums.
pub fn occupancy(agents: &[Agent]) -> Occupancy {
    let mut veh: Vec<Mask> = (0..STEPS).map(|_| Mask::new(GRID, GRID)).collect();
    let mut ped = veh.clone();
    for a in agents {
        let target = if VEHICLE_CATEGORIES.contains(&a.category) {
            &mut veh
        } else if HUMAN_CATEGORIES.contains(&a.category) {
            &mut ped
        } else {
            continue;
        };
        let (mut px, mut py) = (a.x, a.y);
        let mut yaw = -(a.yaw + std::f64::consts::FRAC_PI_2);
        for t in 0..STEPS {
            px += a.fut_offsets[t][0];
            py += a.fut_offsets[t][1];
            yaw += a.fut_yaw_deltas[t];
            if !a.fut_masks[t] {
                continue;
            }
            fill_poly(&mut target[t], &agent_polygon(px, py, yaw, a.l, a.w));
        }
    }
    for (v, p) in veh.iter_mut().zip(&ped) {
        v.or_assign(p);
    }
    Occupancy { steps: veh }
}
