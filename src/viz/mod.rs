//! PNG pictures of one frame's outputs, kept out of the engine core:
//!
//! * [`attention_grid`]: the 16 TokenLearner maps [16, 10000] as a 4×4 grid of BEV tiles.
//!   Cell p = i·100 + j with i the BEV row (LiDAR y, row 0 at the rear, −30 m) and j the column
//!   (LiDAR x, column 0 at the left, −15 m). Tiles are drawn with forward **up** (rows flipped),
//!   right to the right, the ego at the centre (white tick), aspect true to the 30 m × 60 m
//!   extent (each tile [`ATT_TILE_W`]×[`ATT_TILE_H`] px), each map scaled by its own maximum.
//! * [`bev_plot`]: the three planned modes [3][6][2] (cumulative positions, LiDAR frame, x right,
//!   y forward) over x ∈ ±16 m, y ∈ ±32 m, with the ±15 m × ±30 m BEV range outlined, a 5 m grid,
//!   the ego box (4.084 m × 1.85 m, centred at the LiDAR origin) and the selected mode thick.
//! * [`camera_overlay`]: the original front image with the selected trajectory projected through
//!   lidar2img (in original pixels) at the ground height z = [`GROUND_Z`] of the LiDAR frame;
//!   segments are clipped at a near plane in front of the camera, so points behind it are skipped.

pub mod draw;

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use crate::error::{Error, Result};
use crate::io::scene::Mat4;
use draw::{colormap, disc, fill_rect, line, polygon, put};

/// BEV grid (bev-encoder.md §10): 100 × 100 cells over x ∈ ±15 m (columns), y ∈ ±30 m (rows).
pub const BEV_H: usize = 100;
pub const BEV_W: usize = 100;
pub const NUM_TOKENS: usize = 16;
/// Pixel size of one attention tile (1.5 px per 0.3 m column, 3 px per 0.6 m row).
pub const ATT_TILE_W: u32 = 150;
pub const ATT_TILE_H: u32 = 300;
pub const ATT_GAP: u32 = 6;
/// Attention grid picture size: 4 tiles with gaps around them.
pub const ATT_W: u32 = 4 * ATT_TILE_W + 5 * ATT_GAP;
pub const ATT_H: u32 = 4 * ATT_TILE_H + 5 * ATT_GAP;

/// BEV plot extent (m) and resolution.
pub const PLOT_X: f64 = 16.0;
pub const PLOT_Y: f64 = 32.0;
pub const PLOT_PX_PER_M: f64 = 12.0;
pub const PLOT_W: u32 = (2.0 * PLOT_X * PLOT_PX_PER_M) as u32;
pub const PLOT_H: u32 = (2.0 * PLOT_Y * PLOT_PX_PER_M) as u32;
/// Ego footprint (m): length along y, width along x.
pub const EGO_LENGTH: f64 = 4.084;
pub const EGO_WIDTH: f64 = 1.85;
/// Ground height in the LIDAR_TOP frame used to lift the trajectory into 3-D (m).
pub const GROUND_Z: f64 = -1.8;

/// Mode colours: right, left, straight (command order).
pub const MODE_COLORS: [Rgb<u8>; 3] = [Rgb([255, 140, 0]), Rgb([80, 170, 255]), Rgb([60, 220, 90])];
const SELECTED: Rgb<u8> = Rgb([255, 40, 200]);

/// The 16 attention maps as a 4×4 grid (token s at row s / 4, column s % 4).
pub fn attention_grid(attention: &[f32]) -> Result<RgbImage> {
    let n = NUM_TOKENS * BEV_H * BEV_W;
    if attention.len() != n {
        return Err(Error::InvalidInput(format!(
            "token_attention has {} values, expected {n} ([16, 10000])",
            attention.len()
        )));
    }
    let mut img = RgbImage::from_pixel(ATT_W, ATT_H, Rgb([30, 30, 30]));
    for s in 0..NUM_TOKENS {
        let map = &attention[s * BEV_H * BEV_W..(s + 1) * BEV_H * BEV_W];
        let max = map.iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max);
        let scale = if max > 0.0 { 1.0 / max } else { 0.0 };
        let ox = ATT_GAP + (s as u32 % 4) * (ATT_TILE_W + ATT_GAP);
        let oy = ATT_GAP + (s as u32 / 4) * (ATT_TILE_H + ATT_GAP);
        for py in 0..ATT_TILE_H {
            // top of the tile = front = last BEV row
            let i = BEV_H - 1 - (py as usize * BEV_H / ATT_TILE_H as usize);
            for px in 0..ATT_TILE_W {
                let j = px as usize * BEV_W / ATT_TILE_W as usize;
                img.put_pixel(ox + px, oy + py, colormap(map[i * BEV_W + j] * scale));
            }
        }
        // ego tick at the centre
        let (cx, cy) = ((ox + ATT_TILE_W / 2) as i64, (oy + ATT_TILE_H / 2) as i64);
        for d in -3..=3 {
            put(&mut img, cx + d, cy, Rgb([255, 255, 255]));
            put(&mut img, cx, cy + d, Rgb([255, 255, 255]));
        }
    }
    Ok(img)
}

