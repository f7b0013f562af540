//! `eval --charts DIR`: the open-loop metrics as labelled bar charts (L2 at 1/2/3 s and the
//! collision rate, both protocols) and, per scene, the L2 of every frame.

use std::path::{Path, PathBuf};

use image::RgbImage;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{font, plot_err, save};
use crate::error::Result;
use crate::eval::metrics::{ProtocolSummary, Summary};
use crate::eval::EvalReport;

/// Size of `metrics.png` (two panels side by side) and of each per-scene chart.
pub const METRICS_W: u32 = 1000;
pub const METRICS_H: u32 = 460;
pub const SCENE_W: u32 = 800;
pub const SCENE_H: u32 = 420;
/// Layout of every chart (pixels).
pub const CHART_MARGIN: u32 = 12;
pub const CHART_X_LABEL_H: u32 = 44;
pub const CHART_Y_LABEL_W: u32 = 64;
pub const CHART_CAPTION_PX: f64 = 17.0;

const PROTOCOL_COLORS: [RGBColor; 2] = [RGBColor(50, 110, 200), RGBColor(230, 120, 30)];
const HORIZON_COLORS: [RGBColor; 3] = [RGBColor(60, 170, 90), RGBColor(50, 110, 200), RGBColor(200, 50, 50)];

fn bar_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    values: Option<[[f64; 3]; 2]>,
) -> Result<()> {
    let e = plot_err("eval chart");
    let vmax = values.map_or(0.0, |v| v.iter().flatten().copied().fold(0.0, f64::max));
    let top = if vmax > 0.0 { vmax * 1.2 } else { 1.0 };
    let mut chart = ChartBuilder::on(area)
        .caption(title, font(CHART_CAPTION_PX))
        .margin(CHART_MARGIN)
        .x_label_area_size(CHART_X_LABEL_H)
        .y_label_area_size(CHART_Y_LABEL_W)
        .build_cartesian_2d(-0.5f64..2.5f64, 0f64..top)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(3)
        .x_label_formatter(&|v| format!("{} s", v.round() as i64 + 1))
        .x_desc("horizon")
        .y_desc(y_desc)
        .label_style(font(14.0))
        .axis_desc_style(font(14.0))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(&e)?;
    let Some(values) = values else {
        chart.draw_series(std::iter::once(Text::new("no valid sample", (0.2, top * 0.5), font(16.0)))).map_err(&e)?;
        return Ok(());
    };
    for (p, name) in ["AVG (mean over the horizon)", "MAX (at the horizon)"].iter().enumerate() {
        let color = PROTOCOL_COLORS[p];
        let x0 = |h: usize| h as f64 - 0.38 + 0.38 * p as f64;
        chart
            .draw_series((0..3).map(|h| Rectangle::new([(x0(h), 0.0), (x0(h) + 0.36, values[p][h])], color.filled())))
            .map_err(&e)?
            .label(*name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], color.filled()));
        chart
            .draw_series((0..3).map(|h| {
                let style = font(12.0).color(&BLACK).pos(Pos::new(HPos::Center, VPos::Bottom));
                Text::new(format!("{:.2}", values[p][h]), (x0(h) + 0.18, values[p][h] + top * 0.01), style)
            }))
            .map_err(&e)?;
    }
    legend(&mut chart)
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend of a chart, upper left.
fn legend<'a, DB: DrawingBackend + 'a>(chart: &mut Chart<'a, DB>) -> Result<()> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font(font(13.0))
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(170, 170, 170))
        .draw()
        .map_err(plot_err("eval chart"))
}

fn pair(s: &Summary, f: impl Fn(&ProtocolSummary) -> [f64; 3]) -> [[f64; 3]; 2] {
    [f(&s.avg), f(&s.max)]
}

