//! Issue 9 on the whole engine (full-size seed-7 frames, tests/README.md):
//! * device loss: a first engine's device is destroyed, its session reports `Error::DeviceLost`, it
//!   is dropped, and a second engine built in the same process runs frame 1 correctly;
//! * soak (`ssr_gpu::soak`, as `ssr-gpu soak`): 3 frames over 2 scenes and frame 1 again after a
//!   reset on the second engine, with its bit-identity checks and memory report. It runs while the
//!   shared state is built, before any other test of this binary can start, so that its memory
//!   samples see no other test's allocations; its first frame is the reference of the others;
//! * concurrency and determinism (two sessions of one engine on two threads, bit-identical to the
//!   single-threaded run) are tested once, through the C ABI (tests/capi.rs) and the Python module
//!   (python/tests/test_engine.py), which both run `Session::run` from two threads: the same claim
//!   here cost 2 more full frames (issue 27);
//! * output check: a NaN weight (loaded through the unchecked path, since the strict loader names
//!   it) makes the frame `Error::NonFiniteOutput`, never `Outputs`;
//! * limits too small for the engine: a typed error at engine build.
//!
//! Cost: 5 full frames (4 in the soak, the NaN one) and 3 engine builds with their pipeline
//! compiles (two of them run frames).

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use ssr_gpu::engine::{Engine, EngineOptions, Frame, Outputs};
use ssr_gpu::soak::{SoakOptions, SoakReport};
use ssr_gpu::synthetic::{generate_frame, write_weights_safetensors, Recipe};
use ssr_gpu::weights::Weights;
use ssr_gpu::{DeviceOptions, Error};

fn case_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7")
}

/// What the soak run is asked for: 3 frames over 2 scenes (scene 0: frame 1; scene 1: frame 1,
/// then frame 2 with history), the tolerances of `ssr-gpu soak`'s defaults.
const SOAK: SoakOptions =
    SoakOptions { frames: 3, scenes: 2, every: 0, host_tolerance: 64 << 20, gpu_tolerance: 1 << 20, stop: None };

struct Shared {
    _dir: tempfile::TempDir,
    weights: PathBuf,
    recipe: Recipe,
    /// Built after the first engine's device was lost and the first engine dropped.
    engine: Engine,
    /// What the first engine's session returned after `device.destroy()`.
    lost: Result<Outputs, Error>,
    /// The soak on `engine`.
    soak: Result<SoakReport, Error>,
    /// Frame 1 through `engine`, single-threaded: the soak's first frame.
    reference: Option<Outputs>,
}

impl Shared {
    fn frame(&self, name: &str) -> Frame {
        let f = generate_frame(self.recipe.frame(name).unwrap(), self.recipe.seed).unwrap();
        Frame::from(f)
    }
    fn reference(&self) -> &Outputs {
        self.reference.as_ref().unwrap_or_else(|| panic!("the soak's first frame failed: {:?}", self.soak))
    }
}

fn shared() -> &'static Shared {
    static SHARED: OnceLock<Shared> = OnceLock::new();
    SHARED.get_or_init(|| {
        let recipe = Recipe::load(case_dir().join("recipe.json")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let weights = dir.path().join("weights.safetensors");
        write_weights_safetensors(&recipe, &weights).unwrap();
        let frame = |name: &str| Frame::from(generate_frame(recipe.frame(name).unwrap(), recipe.seed).unwrap());
        let frame1 = frame("frame1");

        let t = Instant::now();
        let first = Engine::new(&weights, EngineOptions::default()).unwrap();
        let mut session = first.session().unwrap();
        first.context().device.destroy();
        let lost = session.run(&frame1);
        drop(session);
        drop(first);
        eprintln!("first engine built and lost in {:.1} s", t.elapsed().as_secs_f64());

        let t = Instant::now();
        let engine = Engine::new(&weights, EngineOptions::default()).unwrap();
        let mut reference = None;
        let soak = ssr_gpu::soak::run(
            &engine,
            &[frame1, frame("frame2")],
            &SOAK,
            |s| eprintln!("soak: {}", s.line()),
            |i, o| {
                if i == 0 {
                    reference = Some(o.clone());
                }
            },
        );
        eprintln!("second engine built and the soak run in {:.1} s", t.elapsed().as_secs_f64());
        Shared { _dir: dir, weights, recipe, engine, lost, soak, reference }
    })
}

#[test]
fn engine_rebuilds_after_device_loss() {
    let s = shared();
    match &s.lost {
        Err(Error::DeviceLost(why)) => eprintln!("lost: {why}"),
        Err(other) => panic!("expected DeviceLost from the destroyed engine, got {other:?}"),
        Ok(_) => panic!("a destroyed device returned outputs"),
    }
    // The rebuilt engine's frame 1 matches the float64 reference plan (the f32 bounds of
    // end_to_end.rs; NaN never passes).
    let g = Weights::open_unchecked(&case_dir().join("golden.safetensors")).unwrap();
    let want = g.get_f32("frame1.trajectory").unwrap();
    let e = common::errors(&s.reference().trajectory, &want);
    eprintln!("rebuilt engine, frame1 trajectory: {e}");
    assert!(e.l2 < 2e-5 && e.max < 5e-5 && e.max_abs < 3e-6, "rebuilt engine: frame1 trajectory {e}");
}

