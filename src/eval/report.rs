//! Output of `eval`: the terminal table, the JSON document (io.md §5 keys) and the L2-vs-horizon
//! PNG. Files are written to a temporary name beside the target and renamed, so a failed run
//! leaves no partial file.

use std::path::Path;

use serde_json::{json, Map, Value};

use super::metrics::{ProtocolSummary, Summary, HORIZONS};
use super::scene_gt::STEPS;
use super::{EvalError, EvalReport};

fn horizons_json(v: &[f64; 3]) -> Value {
    let mut m = Map::new();
    for (i, k) in HORIZONS.iter().enumerate() {
        m.insert(format!("{k}s"), json!(v[i]));
    }
    m.insert("avg".into(), json!((v[0] + v[1] + v[2]) / 3.0));
    Value::Object(m)
}

fn protocol_json(p: &ProtocolSummary) -> Value {
    json!({
        "L2_m": horizons_json(&p.l2_m),
        "CR_pct": horizons_json(&p.cr_pct),
        "CR_centre_pct": horizons_json(&p.cr_centre_pct),
    })
}

fn null_protocol() -> Value {
    let nulls = json!({"1s": null, "2s": null, "3s": null, "avg": null});
    json!({"L2_m": nulls, "CR_pct": nulls, "CR_centre_pct": nulls})
}

fn protocols_json(s: &Option<Summary>) -> Value {
    match s {
        Some(s) => json!({"AVG": protocol_json(&s.avg), "MAX": protocol_json(&s.max)}),
        None => json!({"AVG": null_protocol(), "MAX": null_protocol()}),
    }
}

/// Mean L2 per step (0.5 … 3 s) over the valid samples.
pub fn per_step_l2(r: &EvalReport) -> Option<[f64; STEPS]> {
    let valid: Vec<_> = r.samples.iter().filter(|s| s.valid).collect();
    if valid.is_empty() {
        return None;
    }
    let mut out = [0.0; STEPS];
    for s in &valid {
        for t in 0..STEPS {
            out[t] += s.metrics.l2[t];
        }
    }
    Some(out.map(|v| v / valid.len() as f64))
}

/// The JSON document of `eval --out` (io.md §5): `n_samples`, `n_valid`, `per_sample` (one entry
/// per frame token, with the original's 18 per-sample keys and the per-step values), `protocols`
/// (`AVG`/`MAX` → `L2_m`, `CR_pct`, `CR_centre_pct` → `1s`, `2s`, `3s`, `avg`), `per_command`
/// and `metrics` (the 18 keys averaged as the original's dataset `evaluate` returns them, collision
/// rates as fractions). Values are `null` when no sample is valid.
pub fn to_json(r: &EvalReport) -> Value {
    let per_sample: Vec<Value> = r
        .samples
        .iter()
        .map(|s| {
            let mut m = Map::new();
            m.insert("token".into(), json!(s.token));
            m.insert("command".into(), json!(s.command.name()));
            m.insert("valid".into(), json!(s.valid));
            m.insert("scene".into(), json!(s.scene.display().to_string()));
            for (k, v) in s.metrics.original_keys() {
                m.insert(k, json!(v));
            }
            let b = |a: &[bool; STEPS]| a.iter().map(|&x| x as u8).collect::<Vec<_>>();
            m.insert(
                "steps".into(),
                json!({
                    "l2": s.metrics.l2,
                    "gt_coll": b(&s.metrics.gt_coll),
                    "obj_box_coll": b(&s.metrics.obj_box_coll),
                    "obj_coll": b(&s.metrics.obj_coll),
                    "occupied_cells": s.occupied_cells,
                    "occupied_index_sum": s.occupied_index_sum,
                    "pred": s.pred,
                    "gt": s.gt,
                }),
            );
            Value::Object(m)
        })
        .collect();
    let mut per_command = Map::new();
    for (name, summ) in &r.per_command {
        per_command
            .insert((*name).into(), json!({"n_valid": summ.map_or(0, |s| s.n), "protocols": protocols_json(summ)}));
    }
    let mut metrics = Map::new();
    if let Some(first) = r.samples.first() {
        let valid: Vec<_> = r.samples.iter().filter(|s| s.valid).collect();
        for (i, (key, _)) in first.metrics.original_keys().into_iter().enumerate() {
            let v = if valid.is_empty() {
                Value::Null
            } else {
                json!(valid.iter().map(|s| s.metrics.original_keys()[i].1).sum::<f64>() / valid.len() as f64)
            };
            metrics.insert(key, v);
        }
    }
    json!({
        "n_samples": r.samples.len(),
        "n_valid": r.n_valid(),
        "predictions": r.predictions.as_ref().map(|p| p.display().to_string()),
        "scenes": r.scenes.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "protocols": protocols_json(&r.overall),
        "per_command": Value::Object(per_command),
        "metrics": Value::Object(metrics),
        "per_step_L2_m": per_step_l2(r),
        "per_sample": per_sample,
        "notes": {
            "AVG": "VAD protocol: mean over the first 2k steps of horizon k s",
            "MAX": "UniAD/STP3 protocol as implemented by the original: value at the last step of the horizon",
            "CR_pct": "ego-box test (32-cell footprint), steps where the GT collides count 0",
            "CR_centre_pct": "centre-point test with the original's 24.875 offset",
            "averaged_over": "samples with fut_valid_flag = true",
        },
    })
}

