//! The static graph executor: liveness-based buffer reuse, one submit per run, state carried by a
//! copy op into an external buffer, determinism, and clear errors for bad runs.

mod common;
use common::*;

use ssr_gpu::kernels::matmul::{self, matmul_reference, Activation, BLayout};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::{DType, GpuTensor};

/// x -> 5 chained linear layers (ReLU) -> identity -> y. Each intermediate is dead two ops later, so the pool
/// needs two buffers where a naive plan allocates five.
#[test]
fn chain_reuses_intermediates_and_submits_once() {
    let gpu = gpu();
    let (m, d) = (37, 24);
    let mut rng = Rng::new(7);
    let x = rng.vec(m * d, -1.0, 1.0);
    let ws: Vec<Vec<f32>> = (0..5).map(|_| rng.vec(d * d, -0.4, 0.4)).collect();

    let mut g = Graph::new(&gpu.ctx);
    let tx = g.input("x", &[m, d], DType::F32);
    let mut cur = tx;
    for (i, w) in ws.iter().enumerate() {
        let tw = GpuTensor::from_f32(&gpu.ctx, "w", &[d, d], w, DType::F32).unwrap();
        let tw = g.external(&format!("w{i}"), &tw);
        cur = matmul::linear(&mut g, &format!("h{i}"), cur, tw, None, Activation::Relu).unwrap();
    }
    let eye = g_external_identity(&mut g, d);
    let y = matmul::linear(&mut g, "y", cur, eye, None, Activation::None).unwrap();
    g.mark_output(y).unwrap();

    let plan = g.compile(&gpu.ctx, &gpu.registry).unwrap();
    let s = plan.stats().clone();
    assert_eq!(s.dispatches, 6);
    assert!(s.pooled_bytes < s.intermediate_bytes, "no reuse: {s:?}");
    assert_eq!(s.pooled_buffers, 2, "{s:?}");

    plan.poison(&gpu.ctx, f32::NAN);
    let before = plan.submits();
    let out1 = plan.run(&gpu.ctx, &[("x", &x)]).unwrap();
    assert_eq!(plan.submits() - before, 1, "a run must be exactly one submit");
    let out2 = plan.run(&gpu.ctx, &[("x", &x)]).unwrap();
    assert_eq!(out1.tensors["y"], out2.tensors["y"], "same inputs must give bit-identical outputs");

    let mut want = x.clone();
    for w in &ws {
        want = matmul_reference(&want, w, None, None, 1, m, d, d, BLayout::NK, Activation::Relu);
    }
    assert_close("chain", &out1.tensors["y"], &want, 1e-4);
}

fn g_external_identity(g: &mut Graph, d: usize) -> ssr_gpu::graph::TensorId {
    let mut eye = vec![0f32; d * d];
    for i in 0..d {
        eye[i * d + i] = 1.0;
    }
    let t = GpuTensor::from_f32(&gpu().ctx, "eye", &[d, d], &eye, DType::F32).unwrap();
    g.external("eye", &t)
}

/// A state buffer owned outside the graph is updated by a copy op at the end of each run and read
/// by the next run (how a session carries prev_bev).
#[test]
fn copy_into_external_state_carries_to_next_run() {
    let gpu = gpu();
    let d = 5;
    let state = GpuTensor::from_f32(&gpu.ctx, "state", &[1, d], &[0.0; 5], DType::F32).unwrap();
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("x", &[1, d], DType::F32);
    let s = g.external("state", &state);
    let eye = g_external_identity(&mut g, d);
    // y = x·I + state
    let y = matmul::matmul(&mut g, "y", x, eye, None, Some(s), Default::default()).unwrap();
    g.mark_output(y).unwrap();
    g.copy("carry", y, s).unwrap();
    let plan = g.compile(&gpu.ctx, &gpu.registry).unwrap();
    let x1 = [1.0, 2.0, 3.0, 4.0, 5.0];
    let r1 = plan.run(&gpu.ctx, &[("x", &x1)]).unwrap();
    assert_eq!(r1.tensors["y"], x1.to_vec());
    let r2 = plan.run(&gpu.ctx, &[("x", &x1)]).unwrap();
    assert_eq!(r2.tensors["y"], vec![2.0, 4.0, 6.0, 8.0, 10.0]);
    assert_eq!(state.to_f32(&gpu.ctx).unwrap(), vec![2.0, 4.0, 6.0, 8.0, 10.0]);
}

