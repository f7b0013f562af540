//! The whole model through the public API against the seed-7 goldens (tests/README.md): frames 1
//! and 2 through ONE session (frame 2 uses frame 1's BEV), a second session of the same engine
//! running frame 3 (another scene) between them (sessions must not share state), a second engine
//! start from the saved pipeline cache, the GPU class's configuration (from a corrupt pipeline
//! cache), input validation with typed errors, and the `ssr-gpu infer` command line; frames 1 and
//! 2 through `ssr-gpu infer --precision f16` against the same goldens with the f16 bounds. The two
//! command-line runs are shared with the Python module's tests (tests/shared_runs.json).
//!
//! Every tensor of a golden frame is compared (the engine dumps the encoder intermediates too), or
//! the test fails: only the CPU-side geometry keys are left to tests/bev_encoder.rs. Bounds are a
//! small factor above the measured errors (README: fp32 ≤ 5.4e-6, f16 ≤ 1.3e-3), on both the
//! whole-tensor L2 ratio and max|err| / max|ref|.
//!
//! Cost: the tests run 8 full frames (~286 GFLOP each; 15–30 s per frame on lavapipe; the GPU
//! class's tiles several times that) and two backbones on two cameras: 3 frames through the
//! library (two sessions), 2 through the `infer --tensors` command line, 2 through
//! `infer --precision f16`, 1 with the GPU class's configuration.

mod common;
use common::{errors, Errors};

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ssr_gpu::engine::{CacheDir, ConvAlgo, Engine, EngineOptions, Frame, Precision, Session, WinogradTile};
use ssr_gpu::synthetic::{generate_frame, write_frame_safetensors, write_weights_safetensors, Recipe};
use ssr_gpu::weights::Weights;
use ssr_gpu::Error;

fn case_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7")
}

struct Case {
    dir: tempfile::TempDir,
    recipe: Recipe,
    engine: Engine,
}

impl Case {
    fn weights_path(&self) -> PathBuf {
        self.dir.path().join("weights.safetensors")
    }
    fn frame(&self, name: &str) -> Frame {
        let f = generate_frame(self.recipe.frame(name).unwrap(), self.recipe.seed).unwrap();
        Frame::from(f)
    }
}

/// Every intermediate the goldens hold: with these, each golden tensor of frames 1–3 has an engine
/// output to be compared with (frames 2–3 `can_bus_mlp` included, which no other default test
/// checks).
const CASE_DUMPS: [&str; 9] = [
    "img_feats",
    "bev_layer0",
    "bev_layer1",
    "scene_tokens_decoded",
    "ego_fut_preds",
    "can_bus_mlp",
    "q0",
    "layer0_tsa_out",
    "layer0_sca_out",
];

/// Golden keys that are not engine outputs: the CPU-side state machine and point sampling, compared
/// by tests/bev_encoder.rs (`geometry_and_state_match_golden`).
const CPU_SIDE_KEYS: [&str; 5] = ["can_bus_modified", "shift", "reference_points_cam", "bev_mask", "hit_count"];

/// What every golden frame must hold (a regenerated golden without one of them fails here).
const REQUIRED_KEYS: [&str; 8] = [
    "bev",
    "scene_tokens",
    "token_attention",
    "trajectories",
    "trajectory",
    "future_bev",
    "ego_fut_preds",
    "scene_tokens_decoded",
];

/// Weights written once per test binary from the recipe; one engine with the FFP and the dumps.
fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let recipe = Recipe::load(case_dir().join("recipe.json")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let wp = dir.path().join("weights.safetensors");
        write_weights_safetensors(&recipe, &wp).unwrap();
        let engine = Engine::new(&wp, case_options(dir.path(), Precision::F32)).unwrap();
        eprintln!("engine: {engine:?}");
        Case { dir, recipe, engine }
    })
}

/// The case engine's options: FFP, every dump, `precision`, and its own pipeline cache in
/// `dir`/cache.
fn case_options(dir: &Path, precision: Precision) -> EngineOptions {
    EngineOptions {
        future_bev: true,
        dumps: CASE_DUMPS.map(String::from).to_vec(),
        precision,
        cache: CacheDir::Dir(dir.join("cache")),
        ..Default::default()
    }
}

