//! The BEV plot: the three modes, the ground truth, the ego and optionally the summed TokenLearner
//! attention, on metre axes (x right, y forward) with equal scales.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor;

use super::{check_modes, font, plot_err, GtPlan, PlanView, BEV_H, BEV_W, GT_COLOR, MODE_COLORS, MODE_NAMES, SELECTED};
use crate::error::{Error, Result};

/// Ego footprint (m): length along y, width along x.
pub const EGO_LENGTH: f64 = 4.084;
pub const EGO_WIDTH: f64 = 1.85;
/// The BEV range (bev-encoder.md §10): x ∈ ±15 m, y ∈ ±30 m; the plot shows at least ±16 × ±32 m.
pub const RANGE_X: f64 = 15.0;
pub const RANGE_Y: f64 = 30.0;
pub const PLOT_X: f64 = 16.0;
pub const PLOT_Y: f64 = 32.0;

/// Layout of a BEV panel (pixels): title strip, chart margin, label areas, colour-bar strip.
#[derive(Clone, Copy, Debug)]
pub struct BevLayout {
    pub title_h: u32,
    pub margin: u32,
    pub x_label_h: u32,
    pub y_label_w: u32,
    pub colorbar_w: u32,
    pub title_px: f64,
    pub label_px: f64,
}

/// The standalone `*.bev.png` layout: a 384 × 768 px plot area, 12 px per metre.
pub const BEV_LAYOUT: BevLayout =
    BevLayout { title_h: 36, margin: 10, x_label_h: 46, y_label_w: 58, colorbar_w: 92, title_px: 17.0, label_px: 14.0 };
pub const PLOT_AREA_W: u32 = 384;
pub const PLOT_AREA_H: u32 = 768;
/// `*.bev.png` size.
pub const PLOT_W: u32 = BEV_LAYOUT.y_label_w + 2 * BEV_LAYOUT.margin + PLOT_AREA_W + BEV_LAYOUT.colorbar_w;
pub const PLOT_H: u32 = BEV_LAYOUT.title_h + 2 * BEV_LAYOUT.margin + PLOT_AREA_H + BEV_LAYOUT.x_label_h;

impl BevLayout {
    /// The plot area (x0, y0, w, h) inside a panel of `w × h` pixels.
    pub fn plot_area(&self, w: u32, h: u32) -> (u32, u32, u32, u32) {
        let x0 = self.y_label_w + self.margin;
        let y0 = self.title_h + self.margin;
        let pw = w.saturating_sub(x0 + self.margin + self.colorbar_w);
        let ph = h.saturating_sub(y0 + self.margin + self.x_label_h);
        (x0, y0, pw, ph)
    }

    /// Half-extents (m) of the plot with equal scales on both axes: at least ±16 × ±32 m.
    pub fn extent(&self, w: u32, h: u32) -> (f64, f64) {
        let (_, _, pw, ph) = self.plot_area(w, h);
        let s = (pw as f64 / (2.0 * PLOT_X)).min(ph as f64 / (2.0 * PLOT_Y)).max(1e-6);
        (pw as f64 / (2.0 * s), ph as f64 / (2.0 * s))
    }
}

/// The attention of the 16 tokens summed per BEV cell ([16, 10000] → [10000]).
pub fn summed_attention(token_attention: &[f32]) -> Result<Vec<f32>> {
    let n = BEV_H * BEV_W;
    if token_attention.len() != super::NUM_TOKENS * n {
        return Err(Error::InvalidInput(format!(
            "token_attention has {} values, expected {} ([16, 10000])",
            token_attention.len(),
            super::NUM_TOKENS * n
        )));
    }
    let mut sum = vec![0f32; n];
    for map in token_attention.chunks_exact(n) {
        for (s, &v) in sum.iter_mut().zip(map) {
            if v.is_finite() {
                *s += v;
            }
        }
    }
    Ok(sum)
}

/// The title: the command and the mode it selects.
pub fn title(plan: &PlanView) -> String {
    format!("command: {}  ·  selected mode: {}", plan.command, MODE_NAMES[plan.selected])
}

