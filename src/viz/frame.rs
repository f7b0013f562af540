//! The frame figure, as in the paper: the six cameras in nuScenes order (front-left, front,
//! front-right above; back-left, back, back-right below), the selected plan projected into every
//! camera that sees it, the BEV plot beside them and a caption below.

use image::imageops::{self, FilterType};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::bev::{draw_bev, BevLayout};
use super::camera::{draw_plan_on, scale_lidar2img};
use super::{check_modes, font, plot_err, PlanView, GROUND_Z};
use crate::error::Result;
use crate::io::scene::Mat4;

/// The cameras' places: row-major, 3 per row.
pub const FRAME_ORDER: [&str; 6] =
    ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];
/// One camera cell (16:9; other aspects are stretched to it, the projection scaled alike).
pub const CELL_W: u32 = 480;
pub const CELL_H: u32 = 270;
/// The BEV panel beside the cameras, and the caption strip below them.
pub const FRAME_BEV_W: u32 = 380;
pub const CAPTION_H: u32 = 64;
pub const FRAME_W: u32 = 3 * CELL_W + FRAME_BEV_W;
pub const FRAME_H: u32 = 2 * CELL_H + CAPTION_H;

const BEV_IN_FRAME: BevLayout =
    BevLayout { title_h: 30, margin: 8, x_label_h: 40, y_label_w: 50, colorbar_w: 0, title_px: 14.0, label_px: 12.0 };

/// One camera image (original pixels) with its `lidar2img` in those pixels.
pub struct CameraView {
    pub name: String,
    pub image: RgbImage,
    pub lidar2img: Mat4,
}

/// What the caption says.
#[derive(Clone, Debug, Default)]
pub struct Caption {
    pub token: String,
    pub scene_token: Option<String>,
    /// 0-based index and frame count of the scene.
    pub index: usize,
    pub count: usize,
    pub timestamp_us: Option<i64>,
    /// Seconds since the scene's first frame.
    pub since_start_s: Option<f64>,
    /// (stage, milliseconds), in order.
    pub timings: Vec<(String, f64)>,
}

/// Top-left pixel of a camera's cell, `None` for a name outside [`FRAME_ORDER`].
pub fn cell_origin(name: &str) -> Option<(u32, u32)> {
    FRAME_ORDER.iter().position(|n| *n == name).map(|k| ((k as u32 % 3) * CELL_W, (k as u32 / 3) * CELL_H))
}

/// `lidar2img` of a camera in figure-cell pixels, for an original image of `w × h`.
pub fn cell_lidar2img(l2i: &Mat4, w: u32, h: u32) -> Mat4 {
    scale_lidar2img(l2i, CELL_W as f64 / w as f64, CELL_H as f64 / h as f64)
}

fn ms(v: f64) -> String {
    if v >= 1000.0 {
        format!("{:.2} s", v / 1e3)
    } else {
        format!("{v:.0} ms")
    }
}

/// The caption's two lines.
pub fn caption_lines(c: &Caption, plan: &PlanView) -> [String; 2] {
    let mut first = format!("frame {} ({} of {})", c.token, c.index + 1, c.count);
    if let Some(s) = &c.scene_token {
        first += &format!("  ·  scene {s}");
    }
    first += &format!("  ·  command {}", plan.command);
    if let Some(t) = c.timestamp_us {
        first += &format!("  ·  timestamp {t} µs");
        if let Some(d) = c.since_start_s {
            first += &format!(" (+{d:.1} s)");
        }
    }
    let second = if c.timings.is_empty() {
        "time per stage: not measured (kept from an earlier run)".to_string()
    } else {
        let parts: Vec<String> = c.timings.iter().map(|(k, v)| format!("{k} {}", ms(*v))).collect();
        format!("time per stage: {}", parts.join("  ·  "))
    };
    [first, second]
}

/// The frame figure ([`FRAME_W`] × [`FRAME_H`]).
pub fn frame_figure(cameras: &[CameraView], plan: &PlanView, caption: &Caption) -> Result<RgbImage> {
    check_modes(plan.trajectories, plan.selected)?;
    super::font::ensure()?;
    let e = plot_err("frame figure");
    let mut fig = RgbImage::from_pixel(FRAME_W, FRAME_H, Rgb([255, 255, 255]));
    let traj = &plan.trajectories[plan.selected * 12..plan.selected * 12 + 12];
    for (k, name) in FRAME_ORDER.iter().enumerate() {
        let (ox, oy) = ((k as u32 % 3) * CELL_W, (k as u32 / 3) * CELL_H);
        let cell = match cameras.iter().find(|c| c.name == *name) {
            Some(c) => {
                let mut cell = imageops::resize(&c.image, CELL_W, CELL_H, FilterType::Triangle);
                let (w, h) = c.image.dimensions();
                draw_plan_on(&mut cell, &cell_lidar2img(&c.lidar2img, w, h), traj, GROUND_Z)?;
                cell
            }
            None => RgbImage::from_pixel(CELL_W, CELL_H, Rgb([90, 90, 90])),
        };
        imageops::replace(&mut fig, &cell, ox as i64, oy as i64);
    }
    {
        let root = BitMapBackend::with_buffer(fig.as_mut(), (FRAME_W, FRAME_H)).into_drawing_area();
        for (k, name) in FRAME_ORDER.iter().enumerate() {
            let (ox, oy) = ((k as i32 % 3) * CELL_W as i32, (k as i32 / 3) * CELL_H as i32);
            let missing = !cameras.iter().any(|c| c.name == *name);
            let label = if missing { format!("{name}: no image") } else { name.to_string() };
            let wlab = 9 * label.len() as i32 + 10;
            root.draw(&Rectangle::new([(ox, oy), (ox + wlab, oy + 22)], BLACK.mix(0.55).filled())).map_err(&e)?;
            root.draw_text(
                &label,
                &font(14.0).color(&WHITE).pos(Pos::new(HPos::Left, VPos::Center)),
                (ox + 5, oy + 11),
            )
            .map_err(&e)?;
            root.draw(&Rectangle::new([(ox, oy), (ox + CELL_W as i32, oy + CELL_H as i32)], WHITE.stroke_width(1)))
                .map_err(&e)?;
        }
        let lines = caption_lines(caption, plan);
        for (i, l) in lines.iter().enumerate() {
            root.draw_text(
                l,
                &font(16.0).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center)),
                (10, (2 * CELL_H) as i32 + 18 + 26 * i as i32),
            )
            .map_err(&e)?;
        }
        let (_, bev) = root.split_horizontally(3 * CELL_W);
        draw_bev(&bev, &BEV_IN_FRAME, plan, None)?;
        root.present().map_err(&e)?;
    }
    Ok(fig)
}