/// The golden file: (subsampled tensor, full shape, axis/stride of the subsample).
struct Goldens {
    w: Weights,
    index: serde_json::Value,
}

impl Goldens {
    fn load() -> Self {
        let w = Weights::open_unchecked(&case_dir().join("golden.safetensors")).unwrap();
        let index = serde_json::from_str(&w.metadata()["index"]).unwrap();
        Goldens { w, index }
    }
    /// The tensor names the golden holds for `frame`, sorted.
    fn names(&self, frame: &str) -> Vec<String> {
        let prefix = format!("{frame}.");
        let mut v: Vec<String> =
            self.index.as_object().unwrap().keys().filter_map(|k| k.strip_prefix(&prefix).map(String::from)).collect();
        v.sort();
        v
    }
    /// Golden `frame.name` and the same subsample of `full`; a name the golden lacks is an error.
    fn pair(&self, frame: &str, name: &str, full: &[f32]) -> Result<(Vec<f32>, Vec<f32>), String> {
        let key = format!("{frame}.{name}");
        let want = self.w.get_f32(&key).map_err(|e| format!("{key}: not in the golden ({e})"))?.into_owned();
        let e = &self.index[&key];
        let shape: Vec<usize> =
            e["full_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        if full.len() != shape.iter().product::<usize>() {
            return Err(format!("{key}: {} values, the golden's full shape is {shape:?}", full.len()));
        }
        let got = match (e.get("axis").and_then(|a| a.as_u64()), e.get("stride").and_then(|s| s.as_u64())) {
            (Some(axis), Some(stride)) => take_strided(full, &shape, axis as usize, stride as usize),
            _ => full.to_vec(),
        };
        Ok((got, want))
    }
}

/// np.take(x, range(0, n, stride), axis).
fn take_strided(x: &[f32], shape: &[usize], axis: usize, stride: usize) -> Vec<f32> {
    let outer: usize = shape[..axis].iter().product();
    let n = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    let mut out = Vec::new();
    for o in 0..outer {
        for i in (0..n).step_by(stride) {
            let b = (o * n + i) * inner;
            out.extend_from_slice(&x[b..b + inner]);
        }
    }
    out
}

/// Largest relative errors of any tensor (the two measures of [`Errors`]) and largest |error| of a
/// trajectory way-point (m).
#[derive(Clone, Copy, Debug)]
struct Bounds {
    l2: f64,
    max: f64,
    trajectory_m: f64,
}

/// The f32 engine: measured on lavapipe ≤ 5.4e-6 L2 (README), ≤ 1.9e-5 max|err|/max|ref|
/// (frame2.scene_tokens) and ≤ 0.95 µm; asserted at about 3x that.
const FP32_BOUNDS: Bounds = Bounds { l2: 2e-5, max: 5e-5, trajectory_m: 3e-6 };
/// The f16 engine (issue 8): measured on lavapipe ≤ 1.3e-3 L2, ≤ 2.4e-3 max|err|/max|ref|
/// (token_attention) and ≤ 0.35 mm; asserted at about 3x that.
const F16_BOUNDS: Bounds = Bounds { l2: 5e-3, max: 7.5e-3, trajectory_m: 1e-3 };
/// img_feats of an f32 engine, whichever conv algorithm (issue 19): L2 against the float64 golden.
const IMG_FEATS_FP32_REL: f64 = 1e-5;

/// Compare one output tensor with its golden: the measured errors, or why it fails.
fn compare(g: &Goldens, frame: &str, name: &str, full: &[f32], bounds: Bounds) -> Result<Errors, String> {
    let (got, want) = g.pair(frame, name, full)?;
    let e = errors(&got, &want);
    eprintln!("{frame}.{name}: {e} ({} values)", got.len());
    if !(e.l2 < bounds.l2 && e.max < bounds.max) {
        return Err(format!("{frame}.{name}: {e}; bounds {:e} (L2), {:e} (max)", bounds.l2, bounds.max));
    }
    if name.starts_with("trajector") && !(e.max_abs < bounds.trajectory_m) {
        return Err(format!("{frame}.{name}: max error {:e} m, bound {:e} m", e.max_abs, bounds.trajectory_m));
    }
    Ok(e)
}

