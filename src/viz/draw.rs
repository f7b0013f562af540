//! Minimal raster helpers on `image::RgbImage`: clipped thick lines (Bresenham), discs,
//! rectangles and a colormap. Coordinates are pixels, x right, y down.

use image::{Rgb, RgbImage};

pub type Color = Rgb<u8>;

/// Set a pixel if it is inside the image.
pub fn put(img: &mut RgbImage, x: i64, y: i64, c: Color) {
    if x >= 0 && y >= 0 && (x as u64) < img.width() as u64 && (y as u64) < img.height() as u64 {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Filled axis-aligned rectangle [x0, x1] × [y0, y1] (inclusive, clipped).
pub fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, c: Color) {
    let (xa, xb) = (x0.min(x1).max(0), x0.max(x1).min(img.width() as i64 - 1));
    let (ya, yb) = (y0.min(y1).max(0), y0.max(y1).min(img.height() as i64 - 1));
    for y in ya..=yb {
        for x in xa..=xb {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// Filled disc of radius `r` pixels around (cx, cy).
pub fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: Color) {
    let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
    let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            if dx * dx + dy * dy <= r * r + 0.25 {
                put(img, x, y, c);
            }
        }
    }
}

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

/// A line of the given thickness (pixels) from p0 to p1, clipped to the image first so that
/// far-away endpoints cost nothing.
pub fn line(img: &mut RgbImage, p0: (f64, f64), p1: (f64, f64), thickness: f64, c: Color) {
    if !(p0.0.is_finite() && p0.1.is_finite() && p1.0.is_finite() && p1.1.is_finite()) {
        return;
    }
    let m = thickness + 2.0;
    let Some((a, b)) = clip_segment(p0, p1, -m, -m, img.width() as f64 + m, img.height() as f64 + m) else {
        return;
    };
    let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
    let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    let r = (thickness - 1.0).max(0.0) / 2.0;
    loop {
        if r > 0.0 {
            disc(img, x0 as f64, y0 as f64, r, c);
        } else {
            put(img, x0, y0, c);
        }
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

/// Closed polygon outline.
pub fn polygon(img: &mut RgbImage, pts: &[(f64, f64)], thickness: f64, c: Color) {
    for i in 0..pts.len() {
        line(img, pts[i], pts[(i + 1) % pts.len()], thickness, c);
    }
}

/// Perceptually ordered colormap (dark purple → blue → green → yellow) for t in [0, 1].
pub fn colormap(t: f32) -> Color {
    const STOPS: [[f32; 3]; 5] =
        [[68.0, 1.0, 84.0], [59.0, 82.0, 139.0], [33.0, 145.0, 140.0], [94.0, 201.0, 98.0], [253.0, 231.0, 37.0]];
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let s = t * (STOPS.len() - 1) as f32;
    let i = (s.floor() as usize).min(STOPS.len() - 2);
    let f = s - i as f32;
    let mut out = [0u8; 3];
    for k in 0..3 {
        out[k] = (STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f).round() as u8;
    }
    Rgb(out)
}
