//! The whole image backbone (ResNet-50) + FPN on the GPU against the Rust CPU reference
//! (`ssr_gpu::model::backbone::backbone_reference`: NCHW, original weight layout, BatchNorm
//! unfolded in f64), with full-size-shaped weights written as a complete 583-key safetensors file
//! and loaded strictly, on a small input with sizes that are not multiples of 32, with each
//! algorithm of the 3×3 stride-1 convs (implicit GEMM, Winograd F(2×2,3×3) and F(4×4,3×3)).
//!
//! The full-size comparison with the Python golden (frame1.img_feats of tests/golden/seed7) is
//! `#[ignore]`d because of its runtime (~243 GFLOP: about 30 s of GPU work on lavapipe plus
//! weight regeneration); run it with
//!
//!     cargo test --release --test backbone -- --ignored

mod common;
use common::*;

use std::path::Path;

use ssr_gpu::engine::{ConvAlgo, Precision, WinogradTile};
use ssr_gpu::kernels::Graph;
use ssr_gpu::model::backbone::{backbone_reference, build_resnet, resnet_reference, BackboneWeights};
use ssr_gpu::model::keys::{model_keys, KeyGroup};
use ssr_gpu::model::StageOptions;
use ssr_gpu::tensor::DType;
use ssr_gpu::weights::{encode_f32, encode_i64, write_safetensors, Dtype, LoadOptions, Weights};

/// Deterministic values of one key, at a scale that keeps activations O(1) through 16 blocks:
/// kaiming-uniform convs, BN γ ≈ 1 (the last BN of each residual branch ≈ 0.3), running_var in
/// [0.5, 1.5]; everything outside the backbone and neck is a small constant.
fn key_values(rng: &mut Rng, name: &str, shape: &[usize]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let in_backbone = name.starts_with("img_backbone.") || name.starts_with("img_neck.");
    if !in_backbone {
        return vec![0.01; n];
    }
    if shape.len() == 4 {
        let fan_in = shape[1] * shape[2] * shape[3];
        // ReLU follows the backbone convs (gain 2); the neck has no activation (gain 1).
        let gain = if name.starts_with("img_neck.") { 3.0 } else { 6.0 };
        let b = (gain / fan_in as f32).sqrt();
        return rng.vec(n, -b, b);
    }
    let last_bn = name.contains(".bn3.") || name.contains(".downsample.1.");
    if name.ends_with(".running_var") {
        rng.vec(n, 0.5, 1.5)
    } else if name.ends_with(".running_mean") {
        rng.vec(n, -0.2, 0.2)
    } else if name.starts_with("img_neck.") || name.ends_with(".bias") {
        rng.vec(n, -0.1, 0.1)
    } else if last_bn {
        rng.vec(n, 0.2, 0.4)
    } else {
        rng.vec(n, 0.8, 1.2)
    }
}

/// Write all 583 keys of `model_keys()` to `path`.
fn write_test_weights(path: &Path, seed: u64) {
    let mut rng = Rng::new(seed);
    let keys = model_keys();
    assert_eq!(keys.len(), 583);
    let mut data: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = Vec::with_capacity(keys.len());
    for k in &keys {
        if k.group == KeyGroup::NumBatchesTracked {
            data.push((k.name.clone(), k.shape.clone(), Dtype::I64, encode_i64(&[0])));
        } else {
            let v = key_values(&mut rng, &k.name, &k.shape);
            data.push((k.name.clone(), k.shape.clone(), Dtype::F32, encode_f32(&v)));
        }
    }
    let views: Vec<(&str, &[usize], Dtype, &[u8])> =
        data.iter().map(|(n, s, d, b)| (n.as_str(), s.as_slice(), *d, b.as_slice())).collect();
    write_safetensors(path, &views, None).expect("write test weights");
}

/// Every algorithm of the 3×3 stride-1 convs.
const ALGOS: [ConvAlgo; 3] =
    [ConvAlgo::ImplicitGemm, ConvAlgo::Winograd(WinogradTile::F2), ConvAlgo::Winograd(WinogradTile::F4)];

