//! The BEV encoder (bev-encoder.md §4–§10) at full size against the float64 PyTorch golden of
//! tests/golden/seed7 (weights and frames regenerated from recipe.json by `ssr_gpu::synthetic`).
//!
//! * `geometry_and_state_match_golden`: the §1.3 state machine over frames 1–3
//!   (can_bus_modified), the f64 shift, and the f32 point_sampling (reference_points_cam, bev_mask
//!   on the stored query subsample, hit_count in full).
//! * `frame1_no_history_matches_golden`: the whole encoder on the golden frame-1 img_feats (stored
//!   in full): can_bus_mlp, q0, layer-0 TSA/SCA outputs, bev_layer0, bev_layer1, bev on the stored
//!   rows (every 37th query; the stride is read from the golden's index).
//! * `frames_1_2_3_with_backbone` (`#[ignore]`, heavy): frame 2's golden img_feats are
//!   channel-subsampled, so frame 2 (history, prev_bev = the GPU's own frame-1 B_t) and frame 3
//!   (scene reset) run the GPU backbone + FPN (src/model/backbone.rs) in the same graph. Run with
//!   `cargo test --release --test bev_encoder -- --ignored --nocapture`.

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ssr_gpu::kernels::Graph;
use ssr_gpu::model::bev_encoder::{EncoderFrameInputs, EncoderOutputs, EncoderWeights};
use ssr_gpu::model::geometry::{self, NUM_QUERIES};
use ssr_gpu::model::keys::model_keys;
use ssr_gpu::model::scene_state::SceneState;
use ssr_gpu::model::StageOptions;
use ssr_gpu::synthetic::{self, FrameData, Recipe};
use ssr_gpu::tensor::DType;
use ssr_gpu::weights::{LoadOptions, Weights};

struct Case {
    recipe: Recipe,
    frames: Vec<FrameData>,
    weights: Weights,
    golden: Weights,
    _dir: tempfile::TempDir,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7")
}

/// Regenerate weights (into a temp file, loaded strictly) and the three frames, once per binary.
fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let t0 = std::time::Instant::now();
        let recipe = Recipe::load(root().join("recipe.json")).expect("recipe");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        synthetic::write_weights_safetensors(&recipe, &path).expect("regenerate weights");
        let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("strict load");
        let frames = recipe.frames.iter().map(|f| synthetic::generate_frame(f, recipe.seed).expect("frame")).collect();
        let golden = Weights::open_unchecked(&root().join("golden.safetensors")).expect("golden");
        eprintln!("[bev_encoder] weights + frames regenerated in {:.1} s", t0.elapsed().as_secs_f64());
        Case { recipe, frames, weights, golden, _dir: dir }
    })
}

fn enc_weights() -> &'static EncoderWeights {
    static W: OnceLock<EncoderWeights> = OnceLock::new();
    W.get_or_init(|| {
        EncoderWeights::load(&gpu().ctx, &case().weights, &StageOptions::default()).expect("encoder weights")
    })
}

fn golden_f32(name: &str) -> Vec<f32> {
    case().golden.get_f32(name).unwrap_or_else(|e| panic!("{name}: {e}")).into_owned()
}

fn golden_raw(name: &str) -> Vec<u8> {
    case().golden.get(name).unwrap_or_else(|e| panic!("{name}: {e}")).data.to_vec()
}

