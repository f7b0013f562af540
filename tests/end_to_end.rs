//! The whole model through the public API against the seed-7 goldens (tests/README.md): frames 1,
//! 2, 3 through ONE session (frame 2 uses frame 1's BEV, frame 3 resets the scene), a second
//! session interleaved in the same engine (sessions must not share state), input validation with
//! typed errors, and the `ssr-gpu infer` command line; frames 1 and 2 through an f16 engine
//! (`Precision::F16`) against the same goldens with the f16 bounds.
//!
//! Cost: the tests run 8 full frames (~286 GFLOP each; 30–90 s per frame on lavapipe): 4 through
//! the library, 2 through the `infer --tensors` command line, 2 through the f16 engine.

mod common;
use common::rel_error;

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

const CASE_DUMPS: [&str; 5] = ["img_feats", "bev_layer0", "bev_layer1", "scene_tokens_decoded", "ego_fut_preds"];

/// Weights written once per test binary from the recipe; one engine with the FFP and the dumps.
fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let recipe = Recipe::load(case_dir().join("recipe.json")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let wp = dir.path().join("weights.safetensors");
        write_weights_safetensors(&recipe, &wp).unwrap();
        let dumps = CASE_DUMPS.map(String::from).to_vec();
        let engine = Engine::new(&wp, case_options(dir.path(), dumps)).unwrap();
        eprintln!("engine: {engine:?}");
        Case { dir, recipe, engine }
    })
}

