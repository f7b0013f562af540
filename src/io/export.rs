//! `ssr-gpu export --scene DIR --out OUT`: every frame of a scene directory turned into the frame
//! bundle (io.md §2) the model is fed — images decoded and pre-processed exactly as `infer --scene`
//! does it ([`load_frame`]), `lidar2img` for the resized image, the absolute `can_bus`, the one-hot
//! `command` and the `scene_token` — so that `infer --tensors OUT/*.safetensors` computes what
//! `infer --scene DIR` computes, bit for bit.
//!
//! File names are `OUT/<index>_<token>.safetensors`, the frame's position in `scene.json` first
//! (zero-padded): a shell glob then lists the bundles in scene order, which the temporal state
//! needs (nuScenes tokens are random hex, so bare token names would run the frames shuffled).
//!
//! All or nothing: the bundles are written into a hidden staging directory inside OUT and moved
//! into place only after the last frame succeeded; a bad image in frame k leaves OUT as it was.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{json, Value};

use super::frame_bundle::write_frame_bundle;
use super::preprocess::load_frame;
use super::scene::{can_bus_rotation_warning, Scene};
use super::scene_run::file_stem_for;
use crate::error::{Error, Result};

/// What one exported frame produced.
#[derive(Clone, Debug)]
pub struct ExportReport {
    pub index: usize,
    pub token: String,
    pub scene_token: Option<String>,
    /// Final path of the bundle (valid once [`export_scene`] returned Ok).
    pub output: PathBuf,
    /// (W, H) of each camera image as decoded.
    pub image_sizes: [(u32, u32); 6],
    /// Decode + pre-processing wall time (ms).
    pub load_ms: f64,
    /// Bundle write wall time (ms).
    pub write_ms: f64,
    /// A warning about the input (can_bus slots 3–6 not [w, w, w, w]), if any.
    pub warning: Option<String>,
}

impl ExportReport {
    pub fn to_json(&self) -> Value {
        json!({
            "frame": self.index,
            "token": self.token,
            "scene_token": self.scene_token,
            "output": self.output.display().to_string(),
            "image_sizes": self.image_sizes.iter().map(|(w, h)| [w, h]).collect::<Vec<_>>(),
            "timing_ms": { "load": self.load_ms, "write": self.write_ms },
        })
    }
}

/// Bundle file name of frame `index` of `n`: `<index>_<token>.safetensors`, index zero-padded to
/// at least 4 digits (enough for `n`) so that lexical order is scene order.
pub fn bundle_name(index: usize, n: usize, token: &str) -> String {
    let width = n.saturating_sub(1).to_string().len().max(4);
    format!("{index:0width$}_{}.safetensors", file_stem_for(token))
}

/// Removes the staging directory unless disarmed.
struct Staging(Option<PathBuf>);
impl Drop for Staging {
    fn drop(&mut self) {
        if let Some(d) = self.0.take() {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// Export every frame of `scene` into `out` (created if needed). `on_frame` is called after each
/// frame is staged (progress); the files appear under their final names only when all succeeded.
pub fn export_scene(scene: &Scene, out: &Path, mut on_frame: impl FnMut(&ExportReport)) -> Result<Vec<ExportReport>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(format!("creating {}", out.display()), e))?;
    let stage_dir = out.join(format!(".ssr-gpu-export.{}.tmp", std::process::id()));
    let _ = std::fs::remove_dir_all(&stage_dir);
    std::fs::create_dir(&stage_dir).map_err(|e| Error::io(format!("creating {}", stage_dir.display()), e))?;
    let mut staging = Staging(Some(stage_dir.clone()));
    let n = scene.frames.len();
    let mut reports = Vec::with_capacity(n);
    for (i, sf) in scene.frames.iter().enumerate() {
        let t0 = Instant::now();
        let lf = load_frame(scene, i, false)?;
        let t1 = Instant::now();
        let name = bundle_name(i, n, &sf.token);
        write_frame_bundle(&stage_dir.join(&name), &lf.frame)
            .map_err(|e| e.context(format!("frame {i} (token '{}')", sf.token)))?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let report = ExportReport {
            index: i,
            token: sf.token.clone(),
            scene_token: sf.scene_token.clone(),
            output: out.join(&name),
            image_sizes: lf.image_sizes,
            load_ms: ms(t0, t1),
            write_ms: ms(t1, Instant::now()),
            warning: can_bus_rotation_warning(&format!("frame {i} (token '{}')", sf.token), &sf.can_bus),
        };
        on_frame(&report);
        reports.push(report);
    }
    for r in &reports {
        let staged = stage_dir.join(r.output.file_name().expect("bundle name"));
        std::fs::rename(&staged, &r.output)
            .map_err(|e| Error::io(format!("moving {} to {}", staged.display(), r.output.display()), e))?;
    }
    std::fs::remove_dir(&stage_dir).map_err(|e| Error::io(format!("removing {}", stage_dir.display()), e))?;
    staging.0 = None;
    Ok(reports)
}