fn plot_px(x: f64, y: f64) -> (f64, f64) {
    ((x + PLOT_X) * PLOT_PX_PER_M, (PLOT_Y - y) * PLOT_PX_PER_M)
}

fn check_modes(trajectories: &[f32], selected: usize) -> Result<()> {
    if trajectories.len() != 36 {
        return Err(Error::InvalidInput(format!(
            "trajectories has {} values, expected 36 ([3, 6, 2])",
            trajectories.len()
        )));
    }
    if selected >= 3 {
        return Err(Error::InvalidInput(format!("selected mode {selected} out of range 0..3")));
    }
    Ok(())
}

/// Top-down plot of the three modes (cumulative positions [3][6][2], metres, LiDAR frame).
pub fn bev_plot(trajectories: &[f32], selected: usize) -> Result<RgbImage> {
    check_modes(trajectories, selected)?;
    let mut img = RgbImage::from_pixel(PLOT_W, PLOT_H, Rgb([24, 26, 30]));
    let grid = Rgb([52, 56, 62]);
    for k in -3..=3 {
        let x = k as f64 * 5.0;
        line(&mut img, plot_px(x, -PLOT_Y), plot_px(x, PLOT_Y), 1.0, grid);
    }
    for k in -6..=6 {
        let y = k as f64 * 5.0;
        line(&mut img, plot_px(-PLOT_X, y), plot_px(PLOT_X, y), 1.0, grid);
    }
    let axis = Rgb([90, 96, 104]);
    line(&mut img, plot_px(0.0, -PLOT_Y), plot_px(0.0, PLOT_Y), 1.0, axis);
    line(&mut img, plot_px(-PLOT_X, 0.0), plot_px(PLOT_X, 0.0), 1.0, axis);
    let range = [plot_px(-15.0, -30.0), plot_px(15.0, -30.0), plot_px(15.0, 30.0), plot_px(-15.0, 30.0)];
    polygon(&mut img, &range, 1.0, Rgb([150, 150, 150]));
    // ego box, forward up, with a nose mark
    let (hw, hl) = (EGO_WIDTH / 2.0, EGO_LENGTH / 2.0);
    let (a, b) = (plot_px(-hw, hl), plot_px(hw, -hl));
    fill_rect(
        &mut img,
        a.0.round() as i64,
        a.1.round() as i64,
        b.0.round() as i64,
        b.1.round() as i64,
        Rgb([200, 200, 210]),
    );
    let n0 = plot_px(-hw, hl - 0.5);
    let n1 = plot_px(hw, hl - 0.5);
    line(&mut img, n0, n1, 2.0, Rgb([230, 60, 60]));
    // modes: unselected first (thin), the selected one last (thick, with waypoints)
    let mut order: Vec<usize> = (0..3).filter(|&m| m != selected).collect();
    order.push(selected);
    for m in order {
        let pts: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain((0..6).map(|t| (trajectories[m * 12 + t * 2] as f64, trajectories[m * 12 + t * 2 + 1] as f64)))
            .map(|(x, y)| plot_px(x, y))
            .collect();
        let (thick, color) = if m == selected { (4.0, SELECTED) } else { (2.0, MODE_COLORS[m]) };
        for w in pts.windows(2) {
            line(&mut img, w[0], w[1], thick, color);
        }
        for p in &pts[1..] {
            disc(&mut img, p.0, p.1, if m == selected { 4.0 } else { 2.5 }, color);
        }
    }
    // legend: one swatch per mode (right, left, straight), the selected one framed
    for m in 0..3 {
        let x0 = 8 + m as i64 * 22;
        fill_rect(&mut img, x0, 8, x0 + 14, 22, MODE_COLORS[m]);
        if m == selected {
            polygon(
                &mut img,
                &[(x0 as f64 - 2.0, 6.0), (x0 as f64 + 16.0, 6.0), (x0 as f64 + 16.0, 24.0), (x0 as f64 - 2.0, 24.0)],
                1.0,
                SELECTED,
            );
        }
    }
    Ok(img)
}