/// The case engine's options: FFP, `dumps`, and its own pipeline cache in `dir`/cache.
fn case_options(dir: &Path, dumps: Vec<String>) -> EngineOptions {
    EngineOptions { future_bev: true, dumps, cache: CacheDir::Dir(dir.join("cache")), ..Default::default() }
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
    /// Golden `frame.name` (if stored) and the same subsample of `full`.
    fn pair(&self, frame: &str, name: &str, full: &[f32]) -> Option<(Vec<f32>, Vec<f32>)> {
        let key = format!("{frame}.{name}");
        let want = self.w.get_f32(&key).ok()?.into_owned();
        let e = &self.index[&key];
        let shape: Vec<usize> =
            e["full_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(full.len(), shape.iter().product::<usize>(), "{key}: full shape {shape:?}");
        let got = match (e.get("axis").and_then(|a| a.as_u64()), e.get("stride").and_then(|s| s.as_u64())) {
            (Some(axis), Some(stride)) => take_strided(full, &shape, axis as usize, stride as usize),
            _ => full.to_vec(),
        };
        Some((got, want))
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

/// Largest relative error of any output tensor and largest |error| of a trajectory way-point (m).
#[derive(Clone, Copy, Debug)]
struct Bounds {
    rel: f64,
    trajectory_m: f32,
    /// The backbone's output on its own (tighter for f32: the 3×3 convs' algorithm must not cost
    /// accuracy, issue 19).
    img_feats_rel: f64,
}

/// The f32 engine: a few 1e-6 relative from the float64 goldens, trajectories under 1 mm.
const FP32_BOUNDS: Bounds = Bounds { rel: 1e-4, trajectory_m: 1e-3, img_feats_rel: IMG_FEATS_FP32_REL };
/// img_feats of an f32 engine, whichever conv algorithm (issue 19).
const IMG_FEATS_FP32_REL: f64 = 1e-5;
/// The f16 engine (issue 8): 1e-2 relative, trajectories within 5 cm.
const F16_BOUNDS: Bounds = Bounds { rel: 1e-2, trajectory_m: 0.05, img_feats_rel: 1e-2 };

fn check_frame(
    g: &Goldens,
    session: &mut Session,
    case: &Case,
    name: &str,
    want_history: bool,
) -> ssr_gpu::engine::Outputs {
    check_frame_within(g, session, case, name, want_history, FP32_BOUNDS)
}

/// Run frame `name` and compare every output the goldens have; fails on any bound.
fn check_frame_within(
    g: &Goldens,
    session: &mut Session,
    case: &Case,
    name: &str,
    want_history: bool,
    bounds: Bounds,
) -> ssr_gpu::engine::Outputs {
    let t0 = std::time::Instant::now();
    let out = session.run(&case.frame(name)).unwrap();
    let wall = t0.elapsed();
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
    let mut tensors: Vec<(&str, &[f32])> = vec![
        ("bev", &out.bev),
        ("scene_tokens", &out.scene_tokens),
        ("token_attention", &out.token_attention),
        ("trajectories", &out.trajectories),
        ("trajectory", &out.trajectory),
        ("future_bev", out.future_bev.as_deref().unwrap()),
    ];
    for (d, (_, v)) in &out.dumps {
        tensors.push((d.as_str(), v));
    }
    let mut failures = Vec::new();
    for (t, full) in tensors {
        if let Some((got, want)) = g.pair(name, t, full) {
            let e = rel_error(&got, &want);
            let max_abs = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            eprintln!("{name}.{t}: rel error {e:.3e} (max |diff| {max_abs:.3e}, {} values)", got.len());
            let bound = if t == "img_feats" { bounds.img_feats_rel } else { bounds.rel };
            if e.is_nan() || e >= bound {
                failures.push(format!("{name}.{t}: rel error {e:e} >= {bound:e}"));
            }
            if (t == "trajectory" || t == "trajectories") && (max_abs.is_nan() || max_abs >= bounds.trajectory_m) {
                failures.push(format!("{name}.{t}: max error {max_abs} m >= {} m", bounds.trajectory_m));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    out
}

/// img_feats of frame 1 through the backbone + FPN alone, with each algorithm of the 3×3 stride-1
/// convs (implicit GEMM, Winograd F(2×2,3×3), F(4×4,3×3)), within 1e-5 relative of the float64
/// golden (the fp32 engine's accuracy, issue 19). Three backbones (~170–243 GFLOP each).
#[test]
fn seed7_img_feats_every_conv_algo() {
    use ssr_gpu::graph::Graph;
    use ssr_gpu::model::backbone::{build_backbone, BackboneWeights};
    let case = case();
    let g = Goldens::load();
    let gpu = common::gpu();
    let w = Weights::open_unchecked(&case.weights_path()).unwrap();
    let img = case.frame("frame1").img;
    let algos = [ConvAlgo::ImplicitGemm, ConvAlgo::Winograd(WinogradTile::F2), ConvAlgo::Winograd(WinogradTile::F4)];
    let mut failures = Vec::new();
    for algo in algos {
        let bw = BackboneWeights::load_with(&gpu.ctx, &w, Precision::F32, algo).unwrap();
        let mut graph = Graph::new(&gpu.ctx);
        let x = graph.input("img", &ssr_gpu::engine::IMG_SHAPE, ssr_gpu::tensor::DType::F32);
        let feats = build_backbone(&mut graph, &bw, x).unwrap();
        graph.mark_output(feats).unwrap();
        let (_, out) = common::run(graph, &[("img", &img)]);
        let (got, want) = g.pair("frame1", "img_feats", &out.tensors["img_feats"]).unwrap();
        let e = rel_error(&got, &want);
        eprintln!("frame1.img_feats with {algo}: rel error {e:.3e}");
        if e.is_nan() || e > IMG_FEATS_FP32_REL {
            failures.push(format!("{algo}: img_feats rel error {e:e} > {IMG_FEATS_FP32_REL:e}"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Frames 1, 2, 3 through one session vs the goldens, with a second session of the same engine
/// running frame 3 between frames 1 and 2 of the first (it must neither see nor clobber its state).
#[test]
fn seed7_one_session_matches_goldens_and_sessions_are_independent() {
    let case = case();
    let g = Goldens::load();
    let mut a = case.engine.session().unwrap();
    a.set_profiling(true);
    let mut b = case.engine.session().unwrap();
    check_frame(&g, &mut a, case, "frame1", false);
    let b3 = check_frame(&g, &mut b, case, "frame3", false);
    check_frame(&g, &mut a, case, "frame2", true);
    let a3 = check_frame(&g, &mut a, case, "frame3", false);
    // The same frame without history in two sessions (different buffers, different plans, the
    // other run with profiling passes) must give bit-identical results: the kernels are
    // deterministic (no atomics, fixed reduction orders).
    assert_eq!(a3.bev, b3.bev, "frame3 bev differs between sessions");
    assert_eq!(a3.trajectories, b3.trajectories, "frame3 trajectories differ between sessions");
    assert_eq!(a3.token_attention, b3.token_attention);
    assert_eq!(a3.future_bev, b3.future_bev);
    // One submit per frame.
    assert_eq!(a.submits(), 3);
    assert_eq!(b.submits(), 1);

    // The sessions saved the engine's pipeline cache; a second engine start loads it. A corrupt
    // file gives a working engine with the cold engine's outputs.
    let Some(file) = case.engine.pipeline_cache_file().map(|f| f.to_path_buf()) else {
        eprintln!("adapter without a pipeline cache: disk cache not checked");
        return;
    };
    let saved = std::fs::read(&file).expect("the session saved the pipeline cache");
    assert!(!saved.is_empty());
    assert_eq!(case.engine.pipeline_cache_loaded_bytes(), 0, "the case engine started cold");
    let dumps = CASE_DUMPS.map(String::from).to_vec();
    let warm = Engine::new(&case.weights_path(), case_options(case.dir.path(), dumps.clone())).unwrap();
    assert_eq!(warm.pipeline_cache_loaded_bytes(), saved.len());
    drop(warm);
    std::fs::write(&file, b"not a pipeline cache").unwrap();
    let corrupt = Engine::new(&case.weights_path(), case_options(case.dir.path(), dumps)).unwrap();
    let c3 = corrupt.session().unwrap().run(&case.frame("frame3")).unwrap();
    assert_eq!(c3.bev, a3.bev, "corrupt-cache engine: bev differs from the cold engine's");
    assert_eq!(c3.trajectories, a3.trajectories);
    assert_eq!(c3.future_bev, a3.future_bev);
    assert_ne!(std::fs::read(&file).unwrap(), b"not a pipeline cache", "the session replaced the corrupt file");
}

/// The f16 path: frame 1 (no history) and frame 2 (history: frame 1's f16-path BEV) through one
/// session of an f16 engine, every golden tensor within 1e-2 relative and the trajectories within
/// 5 cm of the float64 reference. Two full frames.
#[test]
fn seed7_f16_engine_within_f16_bounds() {
    let case = case();
    let g = Goldens::load();
    let dumps =
        ["img_feats", "bev_layer0", "bev_layer1", "scene_tokens_decoded", "ego_fut_preds"].map(String::from).to_vec();
    let opts = EngineOptions { future_bev: true, dumps, precision: Precision::F16, ..Default::default() };
    let engine = Engine::new(&case.weights_path(), opts).unwrap();
    assert_eq!(engine.precision(), Precision::F16);
    let mut s = engine.session().unwrap();
    check_frame_within(&g, &mut s, case, "frame1", false, F16_BOUNDS);
    check_frame_within(&g, &mut s, case, "frame2", true, F16_BOUNDS);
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

/// `ssr-gpu infer --weights W --tensors f1 f2 --out DIR` as a subprocess; the bundles must match
/// the goldens. Two full frames.
#[test]
fn cli_infer_two_frames() {
    let case = case();
    let g = Goldens::load();
    let dir = tempfile::tempdir().unwrap();
    let mut inputs = Vec::new();
    for name in ["frame1", "frame2"] {
        let f = generate_frame(case.recipe.frame(name).unwrap(), case.recipe.seed).unwrap();
        let p = dir.path().join(format!("{name}.safetensors"));
        write_frame_safetensors(&f, &p).unwrap();
        inputs.push(p);
    }
    let out_dir = dir.path().join("out");
    let st = cli()
        .args(["infer", "--weights"])
        .arg(case.weights_path())
        .arg("--tensors")
        .args(&inputs)
        .arg("--out")
        .arg(&out_dir)
        .args(["--future-bev", "--dump", "bev_layer0,scene_tokens_decoded"])
        .status()
        .unwrap();
    assert!(st.success());
    for name in ["frame1", "frame2"] {
        let w = Weights::open_unchecked(&out_dir.join(format!("{name}.out.safetensors"))).unwrap();
        for t in [
            "trajectory",
            "trajectories",
            "bev",
            "scene_tokens",
            "token_attention",
            "future_bev",
            "bev_layer0",
            "scene_tokens_decoded",
        ] {
            let full = w.get_f32(t).unwrap().into_owned();
            let (got, want) = g.pair(name, t, &full).unwrap();
            let e = rel_error(&got, &want);
            eprintln!("cli {name}.{t}: rel error {e:.3e}");
            assert!(e < 1e-4, "cli {name}.{t}: {e}");
        }
    }
}