fn golden_f64(name: &str) -> Vec<f64> {
    golden_raw(name).chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

/// The query stride of the golden's row subsamples (its index metadata; the same for every
/// [10000, c] tensor and for the query axis of the sampling tensors).
fn query_stride() -> usize {
    golden_stride("frame1.bev")
}

fn golden_stride(key: &str) -> usize {
    let index: serde_json::Value = serde_json::from_str(&case().golden.metadata()["index"]).expect("golden index");
    index[key]["stride"].as_u64().unwrap_or_else(|| panic!("{key}: no stride in the golden index")) as usize
}

/// Rows 0, s, 2s, ... (s = `query_stride()`) of a [10000, c] tensor.
fn subsample_rows(full: &[f32], c: usize) -> Vec<f32> {
    (0..NUM_QUERIES).step_by(query_stride()).flat_map(|q| full[q * c..(q + 1) * c].iter().copied()).collect()
}

/// Both relative measures of `common::Errors` against the float64 golden, about 3x the largest
/// measured on lavapipe: ≤ 1.2e-6 for the encoder alone (layer0_tsa_out), ≤ 2.1e-6 with the
/// backbone (frame1.img_feats, in the ignored test).
const BOUND: f64 = 6e-6;

fn compare(what: &str, got: &[f32], want: &[f32]) -> Errors {
    eprintln!("  {what:<28} {}", errors(got, want));
    assert_close(what, got, want, BOUND)
}

#[test]
fn geometry_and_state_match_golden() {
    let c = case();
    let mut state = SceneState::new();
    for (fi, f) in c.frames.iter().enumerate() {
        let name = &c.recipe.frames[fi].name;
        let step = state.begin_frame(&f.scene_token, &f.can_bus);
        state.commit_frame();
        let want = golden_f64(&format!("{name}.can_bus_modified"));
        assert_eq!(step.can_bus.to_vec(), want, "{name}: can_bus_modified");
        let hist: serde_json::Value = serde_json::from_str(&c.golden.metadata()["history"]).unwrap();
        assert_eq!(step.history, hist[name.as_str()].as_bool().unwrap(), "{name}: history");
        let shift = geometry::compute_shift(&step.can_bus);
        let gs = golden_f32(&format!("{name}.shift"));
        eprintln!("{name}: history {} shift {shift:?} golden {gs:?}", step.history);
        assert!(
            (shift[0] - gs[0]).abs() <= 1e-7 && (shift[1] - gs[1]).abs() <= 1e-7,
            "{name}: shift {shift:?} vs {gs:?}"
        );
    }

    // point_sampling of frame 1 (f32) against the golden.
    let geo = geometry::point_sampling(&c.frames[0].lidar2img, 384, 640);
    let stride = query_stride();
    for key in ["frame1.reference_points_cam", "frame1.bev_mask"] {
        assert_eq!(golden_stride(key), stride, "{key}: query stride");
    }
    let rows: Vec<usize> = (0..NUM_QUERIES).step_by(stride).collect();
    let want_rpc = golden_f32("frame1.reference_points_cam");
    let want_mask = golden_raw("frame1.bev_mask");
    let mut got_rpc = Vec::new();
    let mut got_mask = Vec::new();
    for cam in 0..6 {
        for &q in &rows {
            let k = (cam * NUM_QUERIES + q) * 4;
            got_rpc.extend_from_slice(&geo.reference_points_cam[2 * k..2 * k + 8]);
            got_mask.extend(geo.bev_mask[k..k + 4].iter().map(|&b| b as u8));
        }
    }
    let diff = got_mask.iter().zip(&want_mask).filter(|(a, b)| a != b).count();
    eprintln!("bev_mask: {diff} of {} subsampled bits differ", want_mask.len());
    assert_eq!(diff, 0, "bev_mask bits differ");
    // Behind-camera anchors reach ~1e7 and the golden's f32 run may round them differently; the
    // bulk comparison is on the relative error.
    let e = rel_error(&got_rpc, &want_rpc);
    // (printed only; the bound is on `e`, which is infinite for a NaN)
    let max_in =
        got_rpc.iter().zip(&want_rpc).filter(|(_, w)| w.abs() < 2.0).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    eprintln!("reference_points_cam: rel error {e:e}, max |err| over |ref| < 2: {max_in:e}");
    assert!(e < 1e-6, "reference_points_cam rel error {e:e}");
    let want_hc = golden_f32("frame1.hit_count");
    let got_hc: Vec<f32> = geo.hit_count.iter().map(|&v| v as f32).collect();
    let hdiff = got_hc.iter().zip(&want_hc).filter(|(a, b)| a != b).count();
    let per_cam: Vec<usize> = (0..6)
        .map(|cam| geo.hit[cam * NUM_QUERIES..(cam + 1) * NUM_QUERIES].iter().filter(|&&h| h > 0.5).count())
        .collect();
    let none = geo.hit_count.iter().filter(|&&v| v == 0).count();
    eprintln!("hit per camera {per_cam:?}, no hit {none}; hit_count differs at {hdiff} queries");
    assert_eq!(hdiff, 0, "hit_count differs");
}

struct Run {
    tensors: std::collections::HashMap<String, Vec<f32>>,
    secs: f64,
    stages: Vec<(String, u64)>,
}

fn mark_all(g: &mut Graph, o: &EncoderOutputs) -> Vec<(String, ssr_gpu::graph::TensorId)> {
    let ids = [
        ("bev", o.bev),
        ("bev_layer0", o.bev_layer0),
        ("bev_layer1", o.bev_layer1),
        ("can_bus_mlp", o.can_bus_mlp),
        ("q0", o.q0),
        ("layer0_tsa_out", o.layer0_tsa_out),
        ("layer0_sca_out", o.layer0_sca_out),
    ];
    ids.iter()
        .map(|(n, id)| {
            g.mark_output(*id).unwrap();
            (n.to_string(), *id)
        })
        .collect()
}

/// Encoder alone on given img_feats (and prev_bev when history).
fn run_encoder(img_feats: &[f32], prev_bev: Option<&[f32]>, fi: &EncoderFrameInputs) -> Run {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let feats = g.input("img_feats", &[6, 256, 12, 20], DType::F32);
    let prev = g.input("prev_bev", &[NUM_QUERIES, 256], DType::F32);
    let o = enc_weights().build(&mut g, feats, prev, prev_bev.is_some()).expect("build encoder");
    let names = mark_all(&mut g, &o);
    let names: Vec<(String, String)> = names.iter().map(|(n, id)| (n.clone(), g.name(*id).to_string())).collect();
    let mut plan = g.compile(&gpu.ctx, &gpu.registry).expect("compile");
    plan.enable_profiling(&gpu.ctx);
    plan.poison(&gpu.ctx, f32::NAN);
    let zeros = vec![0f32; NUM_QUERIES * 256];
    let mut inputs = fi.as_inputs();
    inputs.push(("img_feats", img_feats));
    // The no-history graph never reads prev_bev; it is still an input of this test graph.
    inputs.push(("prev_bev", prev_bev.unwrap_or(&zeros)));
    let t = std::time::Instant::now();
    let out = plan.run(&gpu.ctx, &inputs).expect("run");
    let secs = t.elapsed().as_secs_f64();
    let tensors = names.into_iter().map(|(n, gname)| (n, out.tensors[&gname].clone())).collect();
    Run { tensors, secs, stages: out.stage_ns }
}

fn check_frame(name: &str, r: &Run, full: bool) {
    eprintln!("{name}: encoder run {:.1} s", r.secs);
    for (s, ns) in &r.stages {
        eprintln!("    {s:<24} {:8.1} ms", *ns as f64 / 1e6);
    }
    compare(&format!("{name}.can_bus_mlp"), &r.tensors["can_bus_mlp"], &golden_f32(&format!("{name}.can_bus_mlp")));
    let mut list = vec!["bev_layer0", "bev_layer1", "bev"];
    if full {
        list.splice(0..0, ["q0", "layer0_tsa_out", "layer0_sca_out"]);
    }
    for t in list {
        compare(&format!("{name}.{t}"), &subsample_rows(&r.tensors[t], 256), &golden_f32(&format!("{name}.{t}")));
    }
}

#[test]
fn frame1_no_history_matches_golden() {
    let c = case();
    let f = &c.frames[0];
    let mut state = SceneState::new();
    let step = state.begin_frame(&f.scene_token, &f.can_bus);
    assert!(!step.history);
    let fi = EncoderFrameInputs::new(&f.lidar2img, &step.can_bus);
    let feats = golden_f32("frame1.img_feats");
    let r = run_encoder(&feats, None, &fi);
    check_frame("frame1", &r, true);
}

#[test]
#[ignore = "heavy (backbone + 3 encoder frames, ~400 GFLOP): cargo test --release --test bev_encoder -- --ignored --nocapture"]
fn frames_1_2_3_with_backbone() {
    use ssr_gpu::model::backbone::BackboneWeights;
    let c = case();
    let gpu = gpu();
    let bw = BackboneWeights::load(&gpu.ctx, &c.weights, &StageOptions::default()).expect("backbone weights");
    // Two graphs (one per history mode), each backbone + encoder; prev_bev is a graph input here
    // (the engine keeps it in an External state tensor instead).
    let build = |history: bool| {
        let mut g = Graph::new(&gpu.ctx);
        let img = g.input("img", &[6, 3, 384, 640], DType::F32);
        let prev = g.input("prev_bev", &[NUM_QUERIES, 256], DType::F32);
        let feats = bw.build(&mut g, img).expect("backbone").img_feats;
        let o = enc_weights().build(&mut g, feats, prev, history).expect("encoder");
        let names = mark_all(&mut g, &o);
        g.mark_output(feats).unwrap();
        let feats_name = g.name(feats).to_string();
        let names: Vec<(String, String)> = names.iter().map(|(n, id)| (n.clone(), g.name(*id).to_string())).collect();
        let plan = g.compile(&gpu.ctx, &gpu.registry).expect("compile");
        plan.poison(&gpu.ctx, f32::NAN);
        (plan, names, feats_name)
    };
    let graphs = [build(false), build(true)];
    let mut state = SceneState::new();
    let mut prev = vec![0f32; NUM_QUERIES * 256];
    for (k, f) in c.frames.iter().enumerate() {
        let name = c.recipe.frames[k].name.clone();
        let step = state.begin_frame(&f.scene_token, &f.can_bus);
        let fi = EncoderFrameInputs::new(&f.lidar2img, &step.can_bus);
        let (plan, names, feats_name) = &graphs[step.history as usize];
        let mut inputs = fi.as_inputs();
        inputs.push(("img", &f.img));
        inputs.push(("prev_bev", &prev));
        let t = std::time::Instant::now();
        let out = plan.run(&gpu.ctx, &inputs).expect("run");
        let secs = t.elapsed().as_secs_f64();
        let tensors: std::collections::HashMap<String, Vec<f32>> =
            names.iter().map(|(n, gname)| (n.clone(), out.tensors[gname].clone())).collect();
        let feats = &out.tensors[feats_name];
        // img_feats: frame 1 in full, frame 2 every 4th channel, frame 3 not stored.
        if name == "frame1" {
            compare("frame1.img_feats", feats, &golden_f32("frame1.img_feats"));
        } else if name == "frame2" {
            let sub: Vec<f32> = (0..6)
                .flat_map(|cam| (0..256).step_by(4).flat_map(move |ch| (0..240).map(move |k| (cam, ch, k))))
                .map(|(cam, ch, k)| feats[(cam * 256 + ch) * 240 + k])
                .collect();
            compare("frame2.img_feats (ch/4)", &sub, &golden_f32("frame2.img_feats"));
        }
        let r = Run { tensors, secs, stages: Vec::new() };
        eprintln!("{name}: history {} (backbone + encoder {:.1} s)", step.history, secs);
        if name == "frame3" {
            compare("frame3.can_bus_mlp", &r.tensors["can_bus_mlp"], &golden_f32("frame3.can_bus_mlp"));
            compare("frame3.bev", &subsample_rows(&r.tensors["bev"], 256), &golden_f32("frame3.bev"));
        } else {
            check_frame(&name, &r, name == "frame1");
        }
        prev = r.tensors["bev"].clone();
        state.commit_frame();
    }
}
