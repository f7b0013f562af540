//! Host-side per-frame geometry of the BEV encoder (bev-encoder.md §6, §7): the float64
//! ego-motion shift, the 2-D reference points of TSA (with the kept in-place shift bug: both
//! queue slots are shifted), and `point_sampling` in **float32** exactly as the reference does it
//! (§7.3, trap 29): f32 multiply-then-add for X/Y/Z, lidar2img cast to f32, f32 4×4 product,
//! f32 divisions, strict inequalities. From it: `reference_points_cam`, `bev_mask`, `hit` and
//! `count` (§7.4).
//!
//! Layouts (row-major, batch dropped):
//! * `reference_points_cam` [6, 10000, 4, 2] (cam, query, anchor, (u/640, v/384)), unclamped
//! * `bev_mask` [6, 10000, 4] (bool)
//! * `hit` [6, 10000] as f32 0/1, `count` [10000] as f32 max(1, Σ_c hit), `hit_count` unclamped
//! * `hybrid_ref_2d` [2, 10000, 2] (slot, query, (x, y))

/// BEV grid (bev_h × bev_w).
pub const BEV_H: usize = 100;
pub const BEV_W: usize = 100;
pub const NUM_QUERIES: usize = BEV_H * BEV_W;
pub const NUM_CAMS: usize = 6;
/// Z anchors per pillar.
pub const NUM_ANCHORS: usize = 4;
/// point_cloud_range.
pub const PC_RANGE: [f32; 6] = [-15.0, -30.0, -2.0, 15.0, 30.0, 2.0];
/// Padded input image (img_shape[0]): height, width.
pub const IMG_PAD_H: usize = 384;
pub const IMG_PAD_W: usize = 640;
const POINT_EPS: f32 = 1e-5;

/// §6: `shift` = f32 [shift_x, shift_y] from the **modified** can_bus, computed in f64.
/// shift_x = ℓ·sin(θ)/0.3/100, shift_y = ℓ·cos(θ)/0.6/100, θ = cb[16]·180/π − atan2(Δy, Δx)·180/π.
pub fn compute_shift(can_bus: &[f64; 18]) -> [f32; 2] {
    let pc: Vec<f64> = PC_RANGE.iter().map(|&v| v as f64).collect();
    let real_w = pc[3] - pc[0];
    let real_h = pc[4] - pc[1];
    let grid_length_y = real_h / BEV_H as f64;
    let grid_length_x = real_w / BEV_W as f64;
    let (dx, dy) = (can_bus[0], can_bus[1]);
    let ego_angle = can_bus[16] / std::f64::consts::PI * 180.0;
    let translation_length = (dx * dx + dy * dy).sqrt();
    let translation_angle = dy.atan2(dx) / std::f64::consts::PI * 180.0;
    let bev_angle = ego_angle - translation_angle;
    let shift_y = translation_length * (bev_angle / 180.0 * std::f64::consts::PI).cos() / grid_length_y / BEV_H as f64;
    let shift_x = translation_length * (bev_angle / 180.0 * std::f64::consts::PI).sin() / grid_length_x / BEV_W as f64;
    [shift_x as f32, shift_y as f32]
}

/// §7.1: ref_2d [10000, 2] (x, y) = ((j + 0.5)/100, (i + 0.5)/100) in f32, q = i·100 + j.
pub fn ref_2d() -> Vec<f32> {
    let mut r = Vec::with_capacity(NUM_QUERIES * 2);
    for i in 0..BEV_H {
        for j in 0..BEV_W {
            r.push((j as f32 + 0.5) / BEV_W as f32);
            r.push((i as f32 + 0.5) / BEV_H as f32);
        }
    }
    r
}

/// §7.1 `hybird_ref_2d` [2, 10000, 2]: both slots = ref_2d + shift (f32 add), with or without
/// history (the in-place aliasing bug is reproduced).
pub fn hybrid_ref_2d(shift: [f32; 2]) -> Vec<f32> {
    let one: Vec<f32> = ref_2d().chunks(2).flat_map(|p| [p[0] + shift[0], p[1] + shift[1]]).collect();
    let mut r = one.clone();
    r.extend_from_slice(&one);
    r
}