/// A tensor made in parts (how a CPU adapter runs the stem's conv: `conv2d::conv2d`): two GEMMs
/// write their rows into tensors of their own, `copy_into` places each at its row in the whole,
/// which a third op reads. Poisoned before the run, so every value must come from a part; bad
/// offsets and sizes are graph errors.
#[test]
fn copy_into_places_the_parts_of_a_tensor() {
    let gpu = gpu();
    let d = 6;
    let mut rng = Rng::new(11);
    let (x1, x2) = (rng.vec(3 * d, -1.0, 1.0), rng.vec(2 * d, -1.0, 1.0));
    let mut g = Graph::new(&gpu.ctx);
    let (t1, t2) = (g.input("x1", &[3, d], DType::F32), g.input("x2", &[2, d], DType::F32));
    let eye = g_external_identity(&mut g, d);
    let p1 = matmul::linear(&mut g, "part 1", t1, eye, None, Activation::None).unwrap();
    let p2 = matmul::linear(&mut g, "part 2", t2, eye, None, Activation::Relu).unwrap();
    let whole = g.tensor("whole", &[5, d], DType::F32);
    g.copy_into("part 1 into place", p1, whole, 0).unwrap();
    g.copy_into("part 2 into place", p2, whole, 3 * d * 4).unwrap();
    let y = matmul::linear(&mut g, "y", whole, eye, None, Activation::None).unwrap();
    g.mark_output(y).unwrap();
    for (offset, what) in [(2, "byte 2"), (4 * d * 4, "byte 96")] {
        let e = g.copy_into("bad", p2, whole, offset).unwrap_err().to_string();
        assert!(e.contains(what) && e.contains("within the tensor"), "{e}");
    }
    let plan = g.compile(&gpu.ctx, &gpu.registry).unwrap();
    plan.poison(&gpu.ctx, f32::NAN);
    let out = plan.run(&gpu.ctx, &[("x1", &x1), ("x2", &x2)]).unwrap();
    let want: Vec<f32> = x1.iter().copied().chain(x2.iter().map(|v| v.max(0.0))).collect();
    assert_eq!(out.tensors["y"], want);
}

#[test]
fn bad_runs_give_clear_errors() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let a = g.input("a", &[3, 4], DType::F32);
    let b = g.input("b", &[4, 2], DType::F32);
    let c = matmul::matmul(
        &mut g,
        "c",
        a,
        b,
        None,
        None,
        ssr_gpu::kernels::matmul::MatmulOptions { b_layout: BLayout::KN, ..Default::default() },
    )
    .unwrap();
    g.mark_output(c).unwrap();
    let plan = g.compile(&gpu.ctx, &gpu.registry).unwrap();
    let e = plan.run(&gpu.ctx, &[("a", &[0.0; 12])]).unwrap_err().to_string();
    assert!(e.contains("missing graph inputs") && e.contains('b'), "{e}");
    let e = plan.run(&gpu.ctx, &[("a", &[0.0; 11]), ("b", &[0.0; 8])]).unwrap_err().to_string();
    assert!(e.contains("input 'a' has 11 values"), "{e}");
    let e = plan.run(&gpu.ctx, &[("a", &[0.0; 12]), ("zz", &[0.0; 8])]).unwrap_err().to_string();
    assert!(e.contains("missing graph inputs") || e.contains("no input 'zz'"), "{e}");
}

/// A kernel whose source does not compile is a typed error naming the kernel, not a panic.
#[test]
fn shader_compile_error_is_typed() {
    use ssr_gpu::kernels::registry::{Define, KernelKey};
    let gpu = gpu();
    // A kernel whose constants make the WGSL invalid (a division by a zero constant).
    let key = KernelKey::new(
        "matmul",
        "main",
        vec![
            Define::U32("BM", 64),
            Define::U32("BN", 64),
            Define::U32("BK", 8),
            Define::U32("TM", 0),
            Define::U32("TN", 4),
            Define::Bool("B_TRANSPOSED", true),
            Define::Bool("HAS_BIAS", false),
            Define::Bool("HAS_RESIDUAL", false),
            Define::U32("ACT", 0),
            Define::Bool("VEC4_OUT", false),
            Define::Bool("VEC4_A", false),
            Define::Bool("VEC4_B", false),
        ],
    )
    .with_generated("acc_decl", String::new())
    .with_generated("tile_loads", String::new())
    .with_generated("acc_step", String::new())
    .with_generated("acc_store", String::new());
    let e = gpu.registry.get(&gpu.ctx, &key).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("matmul/main") && msg.contains("failed to compile"), "{msg}");
    // An entry point the file does not have is the same kind of error.
    let e = gpu.registry.get(&gpu.ctx, &KernelKey::new("activation", "main", vec![])).unwrap_err().to_string();
    assert!(e.contains("activation/main") && e.contains("failed to compile"), "{e}");
    // The device is still usable afterwards.
    let t = GpuTensor::from_f32(&gpu.ctx, "t", &[2], &[1.0, 2.0], DType::F32).unwrap();
    assert_eq!(t.to_f32(&gpu.ctx).unwrap(), vec![1.0, 2.0]);
}