/// `metrics.png`: L2 (m) and box collision rate (%) at 1/2/3 s, AVG and MAX protocols.
pub fn metrics_chart(report: &EvalReport) -> Result<RgbImage> {
    super::font::ensure()?;
    let e = plot_err("eval chart");
    let mut img = RgbImage::from_pixel(METRICS_W, METRICS_H, image::Rgb([255, 255, 255]));
    {
        let root = BitMapBackend::with_buffer(img.as_mut(), (METRICS_W, METRICS_H)).into_drawing_area();
        let n = format!("{} valid of {} samples", report.n_valid(), report.samples.len());
        let (l, r) = root.split_horizontally(METRICS_W / 2);
        let s = report.overall.as_ref();
        bar_panel(&l, &format!("L2 error ({n})"), "L2 (m)", s.map(|s| pair(s, |p| p.l2_m)))?;
        bar_panel(&r, "Collision rate (box test)", "collision rate (%)", s.map(|s| pair(s, |p| p.cr_pct)))?;
        root.present().map_err(&e)?;
    }
    Ok(img)
}

/// The L2 at 1, 2 and 3 s of every frame of `scene` (frames in report order; invalid ones are
/// left out and said so in the caption).
pub fn scene_l2_chart(report: &EvalReport, scene: &Path) -> Result<RgbImage> {
    super::font::ensure()?;
    let e = plot_err("eval chart");
    let samples: Vec<_> = report.samples.iter().filter(|s| s.scene == scene).collect();
    let n_invalid = samples.iter().filter(|s| !s.valid).count();
    let vmax = samples.iter().filter(|s| s.valid).flat_map(|s| [1, 3, 5].map(|t| s.metrics.l2[t])).fold(0.0, f64::max);
    let top = if vmax > 0.0 { vmax * 1.15 } else { 1.0 };
    let mut img = RgbImage::from_pixel(SCENE_W, SCENE_H, image::Rgb([255, 255, 255]));
    {
        let root = BitMapBackend::with_buffer(img.as_mut(), (SCENE_W, SCENE_H)).into_drawing_area();
        let name = scene_name(scene);
        let mut title = format!("L2 per frame: {name} ({} frames", samples.len());
        if n_invalid > 0 {
            title += &format!(", {n_invalid} without valid ground truth left out");
        }
        title += ")";
        let last = samples.len().max(2) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, font(CHART_CAPTION_PX))
            .margin(CHART_MARGIN)
            .x_label_area_size(CHART_X_LABEL_H)
            .y_label_area_size(CHART_Y_LABEL_W)
            .build_cartesian_2d(0.5f64..last + 0.5, 0f64..top)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc("frame (1 = first of the scene)")
            .y_desc("L2 (m)")
            .x_label_formatter(&|v| if (v - v.round()).abs() < 1e-6 { format!("{}", v.round()) } else { String::new() })
            .label_style(font(14.0))
            .axis_desc_style(font(14.0))
            .light_line_style(RGBColor(240, 240, 240))
            .draw()
            .map_err(&e)?;
        for (k, t) in [1usize, 3, 5].into_iter().enumerate() {
            let color = HORIZON_COLORS[k];
            let pts: Vec<(f64, f64)> = samples
                .iter()
                .enumerate()
                .filter(|(_, s)| s.valid)
                .map(|(i, s)| ((i + 1) as f64, s.metrics.l2[t]))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(&e)?
                .label(format!("L2 at {} s", k + 1))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(&e)?;
        }
        legend(&mut chart)?;
        root.present().map_err(&e)?;
    }
    Ok(img)
}

/// A scene's name: its directory's (also when given as its scene.json).
fn scene_name(scene: &Path) -> String {
    let dir = if scene.file_name().is_some_and(|n| n == "scene.json") { scene.parent() } else { Some(scene) };
    dir.and_then(|d| d.file_name()).map_or_else(|| "scene".into(), |n| n.to_string_lossy().into_owned())
}

/// Write `DIR/metrics.png` and `DIR/l2_per_frame_<k>_<scene directory name>.png` per scene (k
/// its position in the report, from 1); returns the paths.
pub fn write_eval_charts(report: &EvalReport, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::error::Error::io(format!("creating {}", dir.display()), e))?;
    let mut out = vec![dir.join("metrics.png")];
    save(&metrics_chart(report)?, &out[0])?;
    for (k, scene) in report.scenes.iter().enumerate() {
        let p =
            dir.join(format!("l2_per_frame_{}_{}.png", k + 1, crate::io::scene_run::file_stem_for(&scene_name(scene))));
        save(&scene_l2_chart(report, scene)?, &p)?;
        out.push(p);
    }
    Ok(out)
}