fn fmt(v: f64) -> String {
    format!("{v:6.2}")
}

fn rows(out: &mut String, label: &str, s: &Option<Summary>) {
    match s {
        None => out.push_str(&format!("{label:<16} (no valid sample)\n")),
        Some(s) => {
            let line = |name: &str, a: [f64; 3], aa: f64, m: [f64; 3], ma: f64| {
                format!(
                    "{:<16}{:<9}|{} {} {} {} |{} {} {} {}\n",
                    label,
                    name,
                    fmt(a[0]),
                    fmt(a[1]),
                    fmt(a[2]),
                    fmt(aa),
                    fmt(m[0]),
                    fmt(m[1]),
                    fmt(m[2]),
                    fmt(ma)
                )
            };
            out.push_str(&line("L2 (m)", s.avg.l2_m, s.avg.l2_avg(), s.max.l2_m, s.max.l2_avg()));
            out.push_str(&line("CR (%)", s.avg.cr_pct, s.avg.cr_avg(), s.max.cr_pct, s.max.cr_avg()));
            out.push_str(&line(
                "CRc (%)",
                s.avg.cr_centre_pct,
                s.avg.cr_centre_avg(),
                s.max.cr_centre_pct,
                s.max.cr_centre_avg(),
            ));
        }
    }
}

/// The terminal table: AVG and MAX side by side per horizon, L2 in metres and collision rates in
/// percent (CR = ego-box test, CRc = centre-point test), overall and per command.
pub fn render_table(r: &EvalReport) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "open-loop planning metrics: {} samples, {} with fut_valid_flag (averaged)\n",
        r.samples.len(),
        r.n_valid()
    ));
    out.push_str(&format!(
        "{:<25}|{:^27} |{:^27}\n{:<25}|{:>6} {:>6} {:>6} {:>6} |{:>6} {:>6} {:>6} {:>6}\n",
        "", "AVG (VAD)", "MAX (UniAD, last step)", "", "1s", "2s", "3s", "avg", "1s", "2s", "3s", "avg"
    ));
    out.push_str(&format!("{}\n", "-".repeat(25 + 29 + 29)));
    rows(&mut out, "all", &r.overall);
    for (name, s) in &r.per_command {
        let n = s.map_or(0, |s| s.n);
        if *name == "straight" || *name == "turns" || n > 0 {
            rows(&mut out, &format!("{name} (n={n})"), s);
        }
    }
    out
}

// ------------------------------------------------------------------------------------------------
// PNG plot

const PLOT_W: u32 = 480;
const PLOT_H: u32 = 320;
const LEFT: i64 = 56;
const RIGHT: i64 = 16;
const TOP: i64 = 16;
const BOTTOM: i64 = 40;

/// 3 × 5 glyphs for tick labels: digits, '.', 'm', 's'.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        's' => [0b000, 0b111, 0b110, 0b011, 0b111],
        'm' => [0b000, 0b110, 0b111, 0b111, 0b101],
        _ => return None,
    })
}

