//! The GL fallback (README: used where no Vulkan, Metal or DX12 adapter exists) on Mesa's llvmpipe:
//! its pipelines compile one at a time (wgpu-hal's GL context lock panics under parallel compiles
//! on a busy machine), kernels and a small graph match their CPU references, f16 is refused with a
//! typed error, and (ignored: minutes) a whole frame matches the seed-7 golden.
//!
//! Every context here asks for GL explicitly (`DeviceOptions::backend` and `required_backend`),
//! whatever SSR_GPU_BACKEND / SSR_GPU_REQUIRE_BACKEND say for the rest of the suite.

mod common;
use common::{assert_close, errors, Rng};

use std::path::Path;
use std::sync::OnceLock;

use ssr_gpu::device::BackendChoice;
use ssr_gpu::kernels::conv2d::{self, conv2d_reference, Conv2dOptions, FeatureMap, Layout, RefConv};
use ssr_gpu::kernels::matmul::{self, matmul_reference, Activation, BLayout};
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::softmax::{softmax, softmax_reference};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;
use ssr_gpu::{DeviceOptions, Error, GpuContext};

fn gl_options() -> DeviceOptions {
    DeviceOptions { backend: Some(BackendChoice::Gl), required_backend: Some(BackendChoice::Gl), ..Default::default() }
}

struct Gl {
    ctx: GpuContext,
    registry: KernelRegistry,
}

fn gl() -> &'static Gl {
    static GL: OnceLock<Gl> = OnceLock::new();
    GL.get_or_init(|| {
        let ctx = GpuContext::new(&gl_options()).unwrap_or_else(|e| {
            panic!("no GL adapter (Mesa llvmpipe: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri): {e}")
        });
        eprintln!("[gl] adapter: {}", ctx.describe());
        let registry = KernelRegistry::new(&ctx);
        Gl { ctx, registry }
    })
}

/// A 3×3 conv, a softmax and two chained linear layers in one graph (16 distinct pipelines with
/// the plain conv's variants), compiled through `KernelRegistry::precompile` on GL and run against
/// the CPU references.
#[test]
fn small_graph_on_gl_matches_the_references() {
    let gl = gl();
    assert_eq!(gl.ctx.adapter_info.backend, wgpu::Backend::Gl);
    // The compile runs on one thread on GL, however many pipelines and cores.
    assert_eq!(KernelRegistry::compile_threads(&gl.ctx, 100), 1);

    let mut rng = Rng::new(11);
    let (h, w, cin, cout) = (9, 13, 8, 16);
    let x = rng.vec(h * w * cin, -1.0, 1.0);
    let cw = rng.vec(cout * 9 * cin, -0.2, 0.2);
    let cb = rng.vec(cout, -0.5, 0.5);
    let (m, d) = (h * w, cout);
    let w1 = rng.vec(d * d, -0.4, 0.4);
    let w2 = rng.vec(d * d, -0.4, 0.4);

    let mut g = Graph::new(&gl.ctx);
    let tx = g.input("x", &FeatureMap::graph_shape(Layout::Nhwc, 1, h, w, cin), DType::F32);
    let tw = g.input("cw", &[cout, 9 * cin], DType::F32);
    let tb = g.input("cb", &[cout], DType::F32);
    let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, 1, h, w, cin).unwrap();
    let conv = conv2d::conv2d(&mut g, "conv", fm, tw, Some(tb), None, Conv2dOptions::square(3, 1, 1)).unwrap();
    g.mark_output(conv.id).unwrap();
    // NHWC with n = 1 is already the [h·w, c] matrix the linear layers take.
    let flat = conv.id;
    let t1 = g.input("w1", &[d, d], DType::F32);
    let t2 = g.input("w2", &[d, d], DType::F32);
    let h1 = matmul::linear(&mut g, "h1", flat, t1, None, Activation::Relu).unwrap();
    let h2 = matmul::linear(&mut g, "h2", h1, t2, None, Activation::None).unwrap();
    let y = softmax(&mut g, "y", h2, 0.5).unwrap();
    g.mark_output(y).unwrap();
    let plan = g.compile(&gl.ctx, &gl.registry).unwrap();
    plan.poison(&gl.ctx, f32::NAN);
    let inputs: Vec<(&str, &[f32])> = vec![("x", &x), ("cw", &cw), ("cb", &cb), ("w1", &w1), ("w2", &w2)];
    let out = plan.run(&gl.ctx, &inputs).unwrap();

    let geo = RefConv::nhwc(h, w, cin, cout, 3, 1, Activation::None);
    let want_conv = conv2d_reference(&x, &cw, Some(&cb), None, geo);
    eprintln!("conv: {}", assert_close("conv on GL", &out.tensors["conv"], &want_conv, 1e-5));
    let r1 = matmul_reference(&want_conv, &w1, None, None, 1, m, d, d, BLayout::NK, Activation::Relu);
    let r2 = matmul_reference(&r1, &w2, None, None, 1, m, d, d, BLayout::NK, Activation::None);
    let want = softmax_reference(&r2, d, 0.5);
    eprintln!("softmax(linear(linear(conv))): {}", assert_close("graph on GL", &out.tensors["y"], &want, 1e-5));
    // The same inputs again: bit-identical.
    assert_eq!(plan.run(&gl.ctx, &inputs).unwrap().tensors["y"], out.tensors["y"]);
    gl.ctx.check_errors().unwrap();
}