fn check_frame(
    g: &Goldens,
    session: &mut Session,
    case: &Case,
    name: &str,
    want_history: bool,
) -> ssr_gpu::engine::Outputs {
    check_frame_within(g, &case.engine, session, case, name, want_history, FP32_BOUNDS)
}

/// (name, values) of every output of a frame of the case engine: the returned tensors (with
/// `future_bev`) and the dumps.
fn output_tensors(out: &ssr_gpu::engine::Outputs) -> Vec<(&str, &[f32])> {
    let mut tensors: Vec<(&str, &[f32])> = vec![
        ("bev", &out.bev),
        ("scene_tokens", &out.scene_tokens),
        ("token_attention", &out.token_attention),
        ("trajectories", &out.trajectories),
        ("trajectory", &out.trajectory),
        ("future_bev", out.future_bev.as_deref().unwrap()),
    ];
    tensors.extend(out.dumps.iter().map(|(d, (_, v))| (d.as_str(), v.as_slice())));
    tensors
}

/// Every bound of [`compare`] on every tensor the golden has for frame `name`, a golden tensor
/// without an engine output and a required tensor missing from the golden, as failure lines.
fn golden_failures(g: &Goldens, name: &str, out: &ssr_gpu::engine::Outputs, bounds: Bounds) -> Vec<String> {
    golden_failures_of(g, name, &output_tensors(out), bounds, true)
}

/// [`golden_failures`] of `tensors` (name, values); with `every` false, a golden tensor that
/// `tensors` lacks is not a failure (a bundle written with some of the dumps).
fn golden_failures_of(g: &Goldens, name: &str, tensors: &[(&str, &[f32])], bounds: Bounds, every: bool) -> Vec<String> {
    let golden = g.names(name);
    let mut failures: Vec<String> = REQUIRED_KEYS
        .iter()
        .filter(|k| !golden.iter().any(|n| n == *k))
        .map(|k| format!("{name}.{k}: missing from the golden (regenerate it: tests/README.md)"))
        .collect();
    for t in golden.iter().filter(|t| !CPU_SIDE_KEYS.contains(&t.as_str())) {
        match tensors.iter().find(|(n, _)| n == t) {
            Some((_, full)) => failures.extend(compare(g, name, t, full, bounds).err()),
            None if every => {
                failures.push(format!("{name}.{t}: in the golden, but the engine returned no such tensor"))
            }
            None => {}
        }
    }
    failures
}

/// Shared command-line run `run` (tests/shared_runs.json: `ssr-gpu infer --tensors` on the seed-7
/// frames, reused by the Python module's tests of this suite run) against the goldens: every tensor
/// of every bundle that the golden has, within `bounds`; with `every`, also every golden tensor of
/// the frame. Returns the bundles' metadata, per frame.
fn shared_cli_run_failures(run: &str, bounds: Bounds, every: bool) -> (Vec<String>, Vec<serde_json::Value>) {
    let case = case();
    let g = Goldens::load();
    let frames_dir = case.dir.path().join(format!("{run}-frames"));
    std::fs::create_dir_all(&frames_dir).unwrap();
    let (names, _) = common::shared_run::run_spec(run);
    for name in &names {
        let f = generate_frame(case.recipe.frame(name).unwrap(), case.recipe.seed).unwrap();
        write_frame_safetensors(&f, &frames_dir.join(format!("{name}.safetensors"))).unwrap();
    }
    let out_dir =
        common::shared_run::infer_tensors(env!("CARGO_BIN_EXE_ssr-gpu"), run, &case.weights_path(), &frames_dir);
    let (mut failures, mut meta) = (Vec::new(), Vec::new());
    for name in &names {
        let w = Weights::open_unchecked(&out_dir.join(format!("{name}.out.safetensors"))).unwrap();
        let values: Vec<(String, Vec<f32>)> =
            w.names().map(|t| (t.to_string(), w.get_f32(t).unwrap().into_owned())).collect();
        let tensors: Vec<(&str, &[f32])> = values.iter().map(|(n, v)| (n.as_str(), v.as_slice())).collect();
        for t in REQUIRED_KEYS {
            if !tensors.iter().any(|(n, _)| *n == t) {
                failures.push(format!("cli {run} {name}: {t} not in the bundle"));
            }
        }
        failures.extend(
            golden_failures_of(&g, name, &tensors, bounds, every).into_iter().map(|f| format!("cli {run} {f}")),
        );
        meta.push(serde_json::to_value(w.metadata()).unwrap());
    }
    (failures, meta)
}

