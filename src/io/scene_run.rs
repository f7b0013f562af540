//! `infer --scene DIR --out OUT [--png]` as a library function: every frame of a scene directory
//! is decoded, pre-processed (bev-encoder.md §1.1), run through one [`Session`] in order (the
//! scene tokens drive the temporal state, io.md §2) and written to
//!
//! * `OUT/<token>.out.safetensors` — the io.md §3 output bundle;
//! * `OUT/results.jsonl` — one JSON line per frame ([`FrameReport::to_json`]);
//! * `OUT/predictions.json` — `{ "predictions": { token: [[x, y] × 6] } }`, the format
//!   `eval --predictions` reads (io.md §5);
//! * with `png`: `OUT/<token>.attention.png`, `.bev.png`, `.front.png` ([`crate::viz`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{json, Value};

use super::atomic::{write_atomic, AtomicFile};
use super::frame_bundle::write_output_bundle;
use super::preprocess::load_frame;
use super::scene::{can_bus_rotation_warning, Command, Scene};
use crate::engine::Session;
use crate::error::{Error, Result};
use crate::viz;

/// What one frame produced.
#[derive(Clone, Debug)]
pub struct FrameReport {
    pub index: usize,
    pub token: String,
    pub scene_token: Option<String>,
    pub command: Command,
    /// Whether the previous frame's BEV was used.
    pub history: bool,
    /// [6, 2] selected plan (cumulative positions, m).
    pub trajectory: Vec<f32>,
    /// [3, 6, 2] all modes.
    pub trajectories: Vec<f32>,
    /// Wall time: image decode + pre-processing (on the loader thread, overlapped with the previous
    /// frame's run), model run, writing outputs (ms).
    pub load_ms: f64,
    pub run_ms: f64,
    pub write_ms: f64,
    pub output: PathBuf,
    pub pngs: Option<viz::FramePngs>,
    /// A warning about the input (can_bus slots 3–6 not [w, w, w, w]), if any.
    pub warning: Option<String>,
}

fn pairs(v: &[f32]) -> Vec<[f32; 2]> {
    v.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

impl FrameReport {
    /// The JSON line: token, command, selected trajectory, all modes, timing.
    pub fn to_json(&self) -> Value {
        json!({
            "frame": self.index,
            "token": self.token,
            "scene_token": self.scene_token,
            "command": self.command.name(),
            "k_cmd": self.command.index(),
            "history": self.history,
            "trajectory": pairs(&self.trajectory),
            "trajectories": self.trajectories.chunks_exact(12).map(pairs).collect::<Vec<_>>(),
            "timing_ms": { "load": self.load_ms, "run": self.run_ms, "write": self.write_ms,
                           "total": self.load_ms + self.run_ms + self.write_ms },
            "output": self.output.display().to_string(),
        })
    }
}

/// A token made safe as a file name.
pub fn file_stem_for(token: &str) -> String {
    let s: String =
        token.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    if s.is_empty() || s.starts_with('.') {
        format!("frame{s}")
    } else {
        s
    }
}

/// Run every frame of `scene` through `session`, writing into `out` (created if needed).
/// `on_frame` is called after each frame (progress, printing).
pub fn run_scene(
    session: &mut Session,
    scene: &Scene,
    out: &Path,
    png: bool,
    mut on_frame: impl FnMut(&FrameReport),
) -> Result<Vec<FrameReport>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(format!("creating {}", out.display()), e))?;
    let jsonl_path = out.join("results.jsonl");
    // Committed (renamed into place) only after the last frame: a failed run leaves no results.jsonl.
    let mut jsonl =
        AtomicFile::create(&jsonl_path).map_err(|e| Error::io(format!("creating {}", jsonl_path.display()), e))?;
    let mut reports = Vec::with_capacity(scene.frames.len());
    let mut predictions = serde_json::Map::new();
    // Frame i + 1 is decoded and pre-processed on a second thread while frame i runs: on a GPU the
    // six images can take longer than the model (~10 ms). A load error surfaces at its own frame, after the
    // frames before it are written, as in a sequential loop.
    let load = |i: usize| {
        let t0 = Instant::now();
        let lf = load_frame(scene, i, png);
        (lf, t0.elapsed().as_secs_f64() * 1e3)
    };
    std::thread::scope(|s| -> Result<()> {
        let mut next = (!scene.frames.is_empty()).then(|| s.spawn(move || load(0)));
        for (i, sf) in scene.frames.iter().enumerate() {
            let loader = next.take().expect("frame i was being loaded");
            let (lf, load_ms) = loader.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            let lf = lf?;
            next = (i + 1 < scene.frames.len()).then(|| s.spawn(move || load(i + 1)));
            let t1 = Instant::now();
            let o = session.run(&lf.frame).map_err(|e| e.context(format!("frame {i} (token '{}')", sf.token)))?;
            let t2 = Instant::now();
            let stem = file_stem_for(&sf.token);
            let output = out.join(format!("{stem}.out.safetensors"));
            write_output_bundle(&output, &o)?;
            let pngs = if png {
                let front = lf.front_image.as_ref().map(|img| (img, &lf.front_lidar2img_original));
                Some(viz::write_frame_pngs(out, &stem, &o.token_attention, &o.trajectories, o.k_cmd, front)?)
            } else {
                None
            };
            let t3 = Instant::now();
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            let report = FrameReport {
                index: i,
                token: sf.token.clone(),
                scene_token: sf.scene_token.clone(),
                command: Command::from_index(o.k_cmd).unwrap_or(sf.command),
                history: o.history,
                trajectory: o.trajectory.clone(),
                trajectories: o.trajectories.clone(),
                load_ms,
                run_ms: ms(t1, t2),
                write_ms: ms(t2, t3),
                output,
                pngs,
                warning: can_bus_rotation_warning(&format!("frame {i} (token '{}')", sf.token), &sf.can_bus),
            };
            writeln!(jsonl, "{}", report.to_json())
                .map_err(|e| Error::io(format!("writing {}", jsonl_path.display()), e))?;
            predictions.insert(sf.token.clone(), json!(pairs(&o.trajectory)));
            on_frame(&report);
            reports.push(report);
        }
        Ok(())
    })?;
    let pred_path = out.join("predictions.json");
    let text = serde_json::to_string_pretty(&json!({ "predictions": predictions })).expect("JSON of plain values");
    write_atomic(&pred_path, text.as_bytes()).map_err(|e| Error::io(format!("writing {}", pred_path.display()), e))?;
    jsonl.commit().map_err(|e| Error::io(format!("writing {}", jsonl_path.display()), e))?;
    Ok(reports)
}
