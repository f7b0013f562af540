//! The 16 TokenLearner maps [16, 10000] as a 4 × 4 grid of BEV tiles on one shared colour scale.
//! Cell p = i·100 + j with i the BEV row (LiDAR y, row 0 at the rear, −30 m) and j the column
//! (LiDAR x, column 0 at the left, −15 m). Tiles are drawn with forward **up** (rows flipped),
//! right to the right, aspect true to the 30 m × 60 m extent, the ego at the centre (white cross);
//! each is labelled with its token index and peak value.

use image::RgbImage;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::bev::{draw_colorbar, format_value, BevLayout};
use super::{font, plot_err, BEV_H, BEV_W, NUM_TOKENS};
use crate::error::{Error, Result};

/// Pixel size of one tile (1.5 px per 0.3 m column, 3 px per 0.6 m row).
pub const ATT_TILE_W: u32 = 150;
pub const ATT_TILE_H: u32 = 300;
pub const ATT_GAP: u32 = 10;
/// Height of a tile's label strip above it, and of the picture's title.
pub const ATT_LABEL_H: u32 = 20;
pub const ATT_TITLE_H: u32 = 34;
/// Width of the colour-bar strip on the right.
pub const ATT_BAR_W: u32 = 96;
/// Attention picture size.
pub const ATT_W: u32 = 4 * ATT_TILE_W + 5 * ATT_GAP + ATT_BAR_W;
pub const ATT_H: u32 = ATT_TITLE_H + 4 * (ATT_LABEL_H + ATT_TILE_H) + 4 * ATT_GAP;

const LAYOUT: BevLayout = BevLayout {
    title_h: 0,
    margin: ATT_GAP,
    x_label_h: 0,
    y_label_w: 0,
    colorbar_w: 0,
    title_px: 16.0,
    label_px: 14.0,
};

/// Top-left pixel of token `s`'s tile (row s / 4, column s % 4).
pub fn tile_origin(s: usize) -> (u32, u32) {
    let (r, c) = ((s / 4) as u32, (s % 4) as u32);
    (ATT_GAP + c * (ATT_TILE_W + ATT_GAP), ATT_TITLE_H + r * (ATT_LABEL_H + ATT_TILE_H + ATT_GAP) + ATT_LABEL_H)
}

/// The attention picture ([`ATT_W`] × [`ATT_H`]).
pub fn attention_grid(attention: &[f32]) -> Result<RgbImage> {
    let n = NUM_TOKENS * BEV_H * BEV_W;
    if attention.len() != n {
        return Err(Error::InvalidInput(format!(
            "token_attention has {} values, expected {n} ([16, 10000])",
            attention.len()
        )));
    }
    super::font::ensure()?;
    let e = plot_err("attention picture");
    let finite_max = |m: &[f32]| m.iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max);
    let vmax = finite_max(attention);
    let scale = if vmax > 0.0 { vmax } else { 1.0 };
    let mut img = RgbImage::from_pixel(ATT_W, ATT_H, image::Rgb([255, 255, 255]));
    {
        let root = BitMapBackend::with_buffer(img.as_mut(), (ATT_W, ATT_H)).into_drawing_area();
        root.draw_text(
            "TokenLearner attention of the 16 scene tokens (forward up, ego +)",
            &font(16.0).color(&BLACK).pos(Pos::new(HPos::Center, VPos::Center)),
            (((ATT_W - ATT_BAR_W) / 2) as i32, (ATT_TITLE_H / 2) as i32),
        )
        .map_err(&e)?;
        for s in 0..NUM_TOKENS {
            let map = &attention[s * BEV_H * BEV_W..(s + 1) * BEV_H * BEV_W];
            let (ox, oy) = tile_origin(s);
            for py in 0..ATT_TILE_H {
                // top of the tile = front = last BEV row
                let i = BEV_H - 1 - (py as usize * BEV_H / ATT_TILE_H as usize);
                for px in 0..ATT_TILE_W {
                    let j = px as usize * BEV_W / ATT_TILE_W as usize;
                    let v = map[i * BEV_W + j];
                    let v = if v.is_finite() { v.max(0.0) } else { 0.0 };
                    let c = ViridisRGB.get_color_normalized(v, 0.0, scale);
                    root.draw_pixel(((ox + px) as i32, (oy + py) as i32), &c).map_err(&e)?;
                }
            }
            let (cx, cy) = ((ox + ATT_TILE_W / 2) as i32, (oy + ATT_TILE_H / 2) as i32);
            for (a, b) in [((cx - 5, cy), (cx + 5, cy)), ((cx, cy - 5), (cx, cy + 5))] {
                root.draw(&PathElement::new(vec![a, b], WHITE.stroke_width(2))).map_err(&e)?;
            }
            root.draw_text(
                &format!("token {s}  peak {}", format_value(finite_max(map) as f64)),
                &font(13.0).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center)),
                (ox as i32, (oy - ATT_LABEL_H / 2) as i32),
            )
            .map_err(&e)?;
        }
        let (_, bar) = root.split_horizontally(ATT_W - ATT_BAR_W);
        let bar = bar.margin(ATT_TITLE_H + ATT_LABEL_H - ATT_GAP, 0, 0, 0);
        draw_colorbar(&bar, &LAYOUT, vmax, "attention (all tokens, one scale)")?;
        root.present().map_err(&e)?;
    }
    Ok(img)
}