/// Run frame `name` (exactly one queue submit on the device) and compare every tensor the golden
/// has for it ([`golden_failures`]).
fn check_frame_within(
    g: &Goldens,
    engine: &Engine,
    session: &mut Session,
    case: &Case,
    name: &str,
    want_history: bool,
    bounds: Bounds,
) -> ssr_gpu::engine::Outputs {
    let ctx = engine.context();
    let submits = ctx.submits();
    let t0 = std::time::Instant::now();
    let out = session.run(&case.frame(name)).unwrap();
    let wall = t0.elapsed();
    // Counted at the device: a submit anywhere in the crate during the frame shows here. (The
    // other tests of this binary that share the case engine's device submit nothing.)
    let frame_submits = ctx.submits() - submits;
    assert_eq!(out.history, want_history, "{name}: history");
    let mut split: Vec<(String, f64)> = Vec::new();
    for (s, ns) in &out.stage_ns {
        let top = s.split('.').next().unwrap_or_default().to_string();
        match split.iter_mut().find(|(n, _)| *n == top) {
            Some(e) => e.1 += *ns as f64 * 1e-9,
            None => split.push((top, *ns as f64 * 1e-9)),
        }
    }
    eprintln!("{name}: wall {:.1} s; GPU by stage (s): {split:?}", wall.as_secs_f64());
    let mut failures = golden_failures(g, name, &out, bounds);
    if frame_submits != 1 {
        failures.push(format!("{name}: {frame_submits} queue submits on the device, one per frame expected"));
    }
    assert!(failures.is_empty(), "{failures:#?}");
    out
}