/// Draw the BEV plot of `plan` into `area` (any size; the axes keep equal scales), with the
/// summed attention `underlay` ([10000], BEV cells) and its colour bar when given.
pub fn draw_bev<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    layout: &BevLayout,
    plan: &PlanView,
    underlay: Option<&[f32]>,
) -> Result<()> {
    check_modes(plan.trajectories, plan.selected)?;
    if let Some(u) = underlay {
        if u.len() != BEV_H * BEV_W {
            return Err(Error::InvalidInput(format!("attention underlay has {} values, expected 10000", u.len())));
        }
    }
    let e = plot_err("BEV plot");
    let (w, h) = area.dim_in_pixel();
    let (hx, hy) = layout.extent(w, h);
    let (title_area, body) = area.split_vertically(layout.title_h);
    title_area
        .draw_text(
            &title(plan),
            &font(layout.title_px)
                .color(&BLACK)
                .pos(text_anchor::Pos::new(text_anchor::HPos::Center, text_anchor::VPos::Center)),
            ((w / 2) as i32, (layout.title_h / 2) as i32),
        )
        .map_err(&e)?;
    let (chart_area, bar_area) = body.split_horizontally(w.saturating_sub(layout.colorbar_w));
    let mut chart = ChartBuilder::on(&chart_area)
        .margin(layout.margin)
        .x_label_area_size(layout.x_label_h)
        .y_label_area_size(layout.y_label_w)
        .build_cartesian_2d(-hx..hx, -hy..hy)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("x (m), right")
        .y_desc("y (m), forward")
        .x_labels(9)
        .y_labels(17)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style(font(layout.label_px))
        .axis_desc_style(font(layout.label_px))
        .bold_line_style(RGBColor(214, 214, 214))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(&e)?;
    let vmax = underlay.map(|u| u.iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max));
    if let (Some(u), Some(vmax)) = (underlay, vmax) {
        let (cw, ch) = (2.0 * RANGE_X / BEV_W as f64, 2.0 * RANGE_Y / BEV_H as f64);
        let top = if vmax > 0.0 { vmax } else { 1.0 };
        chart
            .draw_series((0..BEV_H * BEV_W).map(|p| {
                let (i, j) = (p / BEV_W, p % BEV_W);
                let (x0, y0) = (-RANGE_X + j as f64 * cw, -RANGE_Y + i as f64 * ch);
                let c = ViridisRGB.get_color_normalized(u[p].max(0.0), 0.0, top);
                Rectangle::new([(x0, y0), (x0 + cw, y0 + ch)], c.filled())
            }))
            .map_err(&e)?;
    }
    let range =
        [(-RANGE_X, -RANGE_Y), (RANGE_X, -RANGE_Y), (RANGE_X, RANGE_Y), (-RANGE_X, RANGE_Y), (-RANGE_X, -RANGE_Y)];
    chart
        .draw_series(std::iter::once(PathElement::new(range.to_vec(), RGBColor(110, 110, 110).stroke_width(1))))
        .map_err(&e)?;
    let (hw, hl) = (EGO_WIDTH / 2.0, EGO_LENGTH / 2.0);
    chart
        .draw_series([
            Rectangle::new([(-hw, -hl), (hw, hl)], RGBColor(150, 150, 160).filled()),
            Rectangle::new([(-hw, hl - 0.6), (hw, hl)], RGBColor(220, 50, 50).filled()),
        ])
        .map_err(&e)?;
    // the ground truth under the modes, so that the plan stays visible where they meet
    if let Some(gt) = &plan.gt {
        draw_gt(&mut chart, gt, &e)?;
    }
    let sel_w = (layout.label_px / 4.0).round().max(2.0) as u32;
    for m in 0..3 {
        let pts: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain(plan.trajectories[m * 12..m * 12 + 12].chunks_exact(2).map(|c| (c[0] as f64, c[1] as f64)))
            .collect();
        let (style, label) = if m == plan.selected {
            (SELECTED.stroke_width(sel_w), format!("{} (selected)", MODE_NAMES[m]))
        } else {
            (MODE_COLORS[m].stroke_width(2), MODE_NAMES[m].to_string())
        };
        chart
            .draw_series(LineSeries::new(pts.clone(), style))
            .map_err(&e)?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        let r = if m == plan.selected { sel_w as i32 + 2 } else { 3 };
        chart.draw_series(pts[1..].iter().map(|&p| Circle::new(p, r, style.color.filled()))).map_err(&e)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .margin(8)
        .label_font(font(layout.label_px))
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(170, 170, 170))
        .draw()
        .map_err(&e)?;
    if let Some(vmax) = vmax {
        draw_colorbar(&bar_area, layout, vmax, "attention, sum of 16 tokens")?;
    }
    Ok(())
}

type Chart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

fn draw_gt<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    gt: &GtPlan,
    e: &impl Fn(DrawingAreaErrorKind<DB::ErrorType>) -> Error,
) -> Result<()> {
    // the valid steps, joined from the origin through every step (masked ones are skipped)
    let pts: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
        .chain(gt.positions.iter().zip(gt.masks).filter(|(_, m)| *m).map(|(p, _)| (p[0], p[1])))
        .collect();
    let style = GT_COLOR.stroke_width(2);
    chart
        .draw_series(LineSeries::new(pts.clone(), style))
        .map_err(e)?
        .label("ground truth")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
    chart.draw_series(pts[1..].iter().map(|&(x, y)| Cross::new((x, y), 5, GT_COLOR.stroke_width(2)))).map_err(e)?;
    Ok(())
}

/// A vertical viridis colour bar from 0 to `vmax` with a labelled axis, in `area`.
pub fn draw_colorbar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    layout: &BevLayout,
    vmax: f32,
    desc: &str,
) -> Result<()> {
    let e = plot_err("colour bar");
    let top = if vmax > 0.0 { vmax as f64 } else { 1.0 };
    let mut bar = ChartBuilder::on(area)
        .margin_top(layout.margin)
        .margin_bottom(layout.margin + layout.x_label_h)
        .margin_left(4)
        .margin_right(6)
        .right_y_label_area_size(area.dim_in_pixel().0.saturating_sub(4 + 6 + 18))
        .build_cartesian_2d(0f64..1f64, 0f64..top)
        .map_err(&e)?;
    let steps = 128;
    bar.draw_series((0..steps).map(|k| {
        let (a, b) = (top * k as f64 / steps as f64, top * (k + 1) as f64 / steps as f64);
        Rectangle::new([(0.0, a), (1.0, b)], ViridisRGB.get_color_normalized(a, 0.0, top).filled())
    }))
    .map_err(&e)?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_formatter(&|v| format_value(*v))
        .y_desc(desc)
        .label_style(font(layout.label_px - 2.0))
        .axis_desc_style(font(layout.label_px - 2.0))
        .draw()
        .map_err(&e)?;
    Ok(())
}

/// A value for a label: 3 significant digits, scientific below 0.001.
pub fn format_value(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() < 1e-3 {
        format!("{v:.2e}")
    } else if v.abs() < 1.0 {
        format!("{v:.3}")
    } else {
        format!("{v:.2}")
    }
}