/// The f32 copy of the modified can_bus that the CAN-bus MLP reads (§5).
pub fn can_bus_f32(can_bus: &[f64; 18]) -> [f32; 18] {
    let mut o = [0f32; 18];
    for (d, s) in o.iter_mut().zip(can_bus) {
        *d = *s as f32;
    }
    o
}

/// Result of [`point_sampling`].
#[derive(Clone, Debug)]
pub struct CameraGeometry {
    /// [6, 10000, 4, 2] (u_n, v_n), unclamped.
    pub reference_points_cam: Vec<f32>,
    /// [6, 10000, 4].
    pub bev_mask: Vec<bool>,
    /// [6, 10000]: 1.0 where any anchor of the query is valid in the camera, else 0.0.
    pub hit: Vec<f32>,
    /// [10000]: max(1, Σ_c hit) as f32.
    pub count: Vec<f32>,
    /// [10000]: Σ_c hit, unclamped (the golden's `hit_count`).
    pub hit_count: Vec<u32>,
}

/// §7.2–§7.4 in f32. `lidar2img` per camera row-major 4×4 (f64, S = diag(0.4, 0.4, 1, 1)
/// included); `img_h`/`img_w` the padded image size (384, 640).
pub fn point_sampling(lidar2img: &[[f64; 16]; NUM_CAMS], img_h: usize, img_w: usize) -> CameraGeometry {
    let pc = PC_RANGE;
    let z_range = pc[5] - pc[2];
    // linspace(0.5, Z - 0.5, 4) / Z in f32: 0.125, 0.375, 0.625, 0.875 (exact).
    let zs: [f32; NUM_ANCHORS] = std::array::from_fn(|d| {
        let v = 0.5f64 + d as f64 * ((z_range as f64 - 0.5) - 0.5) / (NUM_ANCHORS as f64 - 1.0);
        (v as f32) / z_range
    });
    let (iw, ih) = (img_w as f32, img_h as f32);
    let mut rpc = vec![0f32; NUM_CAMS * NUM_QUERIES * NUM_ANCHORS * 2];
    let mut mask = vec![false; NUM_CAMS * NUM_QUERIES * NUM_ANCHORS];
    let mut hit = vec![0f32; NUM_CAMS * NUM_QUERIES];
    let mut hit_count = vec![0u32; NUM_QUERIES];
    for (c, l64) in lidar2img.iter().enumerate() {
        let l: [f32; 16] = std::array::from_fn(|k| l64[k] as f32);
        for i in 0..BEV_H {
            let yn = (i as f32 + 0.5) / BEV_H as f32;
            let y = yn * (pc[4] - pc[1]) + pc[1];
            for j in 0..BEV_W {
                let xn = (j as f32 + 0.5) / BEV_W as f32;
                let x = xn * (pc[3] - pc[0]) + pc[0];
                let q = i * BEV_W + j;
                let mut any = false;
                for (d, &zn) in zs.iter().enumerate() {
                    let z = zn * z_range + pc[2];
                    // f32 row · [x, y, z, 1], summed left to right.
                    let a = l[0] * x + l[1] * y + l[2] * z + l[3];
                    let b = l[4] * x + l[5] * y + l[6] * z + l[7];
                    let e = l[8] * x + l[9] * y + l[10] * z + l[11];
                    let valid0 = e > POINT_EPS;
                    let den = e.max(POINT_EPS);
                    let u = a / den / iw;
                    let v = b / den / ih;
                    let m = valid0 && v > 0.0 && v < 1.0 && u < 1.0 && u > 0.0;
                    let k = (c * NUM_QUERIES + q) * NUM_ANCHORS + d;
                    rpc[2 * k] = u;
                    rpc[2 * k + 1] = v;
                    mask[k] = m;
                    any |= m;
                }
                if any {
                    hit[c * NUM_QUERIES + q] = 1.0;
                    hit_count[q] += 1;
                }
            }
        }
    }
    let count = hit_count.iter().map(|&n| n.max(1) as f32).collect();
    CameraGeometry { reference_points_cam: rpc, bev_mask: mask, hit, count, hit_count }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_zero_without_motion() {
        let mut cb = [0f64; 18];
        cb[16] = 1.3;
        assert_eq!(compute_shift(&cb), [0.0, 0.0]);
    }

    #[test]
    fn shift_hand_computation() {
        // Δ = (3, 4): ℓ = 5, atan2(4, 3) = 53.130102354°; yaw 90° → θ = 36.869897646°.
        // shift_x = 5·sin θ / 0.3 / 100 = 5·0.6/30 = 0.1; shift_y = 5·cos θ / 0.6 / 100 = 5·0.8/60.
        let mut cb = [0f64; 18];
        cb[0] = 3.0;
        cb[1] = 4.0;
        cb[16] = std::f64::consts::FRAC_PI_2;
        let s = compute_shift(&cb);
        assert!((s[0] as f64 - 0.1).abs() < 1e-7, "{s:?}");
        assert!((s[1] as f64 - 4.0 / 60.0).abs() < 1e-7, "{s:?}");
        // Pure forward motion along the heading (yaw = atan2): θ = 0 → only shift_y.
        let mut cb = [0f64; 18];
        cb[0] = 0.0;
        cb[1] = 2.6;
        cb[16] = std::f64::consts::FRAC_PI_2;
        let s = compute_shift(&cb);
        assert!(s[0].abs() < 1e-9 && (s[1] as f64 - 2.6 / 60.0).abs() < 1e-7, "{s:?}");
    }

    #[test]
    fn ref_points_layout() {
        let r = ref_2d();
        assert_eq!(r.len(), 20000);
        // q = 1: (j, i) = (1, 0); q = 100: (0, 1).
        assert_eq!((r[2], r[3]), (0.015, 0.005));
        assert_eq!((r[200], r[201]), (0.005, 0.015));
        let h = hybrid_ref_2d([0.25, -0.5]);
        assert_eq!(h.len(), 40000);
        assert_eq!((h[0], h[1]), (0.005 + 0.25, 0.005 - 0.5));
        assert_eq!(&h[..20000], &h[20000..]);
    }

    #[test]
    fn point_sampling_simple_camera() {
        // A camera looking along +y with identity-like intrinsics: u·d = x·f + cx·d, d = y.
        let f = 100.0;
        let (cx, cy) = (320.0, 192.0);
        // rows: a = f·x + cx·y, b = −f·z + cy·y, e = y
        let m = [f, cx, 0.0, 0.0, 0.0, cy, -f, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let g = point_sampling(&[m; 6], 384, 640);
        // Rear rows (y < 0) are behind the camera: never hit.
        assert!(g.hit[..50 * 100].iter().all(|&h| h == 0.0));
        // Query (i = 99, j = 50): x = 0.15, y = 29.7: u = (15 + 320·29.7)/29.7, in the image.
        let q = 99 * 100 + 50;
        assert_eq!(g.hit[q], 1.0);
        assert_eq!(g.hit_count[q], 6);
        assert_eq!(g.count[q], 6.0);
        assert_eq!(g.count[0], 1.0);
        let k = q * 4;
        let u = g.reference_points_cam[2 * k];
        let want = ((f as f32 * 0.15f32 + cx as f32 * 29.7f32) / 29.7f32) / 640.0;
        assert!((u - want).abs() < 1e-6, "{u} vs {want}");
        // Behind the camera the division is by eps: huge, unclamped, still stored.
        let kb = 0;
        assert!(g.reference_points_cam[2 * kb].abs() > 1e5);
        assert!(!g.bev_mask[kb]);
    }
}