fn run_backbone(
    weights: &Weights,
    img: &[f32],
    shape: [usize; 4],
    algo: ConvAlgo,
) -> (Vec<f32>, Vec<usize>, Vec<(String, u64)>) {
    let gpu = gpu();
    let bw = BackboneWeights::load(&gpu.ctx, weights, &StageOptions { precision: Precision::F32, conv_algo: algo })
        .expect("fold + upload backbone weights");
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("img", &shape, DType::F32);
    let feats = bw.build(&mut g, x).expect("build backbone").img_feats;
    let out_shape = g.shape(feats).to_vec();
    g.mark_output(feats).unwrap();
    let mut plan = g.compile(&gpu.ctx, &gpu.registry).expect("compile");
    plan.enable_profiling(&gpu.ctx);
    plan.poison(&gpu.ctx, f32::NAN);
    let out = plan.run(&gpu.ctx, &[("img", img)]).expect("run");
    (out.tensors["img_feats"].clone(), out_shape, out.stage_ns)
}

#[test]
fn backbone_and_fpn_match_cpu_reference_small_input() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    write_test_weights(&path, 4);
    let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("strict load");

    // Batch 2, 70 x 98: no size is a multiple of 32 (stem 35x49, pool 18x25, ... C5 3x4).
    let (n, h, w) = (2, 70, 98);
    let img = Rng::new(5).vec(n * 3 * h * w, -2.0, 2.0);
    let (want, want_shape) = backbone_reference(&weights, &img, n, h, w).unwrap();
    let rms = (want.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / want.len() as f64).sqrt();
    assert!(rms > 0.05 && rms < 100.0, "degenerate test activations: rms {rms}");
    for algo in ALGOS {
        let (got, shape, _) = run_backbone(&weights, &img, [n, 3, h, w], algo);
        assert_eq!(shape, want_shape.to_vec());
        assert_eq!(shape, vec![2, 256, 3, 4]);
        eprintln!("{algo}: img_feats rms {rms:.3}, rel error {:e}", rel_error(&got, &want));
        assert_close(&format!("img_feats (2x3x70x98), {algo}"), &got, &want, 1e-5);
    }
}

/// NHWC `[n·h·w, c]` → NCHW.
fn nhwc_to_nchw(v: &[f32], [n, c, h, w]: [usize; 4]) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for b in 0..n {
        for y in 0..h {
            for x in 0..w {
                for ch in 0..c {
                    out[((b * c + ch) * h + y) * w + x] = v[((b * h + y) * w + x) * c + ch];
                }
            }
        }
    }
    out
}

#[test]
fn every_resnet_stage_matches_cpu_reference() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    write_test_weights(&path, 6);
    let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("strict load");
    let gpu = gpu();
    let (n, h, w) = (1, 45, 51);
    let img = Rng::new(7).vec(n * 3 * h * w, -2.0, 2.0);
    // The CPU reference after each stage, once for all algorithms (it does not depend on them).
    let wants: Vec<_> = (0..=4).map(|stages| resnet_reference(&weights, &img, n, h, w, stages).unwrap()).collect();
    for algo in ALGOS {
        let bw =
            BackboneWeights::load(&gpu.ctx, &weights, &StageOptions { precision: Precision::F32, conv_algo: algo })
                .unwrap();
        for stages in 0..=4 {
            let mut g = Graph::new(&gpu.ctx);
            let x = g.input("img", &[n, 3, h, w], DType::F32);
            let fm = build_resnet(&mut g, &bw, x, stages).unwrap();
            g.mark_output(fm.id).unwrap();
            let name = g.name(fm.id).to_string();
            let (_, out) = run(g, &[("img", &img)]);
            let (want, shape) = &wants[stages];
            let shape = *shape;
            assert_eq!([fm.n, fm.c, fm.h, fm.w], shape);
            let got = nhwc_to_nchw(&out.tensors[&name], shape);
            eprintln!("{algo}: stage {stages} {shape:?}: rel error {:e}", rel_error(&got, want));
            assert_close(&format!("resnet after stage {stages} {shape:?}, {algo}"), &got, want, 1e-5);
        }
    }
}