/// `ssr-gpu soak`'s library run, 3 frames over 2 scenes: both bit-identity checks (scene 1's first
/// frame and the repeat after the reset, each equal to frame 0 in every bit) passed, the memory
/// report has a sample at the start, after frame 1, at warm-up (after frame 3, the first frame
/// with history) and at the end, each with host and (on Vulkan) GPU figures, and nothing grew
/// beyond the tolerances after warm-up.
#[test]
fn soak_three_frames_over_two_scenes() {
    let s = shared();
    let r = s.soak.as_ref().unwrap_or_else(|e| panic!("soak failed: {e}"));
    eprintln!("soak report: {}", serde_json::to_string(r).unwrap());
    assert_eq!((r.frames, r.scene_changes, r.identical_checks), (4, 1, 2), "{r:?}");
    let done: Vec<usize> = r.samples.iter().map(|m| m.frames_done).collect();
    assert_eq!(done, [0, 1, 3, 4], "memory samples");
    let vulkan = s.engine.context().adapter_info.backend == wgpu::Backend::Vulkan;
    for m in &r.samples {
        assert!(m.host_rss_bytes.is_some_and(|b| b > 0) && m.host_hwm_bytes.is_some(), "{m:?}");
        if vulkan {
            assert!(m.gpu_allocated_bytes.is_some_and(|b| b > 0) && m.gpu_reserved_bytes.is_some(), "{m:?}");
        }
    }
    assert!(r.host_growth_bytes <= SOAK.host_tolerance as i64, "{r:?}");
    assert_eq!(r.gpu_growth_bytes.is_some(), vulkan, "{r:?}");
    assert!(r.gpu_growth_bytes.unwrap_or(0) <= SOAK.gpu_tolerance as i64, "{r:?}");
    assert!(r.median_frame_ms > 0.0 && r.wall_s > 0.0, "{r:?}");
}

/// A soak asked to stop (`ssr-gpu soak` asks on SIGINT) ends before its next frame with
/// `Error::Interrupted`, naming the frame and the last memory sample. Asked at the start sample
/// (before frame 0: the check is the same before every frame), so no frame runs.
#[test]
fn soak_stops_between_frames_when_asked() {
    let s = shared();
    let stop = ssr_gpu::io::scene_run::StopFlag::new();
    let opts = SoakOptions { stop: Some(stop.clone()), ..SOAK };
    let mut frames_run = 0;
    let r = ssr_gpu::soak::run(
        &s.engine,
        &[s.frame("frame1")],
        &opts,
        |m| {
            if m.frames_done == 0 {
                stop.request();
            }
        },
        |_, _| frames_run += 1,
    );
    match r {
        Err(Error::Interrupted(m)) => {
            assert!(m.contains("soak stopped before frame 0 of 3") && m.contains("last memory sample"), "{m}")
        }
        other => panic!("expected Error::Interrupted, got {other:?}"),
    }
    assert_eq!(frames_run, 0);
}

/// The last encoder LayerNorm's bias: a NaN there reaches one channel of every BEV cell directly
/// (a NaN earlier in the backbone can be flushed to 0 by ReLU's `max`, whose NaN handling WGSL
/// leaves to the implementation).
const NAN_KEY: &str = "pts_bbox_head.transformer.encoder.layers.2.norms.2.bias";

/// A copy of the weights file with `weights[key][index] = NaN` (patched in place in the data).
fn weights_with_nan(src: &Path, dst: &Path, key: &str, index: usize) {
    let mut bytes = std::fs::read(src).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert_eq!(header[key]["dtype"], "F32");
    let at = 8 + n + header[key]["data_offsets"][0].as_u64().unwrap() as usize + 4 * index;
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(dst, bytes).unwrap();
}

#[test]
fn non_finite_output_is_an_error_never_outputs() {
    let s = shared();
    let path = s._dir.path().join("nan.safetensors");
    weights_with_nan(&s.weights, &path, NAN_KEY, 100);
    // The strict loader names the tensor...
    let e = Engine::new(&path, EngineOptions::default()).unwrap_err().to_string();
    assert!(e.contains(NAN_KEY) && e.contains("NaN"), "{e}");
    // ...so bypass it (the unchecked path) to get NaN onto the GPU.
    let engine = Engine::from_weights(&Weights::open_unchecked(&path).unwrap(), EngineOptions::default()).unwrap();
    let mut session = engine.session().unwrap();
    match session.run(&s.frame("frame1")) {
        Err(Error::NonFiniteOutput(m)) => {
            eprintln!("{m}");
            assert!(m.contains("10000 of 2560000 values of") && m.contains("bev"), "{m}");
        }
        Err(other) => panic!("expected NonFiniteOutput, got {other:?}"),
        Ok(o) => panic!("non-finite outputs were returned (trajectory {:?})", o.trajectory),
    }
    // A failed frame leaves no history behind (prev_bev may hold its BEV now).
    assert!(!session.has_history(), "history kept after a failed frame");
}

#[test]
fn engine_build_with_limits_too_small_is_a_typed_error() {
    let s = shared();
    let limits = wgpu::Limits { max_storage_buffer_binding_size: 64 << 20, ..s.engine.context().device.limits() };
    let opts =
        EngineOptions { device: DeviceOptions { limits: Some(limits), ..Default::default() }, ..Default::default() };
    match Engine::new(&s.weights, opts) {
        Err(Error::AdapterLimit { details, .. }) => {
            assert!(details.contains("max_storage_buffer_binding_size"), "{details}")
        }
        Err(other) => panic!("expected AdapterLimit, got {other:?}"),
        Ok(_) => panic!("an engine was built on a device with a 64 MiB binding limit"),
    }
}
