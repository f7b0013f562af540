//! The plan in a camera image: the geometry (LiDAR ground points through `lidar2img`, segments
//! clipped at a near plane in front of the camera and then to the image) is ours; the strokes
//! are plotters'.

use image::RgbImage;
use plotters::prelude::*;

use super::{plot_err, SELECTED};
use crate::error::{Error, Result};
use crate::io::scene::Mat4;

/// Points closer to the camera plane than this (m) are not drawn; segments are cut there.
pub const NEAR_M: f64 = 0.3;

/// Clip the segment to the rectangle [xmin, xmax] × [ymin, ymax] (Liang–Barsky).
pub fn clip_segment(
    p0: (f64, f64),
    p1: (f64, f64),
    xmin: f64,
    ymin: f64,
    xmax: f64,
    ymax: f64,
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (p1.0 - p0.0, p1.1 - p0.1);
    let (mut t0, mut t1) = (0f64, 1f64);
    for (p, q) in [(-dx, p0.0 - xmin), (dx, xmax - p0.0), (-dy, p0.1 - ymin), (dy, ymax - p0.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    Some(((p0.0 + t0 * dx, p0.1 + t0 * dy), (p0.0 + t1 * dx, p0.1 + t1 * dy)))
}

/// `lidar2img` for the same camera with the image scaled by (sx, sy): rows 0 and 1 scaled.
pub fn scale_lidar2img(l2i: &Mat4, sx: f64, sy: f64) -> Mat4 {
    let mut m = *l2i;
    m[0].iter_mut().for_each(|v| *v *= sx);
    m[1].iter_mut().for_each(|v| *v *= sy);
    m
}

fn row(l2i: &Mat4, r: usize, p: &[f64; 3]) -> f64 {
    l2i[r][0] * p[0] + l2i[r][1] * p[1] + l2i[r][2] * p[2] + l2i[r][3]
}

/// An image point (pixels) and a segment between two.
pub type Px = (f64, f64);
pub type Segment = (Px, Px);

/// The image-pixel segments and waypoints of a trajectory (cumulative positions [6][2], LiDAR
/// frame, from the origin) at height `ground_z`: what [`camera_overlay`] draws.
pub fn projected_plan(l2i: &Mat4, trajectory: &[f32], ground_z: f64) -> (Vec<Segment>, Vec<Px>) {
    let pts: Vec<[f64; 3]> = std::iter::once([0.0, 0.0, ground_z])
        .chain(trajectory.chunks_exact(2).map(|c| [c[0] as f64, c[1] as f64, ground_z]))
        .collect();
    let proj = |p: &[f64; 3]| {
        let d = row(l2i, 2, p);
        (row(l2i, 0, p) / d, row(l2i, 1, p) / d)
    };
    let mut segments = Vec::new();
    for w in pts.windows(2) {
        let (mut a, mut b) = (w[0], w[1]);
        let (da, db) = (row(l2i, 2, &a), row(l2i, 2, &b));
        if da < NEAR_M && db < NEAR_M {
            continue; // behind the camera
        }
        if da < NEAR_M || db < NEAR_M {
            let t = (NEAR_M - da) / (db - da);
            let c = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
            if da < NEAR_M {
                a = c;
            } else {
                b = c;
            }
        }
        segments.push((proj(&a), proj(&b)));
    }
    let waypoints = pts[1..].iter().filter(|p| row(l2i, 2, p) >= NEAR_M).map(proj).collect();
    (segments, waypoints)
}

/// `image` with the trajectory (cumulative positions [6][2], LiDAR frame) drawn at z =
/// `ground_z` through `lidar2img` (which must map to the pixels of `image`).
pub fn camera_overlay(image: &RgbImage, lidar2img: &Mat4, trajectory: &[f32], ground_z: f64) -> Result<RgbImage> {
    let mut img = image.clone();
    draw_plan_on(&mut img, lidar2img, trajectory, ground_z)?;
    Ok(img)
}

/// [`camera_overlay`] in place.
pub fn draw_plan_on(img: &mut RgbImage, lidar2img: &Mat4, trajectory: &[f32], ground_z: f64) -> Result<()> {
    if trajectory.len() != 12 {
        return Err(Error::InvalidInput(format!("trajectory has {} values, expected 12 ([6, 2])", trajectory.len())));
    }
    let (w, h) = img.dimensions();
    let (segments, waypoints) = projected_plan(lidar2img, trajectory, ground_z);
    let thick = (w as f64 / 250.0).max(2.0).round() as u32;
    let area = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    let m = thick as f64 + 2.0;
    let px = |p: (f64, f64)| (p.0.round() as i32, p.1.round() as i32);
    let finite = |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite();
    for (a, b) in segments.into_iter().filter(|(a, b)| finite(a) && finite(b)) {
        // clipped first, so that far-away endpoints cost nothing
        if let Some((a, b)) = clip_segment(a, b, -m, -m, w as f64 + m, h as f64 + m) {
            area.draw(&PathElement::new(vec![px(a), px(b)], SELECTED.stroke_width(thick)))
                .map_err(plot_err("camera"))?;
        }
    }
    for p in waypoints.into_iter().filter(finite) {
        if p.0 < -m || p.1 < -m || p.0 > w as f64 + m || p.1 > h as f64 + m {
            continue;
        }
        area.draw(&Circle::new(px(p), thick as i32 + 2, WHITE.filled())).map_err(plot_err("camera"))?;
        area.draw(&Circle::new(px(p), thick as i32, SELECTED.filled())).map_err(plot_err("camera"))?;
    }
    area.present().map_err(plot_err("camera"))?;
    Ok(())
}