/// The front image with the trajectory (cumulative positions [6][2], LiDAR frame) drawn at
/// z = `ground_z` through `lidar2img` (which must map to the pixels of `image`).
pub fn camera_overlay(image: &RgbImage, lidar2img: &Mat4, trajectory: &[f32], ground_z: f64) -> Result<RgbImage> {
    if trajectory.len() != 12 {
        return Err(Error::InvalidInput(format!("trajectory has {} values, expected 12 ([6, 2])", trajectory.len())));
    }
    let mut img = image.clone();
    let pts: Vec<[f64; 3]> = std::iter::once([0.0, 0.0, ground_z])
        .chain((0..6).map(|t| [trajectory[t * 2] as f64, trajectory[t * 2 + 1] as f64, ground_z]))
        .collect();
    let depth =
        |p: &[f64; 3]| lidar2img[2][0] * p[0] + lidar2img[2][1] * p[1] + lidar2img[2][2] * p[2] + lidar2img[2][3];
    let proj = |p: &[f64; 3]| {
        let h = |r: usize| lidar2img[r][0] * p[0] + lidar2img[r][1] * p[1] + lidar2img[r][2] * p[2] + lidar2img[r][3];
        let d = h(2);
        (h(0) / d, h(1) / d)
    };
    let near = 0.3;
    let thick = (img.width() as f64 / 250.0).max(2.0).round();
    for w in pts.windows(2) {
        let (mut a, mut b) = (w[0], w[1]);
        let (da, db) = (depth(&a), depth(&b));
        if da < near && db < near {
            continue; // behind the camera
        }
        // clip the 3-D segment at the near plane
        if da < near || db < near {
            let t = (near - da) / (db - da);
            let c = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
            if da < near {
                a = c;
            } else {
                b = c;
            }
        }
        line(&mut img, proj(&a), proj(&b), thick, SELECTED);
    }
    for p in &pts[1..] {
        if depth(p) >= near {
            let (u, v) = proj(p);
            disc(&mut img, u, v, thick + 1.5, Rgb([255, 255, 255]));
            disc(&mut img, u, v, thick, SELECTED);
        }
    }
    Ok(img)
}

/// Paths of the three pictures of one frame.
#[derive(Clone, Debug)]
pub struct FramePngs {
    pub attention: PathBuf,
    pub bev: PathBuf,
    pub front: Option<PathBuf>,
}

fn save(img: &RgbImage, path: &Path) -> Result<()> {
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| Error::InvalidInput(format!("encoding {}: {e}", path.display())))?;
    crate::io::atomic::write_atomic(path, png.get_ref())
        .map_err(|e| Error::io(format!("writing {}", path.display()), e))
}

/// Write `<stem>.attention.png`, `<stem>.bev.png` and, with a front image, `<stem>.front.png`.
pub fn write_frame_pngs(
    dir: &Path,
    stem: &str,
    token_attention: &[f32],
    trajectories: &[f32],
    selected: usize,
    front: Option<(&RgbImage, &Mat4)>,
) -> Result<FramePngs> {
    let attention = dir.join(format!("{stem}.attention.png"));
    save(&attention_grid(token_attention)?, &attention)?;
    let bev = dir.join(format!("{stem}.bev.png"));
    save(&bev_plot(trajectories, selected)?, &bev)?;
    let front = match front {
        Some((img, l2i)) => {
            let p = dir.join(format!("{stem}.front.png"));
            let traj = &trajectories[selected * 12..selected * 12 + 12];
            save(&camera_overlay(img, l2i, traj, GROUND_Z)?, &p)?;
            Some(p)
        }
        None => None,
    };
    Ok(FramePngs { attention, bev, front })
}