/// GL has no SHADER_F16 in wgpu 30: an f16 engine or kernel is a typed error that says so, before
/// any weights are read.
#[test]
fn f16_on_gl_is_a_typed_missing_feature() {
    let gl = gl();
    assert!(!gl.ctx.caps.shader_f16, "GL now offers SHADER_F16: run the f16 goldens on it instead");
    let e = ssr_gpu::engine::Precision::F16.check_supported(&gl.ctx.caps, &gl.ctx.adapter_info.name).unwrap_err();
    assert!(matches!(&e, Error::MissingFeature(m) if m.contains("SHADER_F16") && m.contains("--precision f32")), "{e}");
    // Through the engine: the error comes before the weights are opened (there are none here).
    let opts = ssr_gpu::engine::EngineOptions {
        device: gl_options(),
        precision: ssr_gpu::engine::Precision::F16,
        cache: ssr_gpu::engine::CacheDir::Off,
        ..Default::default()
    };
    let w =
        ssr_gpu::weights::Weights::from_bytes_unchecked(Path::new("empty.safetensors"), empty_safetensors()).unwrap();
    match ssr_gpu::engine::Engine::from_weights(&w, opts) {
        Err(Error::MissingFeature(m)) => assert!(m.contains("f16"), "{m}"),
        other => panic!("expected MissingFeature, got {:?}", other.map(|_| "an engine")),
    }
    // An f16 kernel asked of the registry directly.
    let key = ssr_gpu::kernels::registry::KernelKey::new(
        "softmax",
        "row_wg",
        vec![ssr_gpu::kernels::registry::Define::U32("WG", 16)],
    )
    .with_f16(true);
    assert!(matches!(gl.registry.get(&gl.ctx, &key), Err(Error::MissingFeature(m)) if m.contains("SHADER_F16")));
}

/// A safetensors file with no tensors.
fn empty_safetensors() -> Vec<u8> {
    let header = b"{}      ";
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header);
    v
}

/// A whole frame (seed-7 frame 1, no history) on GL against the float64 golden, within the f32
/// bounds of tests/end_to_end.rs. Ignored: too slow for CI on llvmpipe (measured once, cold cache
/// on a loaded machine: docs/reliability.md, "The GL fallback").
#[test]
#[ignore = "a full frame on llvmpipe GL: 28 min cold on a loaded 2-core machine, 2.6 min warm (docs/reliability.md §9)"]
fn full_frame_on_gl_matches_the_golden() {
    use ssr_gpu::engine::{CacheDir, Engine, EngineOptions, Frame};
    use ssr_gpu::synthetic::{generate_frame, write_weights_safetensors, Recipe};
    let case = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7");
    let recipe = Recipe::load(case.join("recipe.json")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let wp = dir.path().join("weights.safetensors");
    write_weights_safetensors(&recipe, &wp).unwrap();
    let t0 = std::time::Instant::now();
    let engine =
        Engine::new(&wp, EngineOptions { device: gl_options(), cache: CacheDir::Off, ..Default::default() }).unwrap();
    let build = t0.elapsed().as_secs_f64();
    let mut session = engine.session().unwrap();
    let frame = Frame::from(generate_frame(recipe.frame("frame1").unwrap(), recipe.seed).unwrap());
    let t1 = std::time::Instant::now();
    let out = session.run(&frame).unwrap();
    let first = t1.elapsed().as_secs_f64();
    let t2 = std::time::Instant::now();
    session.reset();
    let again = session.run(&frame).unwrap();
    let second = t2.elapsed().as_secs_f64();
    eprintln!(
        "GL ({}): engine {build:.1} s, frame 1 {first:.1} s (compiles included), again {second:.1} s",
        engine.context().describe()
    );
    assert_eq!(again.bev, out.bev, "the same frame twice on GL must be bit-identical");
    let golden = ssr_gpu::weights::Weights::open_unchecked(&case.join("golden.safetensors")).unwrap();
    let index: serde_json::Value = serde_json::from_str(&golden.metadata()["index"]).unwrap();
    let mut worst = (0f64, 0f64);
    for (name, full) in [
        ("bev", &out.bev),
        ("scene_tokens", &out.scene_tokens),
        ("token_attention", &out.token_attention),
        ("trajectories", &out.trajectories),
        ("trajectory", &out.trajectory),
    ] {
        let key = format!("frame1.{name}");
        let want = golden.get_f32(&key).unwrap().into_owned();
        let e = &index[&key];
        let got = match (e.get("axis").and_then(|a| a.as_u64()), e.get("stride").and_then(|s| s.as_u64())) {
            (Some(axis), Some(stride)) => {
                let shape: Vec<usize> =
                    e["full_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
                let (outer, n) = (shape[..axis as usize].iter().product::<usize>(), shape[axis as usize]);
                let inner: usize = shape[axis as usize + 1..].iter().product();
                let mut v = Vec::new();
                for o in 0..outer {
                    for i in (0..n).step_by(stride as usize) {
                        v.extend_from_slice(&full[(o * n + i) * inner..(o * n + i + 1) * inner]);
                    }
                }
                v
            }
            _ => full.to_vec(),
        };
        let err = errors(&got, &want);
        eprintln!("GL frame1.{name}: {err}");
        worst = (worst.0.max(err.l2), worst.1.max(err.max));
        // tests/end_to_end.rs's FP32_BOUNDS.
        assert!(err.l2 < 2e-5 && err.max < 5e-5, "frame1.{name} on GL: {err}");
    }
    eprintln!("GL frame 1: worst rel L2 {:.2e}, worst max|err|/max|ref| {:.2e}", worst.0, worst.1);
}
