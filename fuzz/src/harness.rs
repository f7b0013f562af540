//! What each fuzz target does with one input, shared by the targets in `fuzz_targets/` and by
//! `tests/fuzz_regressions.rs` (which includes this file by path), so a saved crash input is
//! replayed through exactly the code the fuzzer ran.
//!
//! Every function returns the outcome of each step, `Ok(())` or the error's message. The contract
//! under test: each step returns (a typed error or `Ok`) — no panic, abort, hang or runaway
//! allocation. Building the message is part of the step (users see it).

use std::path::Path;
use std::sync::OnceLock;

use ssr_gpu::engine::validate;
use ssr_gpu::io::frame_bundle::parse_frame_bundle;
use ssr_gpu::io::scene::{project, Scene, SceneOptions};
use ssr_gpu::model::keys::{model_keys, KeyGroup, KeySpec};
use ssr_gpu::weights::{Dtype, LoadOptions, Weights};

/// The name inputs get in error messages.
pub const WEIGHTS_LABEL: &str = "fuzz.safetensors";
pub const FRAME_BUNDLE_LABEL: &str = "fuzz.frame.safetensors";
pub const SCENE_LABEL: &str = "fuzz/scene.json";

/// Outcome of one step: `Err` holds the error's message.
pub type Step = Result<(), String>;

fn key_table() -> &'static [KeySpec] {
    static KEYS: OnceLock<Vec<KeySpec>> = OnceLock::new();
    KEYS.get_or_init(model_keys)
}

/// The two smallest keys of each group of the model's table (by element count, then name). A
/// complete file for the full table is 140 MB, far past any fuzz input; against this table a
/// few-kB input can pass every check, so the success path and the value scan get fuzzed too.
pub fn small_key_table() -> &'static [KeySpec] {
    static KEYS: OnceLock<Vec<KeySpec>> = OnceLock::new();
    KEYS.get_or_init(|| {
        let mut keys = model_keys();
        keys.sort_by_key(|k| (k.group, k.shape.iter().product::<usize>(), k.name.clone()));
        KeyGroup::ALL.iter().flat_map(|&g| keys.iter().filter(move |k| k.group == g).take(2).cloned()).collect()
    })
}

/// Bytes → the strict loader (container, key table, shapes, dtypes, non-finite scan), against the
/// model's table and [`small_key_table`], with and without the Future Feature Predictor; then the container-only loader with every tensor read
/// back as f32 (the path frame bundles and `info` take).
pub fn weights(data: &[u8]) -> Vec<Step> {
    let label = Path::new(WEIGHTS_LABEL);
    let mut steps = Vec::new();
    for (table, future_predictor) in
        [(key_table(), false), (key_table(), true), (small_key_table(), false), (small_key_table(), true)]
    {
        let opts = LoadOptions { future_predictor };
        steps.push(match Weights::from_bytes(label, data.to_vec(), table, &opts) {
            Ok(w) => {
                let _ = w.summary().to_string();
                Ok(())
            }
            Err(e) => {
                let _ = e.problems();
                Err(e.to_string())
            }
        });
    }
    steps.push(match Weights::from_bytes_unchecked(label, data.to_vec()) {
        Ok(w) => {
            let _ = w.summary().to_string();
            let names: Vec<String> = w.names().map(str::to_string).collect();
            names.iter().try_for_each(|name| {
                let view = w.get(name).map_err(|e| e.to_string())?;
                let values = view.to_f32();
                // A tensor read back must have the element count its shape says.
                if matches!(view.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16 | Dtype::I64)
                    && values.len() != view.numel()
                {
                    panic!("tensor `{name}`: {} values for shape {:?}", values.len(), view.shape);
                }
                Ok(())
            })
        }
        Err(e) => Err(e.to_string()),
    });
    steps
}

/// Bytes → the frame-bundle reader and, for a bundle that reads, the frame validation that
/// `Session::run` does first (finiteness, one-hot command).
pub fn frame_bundle(data: &[u8]) -> Vec<Step> {
    match parse_frame_bundle(Path::new(FRAME_BUNDLE_LABEL), data.to_vec()) {
        Ok(frame) => vec![Ok(()), validate(&frame).map(|_| ()).map_err(|e| e.to_string())],
        Err(e) => vec![Err(e.to_string())],
    }
}

/// Text → the scene.json parser (strict, and with `require_cameras = false`; image files are not
/// checked) and, for each camera of a scene that parses, lidar2img for the nuScenes image size,
/// a 1×1 and a 2³²−1-pixel image and the original pixels, then one projection. A lidar2img
/// returned as `Ok` must be finite.
/// Bytes that are not UTF-8 never reach the parser (scene.json is read with `read_to_string`).
pub fn scene_json(data: &[u8]) -> Vec<Step> {
    let Ok(text) = std::str::from_utf8(data) else {
        return Vec::new();
    };
    let mut steps = Vec::new();
    for require_cameras in [true, false] {
        let opts = SceneOptions { require_cameras, check_images: false };
        let scene = match Scene::parse_str(text, Path::new("scene"), SCENE_LABEL, opts) {
            Ok(s) => s,
            Err(e) => {
                steps.push(Err(e.to_string()));
                continue;
            }
        };
        steps.push(Ok(()));
        for frame in &scene.frames {
            for cam in &frame.cameras {
                let _ = scene.image_path(cam);
                for (w, h) in [(1600, 900), (1, 1), (u32::MAX, u32::MAX)] {
                    let projected = cam.lidar2img(w, h).map(|m| {
                        // A matrix handed out as Ok must be usable: finite in every entry.
                        if m.iter().flatten().any(|v| !v.is_finite()) {
                            panic!("camera {}: lidar2img for {w}×{h} is not finite: {m:?}", cam.name);
                        }
                        let _ = project(&m, [1.0, 2.0, 0.5]);
                    });
                    steps.push(projected.map_err(|e| e.to_string()));
                }
                steps.push(cam.lidar2img_original().map(|_| ()).map_err(|e| e.to_string()));
            }
        }
    }
    steps
}