#[test]
fn batch_one_tiny_image() {
    // Smallest sensible input: every stage down to a 1x1 C5.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    write_test_weights(&path, 8);
    let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("strict load");
    let (n, h, w) = (1, 33, 17);
    let img = Rng::new(9).vec(n * 3 * h * w, -2.0, 2.0);
    let (got, shape, _) = run_backbone(&weights, &img, [n, 3, h, w], ConvAlgo::Auto);
    let (want, want_shape) = backbone_reference(&weights, &img, n, h, w).unwrap();
    assert_eq!(shape, want_shape.to_vec());
    assert_eq!(shape, vec![1, 256, 2, 1]);
    assert_close("img_feats (1x3x33x17)", &got, &want, 1e-4);
}

#[test]
fn missing_key_is_a_clear_error() {
    // Bypass the strict loader (which would already refuse the file) to check the backbone's own
    // message.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("partial.safetensors");
    let w = vec![0.1f32; 64 * 3 * 7 * 7];
    let b = encode_f32(&w);
    write_safetensors(&path, &[("img_backbone.conv1.weight", &[64, 3, 7, 7], Dtype::F32, &b)], None).unwrap();
    let weights = Weights::open_unchecked(&path).unwrap();
    let e = BackboneWeights::load(&gpu().ctx, &weights, &StageOptions::default()).unwrap_err().to_string();
    assert!(e.contains("img_backbone.bn1.weight"), "{e}");

    let path = dir.path().join("bad_shape.safetensors");
    let b = encode_f32(&w[..64 * 3 * 7 * 6]);
    write_safetensors(&path, &[("img_backbone.conv1.weight", &[64, 3, 7, 6], Dtype::F32, &b)], None).unwrap();
    let weights = Weights::open_unchecked(&path).unwrap();
    let e = BackboneWeights::load(&gpu().ctx, &weights, &StageOptions::default()).unwrap_err().to_string();
    assert!(e.contains("img_backbone.conv1.weight") && e.contains("[64, 3, 7, 7]"), "{e}");
}

/// Full size: [6, 3, 384, 640] frame1 of tests/golden/seed7 (weights and image regenerated from
/// recipe.json by `ssr_gpu::synthetic`) against the float64 PyTorch golden `frame1.img_feats`
/// [6, 256, 12, 20]. ~243 GFLOP; run with `cargo test --release --test backbone -- --ignored`.
#[test]
#[ignore = "full size (~243 GFLOP, ~1 min on lavapipe): cargo test --release --test backbone -- --ignored"]
fn full_size_matches_python_golden() {
    use ssr_gpu::synthetic;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7");
    let recipe = synthetic::Recipe::load(root.join("recipe.json")).expect("recipe");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    let t0 = std::time::Instant::now();
    synthetic::write_weights_safetensors(&recipe, &path).expect("regenerate weights");
    let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("strict load");
    let frame = recipe.frame("frame1").expect("frame1");
    let img = synthetic::generate_frame_image(frame, recipe.seed);
    eprintln!("weights + image regenerated in {:.1} s", t0.elapsed().as_secs_f64());

    let t1 = std::time::Instant::now();
    let (got, shape, stages) = run_backbone(&weights, &img, [6, 3, 384, 640], ConvAlgo::Auto);
    eprintln!("backbone + FPN (first run, incl. compile) {:.1} s", t1.elapsed().as_secs_f64());
    for (s, ns) in &stages {
        eprintln!("  {s}: {:.1} ms", *ns as f64 / 1e6);
    }
    assert_eq!(shape, vec![6, 256, 12, 20]);

    let golden = Weights::open_unchecked(&root.join("golden.safetensors")).expect("golden");
    let want = golden.get_f32("frame1.img_feats").expect("frame1.img_feats");
    eprintln!("img_feats vs golden: {}", errors(&got, &want));
    // About 3x the measured 2.1e-6 (tests/end_to_end.rs checks the same tensor by default).
    assert_close("img_feats (full size, golden seed7 frame1)", &got, &want, 6e-6);
}