/// Whether the tests' adapter has a driver pipeline cache. wgpu 30 has one on every Vulkan adapter
/// and on no other backend, so where it is missing on Vulkan the test fails instead of skipping.
fn has_pipeline_cache() -> bool {
    let ctx = &gpu().ctx;
    let vulkan = ctx.adapter_info.backend == wgpu::Backend::Vulkan;
    assert_eq!(ctx.caps.pipeline_cache, vulkan, "PIPELINE_CACHE on {:?}", ctx.adapter_info.backend);
    vulkan
}

/// The driver pipeline cache is persisted to disk and a second registry starts from it.
#[test]
fn pipeline_cache_persists_to_disk() {
    use ssr_gpu::kernels::registry::KernelRegistry;
    let gpu = gpu();
    let dir = tempfile::tempdir().unwrap();
    let build = |reg: &KernelRegistry| {
        let mut g = Graph::new(&gpu.ctx);
        let a = g.input("a", &[3, 4], DType::F32);
        let b = g.input("b", &[5, 4], DType::F32);
        let c = matmul::linear(&mut g, "c", a, b, None, Activation::Gelu).unwrap();
        g.mark_output(c).unwrap();
        let plan = g.compile(&gpu.ctx, reg).unwrap();
        plan.run(&gpu.ctx, &[("a", &[0.5; 12]), ("b", &[0.25; 20])]).unwrap().tensors["c"].clone()
    };
    let r1 = KernelRegistry::with_disk_cache(&gpu.ctx, dir.path());
    let out1 = build(&r1);
    let written = r1.save_cache().unwrap();
    let files = std::fs::read_dir(dir.path()).unwrap().count();
    if has_pipeline_cache() {
        assert!(written > 0, "Vulkan with PIPELINE_CACHE must persist something");
        assert_eq!(files, 1, "one cache file");
    } else {
        assert_eq!((written, files), (0, 0), "nothing to persist without PIPELINE_CACHE");
    }
    let r2 = KernelRegistry::with_disk_cache(&gpu.ctx, dir.path());
    assert_eq!(r2.loaded_cache_bytes(), written, "the second registry starts from the saved file");
    assert_eq!(build(&r2), out1);
}

/// A corrupt (or truncated, or foreign) pipeline-cache file is a cold start: same outputs, and
/// saving replaces it.
#[test]
fn corrupt_pipeline_cache_is_a_cold_start() {
    use ssr_gpu::kernels::registry::KernelRegistry;
    let gpu = gpu();
    let dir = tempfile::tempdir().unwrap();
    let build = |reg: &KernelRegistry| {
        let mut g = Graph::new(&gpu.ctx);
        let a = g.input("a", &[7, 9], DType::F32);
        let b = g.input("b", &[6, 9], DType::F32);
        let c = matmul::linear(&mut g, "c", a, b, None, Activation::Sigmoid).unwrap();
        g.mark_output(c).unwrap();
        let plan = g.compile(&gpu.ctx, reg).unwrap();
        plan.poison(&gpu.ctx, f32::NAN);
        let a: Vec<f32> = (0..63).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..54).map(|i| (i as f32 * 0.11).cos()).collect();
        plan.run(&gpu.ctx, &[("a", &a), ("b", &b)]).unwrap().tensors["c"].clone()
    };
    let cold = build(&KernelRegistry::new(&gpu.ctx));
    let r1 = KernelRegistry::with_disk_cache(&gpu.ctx, dir.path());
    let Some(file) = r1.cache_file().map(|f| f.to_path_buf()) else {
        assert!(!has_pipeline_cache(), "a Vulkan registry with a cache directory has no cache file");
        eprintln!("{:?} has no pipeline cache (wgpu): nothing to corrupt", gpu.ctx.adapter_info.backend);
        return;
    };
    build(&r1);
    let written = r1.save_cache().unwrap();
    let valid = std::fs::read(&file).unwrap();
    let mut flipped = valid.clone();
    flipped.iter_mut().skip(valid.len() / 2).for_each(|b| *b ^= 0x5a);
    for bad in [b"garbage".to_vec(), valid[..valid.len() / 2].to_vec(), flipped, vec![0u8; 4096]] {
        std::fs::write(&file, &bad).unwrap();
        let r = KernelRegistry::with_disk_cache(&gpu.ctx, dir.path());
        assert_eq!(r.loaded_cache_bytes(), bad.len());
        assert_eq!(build(&r), cold, "a corrupt cache must not change the outputs");
        assert_eq!(r.save_cache().unwrap(), written);
    }
}