/// img_feats of frame 1 through the backbone + FPN alone, with each algorithm of the 3×3 stride-1
/// convs other than the default (implicit GEMM, Winograd F(2×2,3×3)), within 1e-5 relative of the
/// float64 golden (the fp32 engine's accuracy, issue 19), on two of the six cameras (the backbone
/// runs each camera on its own; the same kernel variants as a batch of six). The default,
/// `ConvAlgo::Auto` (F(4×4,3×3) at every such conv), is what every full frame of this suite runs,
/// and frame 1's img_feats is checked against the same golden there. Two thirds of a backbone
/// (~170–243 GFLOP for six cameras).
#[test]
fn seed7_img_feats_every_conv_algo() {
    use ssr_gpu::kernels::Graph;
    use ssr_gpu::model::backbone::BackboneWeights;
    let case = case();
    let g = Goldens::load();
    let gpu = common::gpu();
    let w = Weights::open_unchecked(&case.weights_path()).unwrap();
    // Cameras 0 (front) and 3 (back, the most BEV hits): their images, and the golden's slices.
    const CAMS: [usize; 2] = [0, 3];
    let [n, c, h, w_] = ssr_gpu::engine::IMG_SHAPE;
    assert_eq!(n, 6);
    // The cameras' slices of a [6, …] tensor.
    let cams = |v: &[f32]| -> Vec<f32> {
        let per = v.len() / n;
        CAMS.iter().flat_map(|&k| v[k * per..(k + 1) * per].iter().copied()).collect()
    };
    let img = cams(&case.frame("frame1").img);
    let want_full = g.w.get_f32("frame1.img_feats").unwrap();
    assert_eq!(want_full.len(), 6 * 256 * 12 * 20, "frame1.img_feats is stored whole");
    let want = cams(&want_full);
    let algos = [ConvAlgo::ImplicitGemm, ConvAlgo::Winograd(WinogradTile::F2)];
    // The default is the third algorithm: Winograd F(4×4) wherever it applies.
    for (cin, cout) in [(64, 64), (128, 128), (256, 256), (512, 512)] {
        assert_eq!(ConvAlgo::Auto.winograd_tile(3, 1, cin, cout), Some(WinogradTile::F4));
    }
    let mut failures = Vec::new();
    for algo in algos {
        let bw = BackboneWeights::load(
            &gpu.ctx,
            &w,
            &ssr_gpu::model::StageOptions { precision: Precision::F32, conv_algo: algo },
        )
        .unwrap();
        let mut graph = Graph::new(&gpu.ctx);
        let x = graph.input("img", &[CAMS.len(), c, h, w_], ssr_gpu::tensor::DType::F32);
        let feats = bw.build(&mut graph, x).unwrap().img_feats;
        graph.mark_output(feats).unwrap();
        let (_, out) = common::run(graph, &[("img", &img)]);
        let got = &out.tensors["img_feats"];
        assert_eq!(got.len(), want.len());
        let e = errors(got, &want);
        eprintln!("frame1.img_feats, cameras {CAMS:?}, with {algo}: {e}");
        if !(e.l2 <= IMG_FEATS_FP32_REL && e.max < FP32_BOUNDS.max) {
            failures.push(format!(
                "{algo}: img_feats {e}; bounds {IMG_FEATS_FP32_REL:e} (L2), {:e} (max)",
                FP32_BOUNDS.max
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Frames 1 and 2 through one session vs the goldens, with a second session of the same engine
/// running frame 3 between them (it must neither see nor clobber the first one's state); then a
/// second engine start loads the pipeline cache the sessions saved. (A corrupt cache file is
/// [`seed7_gpu_class_matches_goldens`]'s start; that a new scene token resets a session that has
/// history is checked bit for bit by tests/capi.rs, the soak and the Python module's tests, and
/// that two engines give one frame bit for bit by tests/capi.rs, `embed` against `infer`, and the
/// Python module against `infer`.)
#[test]
fn seed7_one_session_matches_goldens_and_sessions_are_independent() {
    let case = case();
    let g = Goldens::load();
    let mut a = case.engine.session().unwrap();
    a.set_profiling(true);
    let mut b = case.engine.session().unwrap();
    check_frame(&g, &mut a, case, "frame1", false);
    check_frame(&g, &mut b, case, "frame3", false);
    check_frame(&g, &mut a, case, "frame2", true);
    // The sessions' own counters agree with the device's (checked per frame in check_frame).
    assert_eq!(a.submits(), 2);
    assert_eq!(b.submits(), 1);

    // The sessions saved the engine's pipeline cache; a second engine start loads it. wgpu has a
    // pipeline cache on every Vulkan adapter and on no other backend: there, the engine must have
    // no cache file.
    let ctx = case.engine.context();
    let vulkan = ctx.adapter_info.backend == wgpu::Backend::Vulkan;
    assert_eq!(ctx.caps.pipeline_cache, vulkan, "PIPELINE_CACHE on {:?}", ctx.adapter_info.backend);
    let Some(file) = case.engine.pipeline_cache_file().map(|f| f.to_path_buf()) else {
        assert!(!vulkan, "a Vulkan engine with a cache directory has no pipeline cache file");
        eprintln!("{:?} has no pipeline cache (wgpu): nothing on disk to check", ctx.adapter_info.backend);
        return;
    };
    let saved = std::fs::read(&file).expect("the session saved the pipeline cache");
    assert!(!saved.is_empty());
    assert_eq!(case.engine.pipeline_cache_loaded_bytes(), 0, "the case engine started cold");
    let warm = Engine::new(&case.weights_path(), case_options(case.dir.path(), Precision::F32)).unwrap();
    assert_eq!(warm.pipeline_cache_loaded_bytes(), saved.len());
}

/// The f16 path: frame 1 (no history) and frame 2 (history: frame 1's f16-path BEV) through
/// `ssr-gpu infer --precision f16` (shared run `seed7-f16`, which the Python module's f16 test
/// compares with bit for bit), every golden tensor within [`F16_BOUNDS`] of the float64 reference.
/// Two full frames.
#[test]
fn seed7_f16_cli_within_f16_bounds() {
    let (failures, meta) = shared_cli_run_failures("seed7-f16", F16_BOUNDS, true);
    assert!(failures.is_empty(), "{failures:#?}");
    assert_history(&meta, &[false, true]);
}

/// The output bundles' `history` flags (io.md §3.1 metadata) are `want`, frame by frame.
fn assert_history(meta: &[serde_json::Value], want: &[bool]) {
    let got: Vec<bool> = meta
        .iter()
        .map(|m| {
            let v: serde_json::Value = serde_json::from_str(m["ssr_gpu"].as_str().unwrap()).unwrap();
            v["history"].as_bool().unwrap()
        })
        .collect();
    assert_eq!(got, want, "history per frame: {meta:?}");
}

/// Without SHADER_F16 an f16 engine is refused with a typed error that says what to do.
#[test]
fn f16_without_shader_f16_is_a_typed_error() {
    let case = case();
    let mut caps = case.engine.context().caps.clone();
    caps.shader_f16 = false;
    let e = Precision::F16.check_supported(&caps, "test adapter").unwrap_err();
    assert!(matches!(&e, Error::MissingFeature(m) if m.contains("SHADER_F16") && m.contains("--precision f32")), "{e}");
    Precision::F32.check_supported(&caps, "test adapter").unwrap();
    assert_eq!("f16".parse::<Precision>().unwrap(), Precision::F16);
    assert!(matches!("f8".parse::<Precision>(), Err(Error::InvalidArgument(_))));
}

#[test]
fn invalid_frames_are_typed_errors() {
    let case = case();
    let mut s = case.engine.session().unwrap();
    let good = case.frame("frame1");
    let mut f = good.clone();
    f.command = [0.0; 3];
    assert!(matches!(s.run(&f), Err(Error::InvalidInput(m)) if m.contains("all zeros")));
    let mut f = good.clone();
    f.img[12345] = f32::NAN;
    assert!(matches!(s.run(&f), Err(Error::InvalidInput(m)) if m.contains("img[12345]")));
    let mut f = good.clone();
    f.img.pop();
    assert!(matches!(s.run(&f), Err(Error::InvalidInput(m)) if m.contains("values")));
    let mut f = good.clone();
    f.can_bus[4] = f64::INFINITY;
    assert!(matches!(s.run(&f), Err(Error::InvalidInput(m)) if m.contains("can_bus[4]")));
    let mut f = good;
    f.lidar2img[2][5] = f64::NAN;
    assert!(matches!(s.run(&f), Err(Error::InvalidInput(m)) if m.contains("camera 2")));
    assert_eq!(s.submits(), 0, "nothing may run on invalid input");
    let e = Engine::from_weights(
        &Weights::open_unchecked(&case.weights_path()).unwrap(),
        EngineOptions { dumps: vec!["nope".into()], ..Default::default() },
    )
    .unwrap_err();
    assert!(e.to_string().contains("unknown dump"), "{e}");
}

fn cli() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_ssr-gpu"))
}

/// A bad bundle makes `infer` exit non-zero with a message, without running the model.
#[test]
fn cli_infer_rejects_bad_bundle() {
    let case = case();
    let dir = tempfile::tempdir().unwrap();
    let mut f = generate_frame(case.recipe.frame("frame1").unwrap(), case.recipe.seed).unwrap();
    f.command = [0.0; 3];
    let p = dir.path().join("bad.safetensors");
    write_frame_safetensors(&f, &p).unwrap();
    let out = cli()
        .args(["infer", "--weights"])
        .arg(case.weights_path())
        .arg("--tensors")
        .arg(&p)
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("all zeros") && err.contains("bad.safetensors"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let left: Vec<_> = std::fs::read_dir(dir.path().join("out"))
        .map(|d| d.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "files left in --out: {left:?}");
}

/// `ssr-gpu infer --weights W --tensors f1 f2 --out DIR --future-bev --dump ...` as a subprocess
/// (shared run `seed7-f32`, which the Python module's tests compare with bit for bit): every
/// tensor of the bundles that the golden has must match it. Two full frames.
#[test]
fn cli_infer_two_frames() {
    let (failures, meta) = shared_cli_run_failures("seed7-f32", FP32_BOUNDS, false);
    assert!(failures.is_empty(), "{failures:#?}");
    assert_history(&meta, &[false, true]);
}

/// The discrete-GPU configuration run through the whole model (issue 19): the GPU class forced on
/// this adapter ([`DeviceOptions::class`]: the GPU tile table, no CPU-only subgroup broadcast, the
/// GPU workgroup sizes of the element-wise, norm and sampling kernels), frame 1 against the
/// goldens, every golden tensor within the f32 bounds of the Vulkan default ([`FP32_BOUNDS`]). One
/// full frame, the most expensive of the suite on lavapipe (the GPU tiles' 8×8 blocks run at a
/// fraction of the CPU tiles' speed there). Frame 2 runs the same kernels on other bindings: its
/// history plan binds the previous BEV and Q0 as the TSA slots where frame 1 binds x twice, with
/// one more value projection of the same shape (bev_encoder.rs), and the history path is checked
/// against the goldens by the CPU class's frames 2 (library, command line, f16).
///
/// The engine starts from a corrupt pipeline cache file (on Vulkan, the only backend with one): a
/// corrupt file only means a cold start, so the frame still matches the goldens, and its session
/// replaces the file with a valid cache.
#[test]
fn seed7_gpu_class_matches_goldens() {
    use ssr_gpu::device::{AdapterClass, DeviceOptions};
    use ssr_gpu::kernels::tuning::TileTable;
    let case = case();
    let g = Goldens::load();
    let cache = tempfile::tempdir().unwrap();
    let opts = EngineOptions {
        device: DeviceOptions { class: Some(AdapterClass::Gpu), ..Default::default() },
        ..case_options(cache.path(), Precision::F32)
    };
    // The file is keyed by the adapter, as the case engine's is: that name in this engine's cache
    // directory, written over with garbage before the engine starts.
    let file = case.engine.pipeline_cache_file().map(|f| cache.path().join("cache").join(f.file_name().unwrap()));
    if let Some(f) = &file {
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(f, b"not a pipeline cache").unwrap();
    }
    let engine = Engine::new(&case.weights_path(), opts).unwrap();
    assert_eq!(engine.pipeline_cache_file(), file.as_deref(), "the GPU-class engine's cache file");
    let ctx = engine.context();
    eprintln!("GPU class on {} (forced: {})", ctx.describe(), ctx.class_forced());
    assert_eq!(ctx.class, AdapterClass::Gpu);
    assert_eq!(*engine.tile_table(), TileTable::defaults(AdapterClass::Gpu));
    let mut s = engine.session().unwrap();
    let t0 = std::time::Instant::now();
    let out = s.run(&case.frame("frame1")).unwrap();
    eprintln!("GPU class frame1: wall {:.1} s", t0.elapsed().as_secs_f64());
    assert!(!out.history, "frame1: history");
    let failures = golden_failures(&g, "frame1", &out, FP32_BOUNDS);
    assert!(failures.is_empty(), "{failures:#?}");
    match &file {
        Some(f) => {
            let now = std::fs::read(f).expect("the session saved the pipeline cache");
            assert!(!now.is_empty() && now != b"not a pipeline cache", "the session replaced the corrupt file");
        }
        None => assert!(!ctx.caps.pipeline_cache, "an engine with a pipeline cache and a cache directory has no file"),
    }
}