struct Canvas {
    img: image::RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3], thick: i64) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
        for i in 0..=n {
            let x = x0 + (x1 - x0) * i / n;
            let y = y0 + (y1 - y0) * i / n;
            for dy in 0..thick {
                for dx in 0..thick {
                    self.put(x + dx - thick / 2, y + dy - thick / 2, c);
                }
            }
        }
    }
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        let scale = 2;
        for (i, ch) in s.chars().enumerate() {
            if let Some(g) = glyph(ch) {
                for (r, bits) in g.iter().enumerate() {
                    for k in 0..3 {
                        if bits >> (2 - k) & 1 == 1 {
                            for sy in 0..scale {
                                for sx in 0..scale {
                                    self.put(x + (i as i64 * 4 + k) * scale + sx, y + r as i64 * scale + sy, c);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// L2 vs horizon: the mean L2 at each step (red; at 1/2/3 s these are the MAX values) and the
/// running mean up to each step (blue; at 1/2/3 s these are the AVG values), 0–3 s, over the
/// valid samples. Returns the PNG bytes.
pub fn render_png(r: &EvalReport) -> Result<Vec<u8>, EvalError> {
    let per_step = per_step_l2(r).unwrap_or([0.0; STEPS]);
    let mut running = [0.0; STEPS];
    let mut acc = 0.0;
    for t in 0..STEPS {
        acc += per_step[t];
        running[t] = acc / (t + 1) as f64;
    }
    let vmax = per_step.iter().chain(&running).cloned().fold(0.0f64, f64::max);
    let tick = [0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
        .into_iter()
        .find(|&s| vmax / s <= 6.0)
        .unwrap_or(200.0);
    let ymax = ((vmax / tick).ceil().max(1.0)) * tick;
    let mut cv = Canvas { img: image::RgbImage::from_pixel(PLOT_W, PLOT_H, image::Rgb([255, 255, 255])) };
    let (pw, ph) = (PLOT_W as i64 - LEFT - RIGHT, PLOT_H as i64 - TOP - BOTTOM);
    let px = |t: f64| LEFT + (t / 3.0 * pw as f64).round() as i64;
    let py = |v: f64| TOP + ph - (v / ymax * ph as f64).round() as i64;
    let grey = [220, 220, 220];
    let black = [0, 0, 0];
    let nt = (ymax / tick).round() as i64;
    for k in 0..=nt {
        let v = k as f64 * tick;
        cv.line((LEFT, py(v)), (LEFT + pw, py(v)), grey, 1);
        let label = format!("{}", (v * 100.0).round() / 100.0);
        cv.text(LEFT - 8 - 8 * label.len() as i64, py(v) - 5, &label, black);
    }
    for k in 1..=6 {
        let t = k as f64 * 0.5;
        cv.line((px(t), TOP), (px(t), TOP + ph), grey, 1);
    }
    for k in 0..=3 {
        let t = k as f64;
        cv.text(px(t) - 4, TOP + ph + 8, &format!("{k}"), black);
    }
    cv.text(LEFT + pw - 8, TOP + ph + 24, "s", black);
    cv.text(8, TOP, "m", black);
    cv.line((LEFT, TOP), (LEFT, TOP + ph), black, 1);
    cv.line((LEFT, TOP + ph), (LEFT + pw, TOP + ph), black, 1);
    let curves: [(&[f64; STEPS], [u8; 3]); 2] = [(&per_step, [200, 30, 30]), (&running, [30, 60, 200])];
    for (vals, col) in curves {
        let mut prev = (px(0.0), py(0.0));
        for t in 0..STEPS {
            let p = (px((t + 1) as f64 * 0.5), py(vals[t]));
            cv.line(prev, p, col, 2);
            if t % 2 == 1 {
                for dy in -3..=3 {
                    for dx in -3..=3 {
                        cv.put(p.0 + dx, p.1 + dy, col);
                    }
                }
            }
            prev = p;
        }
    }
    let mut bytes = Vec::new();
    cv.img
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| EvalError::Other(format!("PNG encoding failed: {e}")))?;
    Ok(bytes)
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so the
/// target is either the complete new file or untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    crate::io::atomic::write_atomic(path, bytes).map_err(|e| EvalError::Io { file: path.to_path_buf(), source: e })
}
