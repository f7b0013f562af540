//! The core kernels (element-wise, LayerNorm, GroupNorm(1, C), softmax, permute) against their
//! CPU references: awkward sizes (not multiples of any workgroup size, including 1), outputs
//! poisoned with NaN, relative error below 1e-4.

mod common;
use common::*;

use ssr_gpu::device::AdapterClass;
use ssr_gpu::kernels::elementwise::{self, binary_reference, unary_reference, BinaryOp};
use ssr_gpu::kernels::norm::{self, concat_last_reference, group_norm1_reference, layer_norm_reference};
use ssr_gpu::kernels::permute::{self, permute_reference, PermuteVariant};
use ssr_gpu::kernels::softmax::{self, softmax_reference, SoftmaxVariant};
use ssr_gpu::kernels::Activation;
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::{numel, DType};

const BOUND: f64 = 1e-4;

thread_local! {
    /// Build graphs for the other adapter class (its workgroup shapes) than the one the tests run on.
    static OTHER_CLASS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn new_graph(ctx: &ssr_gpu::GpuContext) -> Graph {
    let mut g = Graph::new(ctx);
    if OTHER_CLASS.with(|f| f.get()) {
        let t = g.target_mut();
        t.class = match t.class {
            AdapterClass::Cpu => AdapterClass::Gpu,
            AdapterClass::Gpu => AdapterClass::Cpu,
        };
    }
    g
}

// ---------------------------------------------------------------- element-wise

fn check_binary(seed: u64, sa: &[usize], sb: &[usize], op: BinaryOp, act: Activation) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let a = rng.vec(numel(sa), -2.0, 2.0);
    let b = rng.vec(numel(sb), -2.0, 2.0);
    let mut g = new_graph(&gpu.ctx);
    let ta = g.input("a", sa, DType::F32);
    let tb = g.input("b", sb, DType::F32);
    let y = elementwise::binary(&mut g, "y", op, ta, tb, act).unwrap();
    g.mark_output(y).unwrap();
    let (_, out) = run(g, &[("a", &a), ("b", &b)]);
    let want = binary_reference(&a, sa, &b, sb, op, act);
    assert_close(&format!("{op:?}+{act:?} {sa:?} {sb:?}"), &out.tensors["y"], &want, BOUND);
}

#[test]
fn binary_broadcasting() {
    let cases: &[(&[usize], &[usize])] = &[
        (&[1], &[1]),
        (&[7], &[1]),
        (&[1], &[5]),
        (&[1000, 256], &[256]),
        (&[6, 240, 256], &[6, 1, 256]),
        (&[3, 1, 5], &[4, 1]),
        (&[2, 3, 4, 5], &[2, 1, 4, 1]),
        (&[1, 3, 1, 7], &[5, 1, 6, 1]),
        (&[2, 3, 4, 5, 6], &[2, 3, 4, 5, 6]),
        (&[2, 3, 4, 5, 6], &[3, 1, 5, 6]),
        (&[1023], &[1023]),
    ];
    let mut seed = 1;
    for (sa, sb) in cases {
        for op in [BinaryOp::Add, BinaryOp::Sub, BinaryOp::Mul] {
            check_binary(seed, sa, sb, op, Activation::None);
            seed += 1;
        }
    }
}

#[test]
fn binary_with_activation() {
    let mut seed = 100;
    for act in [Activation::Relu, Activation::Gelu, Activation::Sigmoid] {
        check_binary(seed, &[37, 129], &[37, 1], BinaryOp::Add, act);
        check_binary(seed + 1, &[1], &[1], BinaryOp::Add, act);
        check_binary(seed + 2, &[5, 1, 33], &[1, 9, 33], BinaryOp::Mul, act);
        seed += 3;
    }
}

#[test]
fn unary_activation_and_scale() {
    let gpu = gpu();
    let mut seed = 200;
    for &n in &[1usize, 3, 1023, 100_001] {
        for (act, s) in [
            (Activation::Relu, 1.0),
            (Activation::Gelu, 1.0),
            (Activation::Sigmoid, 1.0),
            (Activation::None, -0.37),
            (Activation::Gelu, 2.5),
        ] {
            let mut rng = Rng::new(seed);
            seed += 1;
            let x = rng.vec(n, -4.0, 4.0);
            let mut g = new_graph(&gpu.ctx);
            let tx = g.input("x", &[n], DType::F32);
            let y = elementwise::unary(&mut g, "y", tx, act, s).unwrap();
            g.mark_output(y).unwrap();
            let (_, out) = run(g, &[("x", &x)]);
            assert_close(
                &format!("unary {act:?} scale {s} n={n}"),
                &out.tensors["y"],
                &unary_reference(&x, act, s),
                BOUND,
            );
        }
    }
}

#[test]
fn elementwise_shape_errors() {
    let gpu = gpu();
    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[4, 5], DType::F32);
    let b = g.input("b", &[4], DType::F32);
    let e = elementwise::add(&mut g, "y", a, b).unwrap_err().to_string();
    assert!(e.contains("do not broadcast") && e.contains("[4, 5]"), "{e}");
    let c = g.input("c", &[2, 3, 4, 5, 6], DType::F32);
    let d = g.input("d", &[2, 1, 4, 1, 6], DType::F32);
    let e = elementwise::mul(&mut g, "y2", c, d).unwrap_err().to_string();
    assert!(e.contains("at most 4"), "{e}");
}

// ---------------------------------------------------------------- LayerNorm

fn check_layer_norm(seed: u64, rows: usize, c: usize, affine: (bool, bool), offset: f32) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(rows * c, offset - 1.0, offset + 1.0);
    let gm = rng.vec(c, 0.5, 1.5);
    let bt = rng.vec(c, -0.5, 0.5);
    let mut g = new_graph(&gpu.ctx);
    let tx = g.input("x", &[rows, c], DType::F32);
    let tg = affine.0.then(|| g.input("g", &[c], DType::F32));
    let tb = affine.1.then(|| g.input("b", &[c], DType::F32));
    let y = norm::layer_norm(&mut g, "y", tx, tg, tb, 1e-5).unwrap();
    g.mark_output(y).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("x", &x)];
    if affine.0 {
        inputs.push(("g", &gm));
    }
    if affine.1 {
        inputs.push(("b", &bt));
    }
    let (_, out) = run(g, &inputs);
    let want = layer_norm_reference(&x, c, affine.0.then_some(&gm[..]), affine.1.then_some(&bt[..]), 1e-5);
    let what = format!("layer_norm {rows}x{c} affine={affine:?} offset={offset}");
    eprintln!("{what}: rel error {:e}", rel_error(&out.tensors["y"], &want));
    assert_close(&what, &out.tensors["y"], &want, BOUND);
}

#[test]
fn layer_norm_sizes() {
    let mut seed = 300;
    for &(rows, c) in &[(1, 1), (1, 3), (5, 3), (3, 4), (9, 12), (7, 257), (1000, 256), (123, 512), (2, 5000)] {
        for affine in [(true, true), (false, false), (true, false)] {
            check_layer_norm(seed, rows, c, affine, 0.0);
            seed += 1;
        }
    }
    // Large common offset (the mean dominates): two-pass in f32 must keep the deviations.
    check_layer_norm(seed, 300, 256, (true, true), 100.0);
    check_layer_norm(seed + 1, 10000, 256, (false, false), 3.0);
}

#[test]
fn layer_norm_shape_errors() {
    let gpu = gpu();
    let mut g = new_graph(&gpu.ctx);
    let x = g.input("x", &[10, 256], DType::F32);
    let gm = g.input("g", &[255], DType::F32);
    let e = norm::layer_norm(&mut g, "y", x, Some(gm), None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("gamma shape [255], expected [256]"), "{e}");
}

// ---------------------------------------------------------------- GroupNorm(1, C)

fn check_group_norm(seed: u64, l: usize, c: usize, affine: bool, offset: f32) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(l * c, offset - 1.0, offset + 1.0);
    let gm = rng.vec(c, 0.5, 1.5);
    let bt = rng.vec(c, -0.5, 0.5);
    let mut g = new_graph(&gpu.ctx);
    let tx = g.input("x", &[l, c], DType::F32);
    let (tg, tb) = if affine {
        (Some(g.input("g", &[c], DType::F32)), Some(g.input("b", &[c], DType::F32)))
    } else {
        (None, None)
    };
    let y = norm::group_norm1(&mut g, "y", tx, tg, tb, 1e-6).unwrap();
    g.mark_output(y).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("x", &x)];
    if affine {
        inputs.push(("g", &gm));
        inputs.push(("b", &bt));
    }
    let (_, out) = run(g, &inputs);
    let want = group_norm1_reference(&x, c, affine.then_some(&gm[..]), affine.then_some(&bt[..]), 1e-6);
    let what = format!("group_norm1 [{l}, {c}] affine={affine} offset={offset}");
    eprintln!("{what}: rel error {:e}", rel_error(&out.tensors["y"], &want));
    assert_close(&what, &out.tensors["y"], &want, BOUND);
}

fn check_group_norm_concat(seed: u64, l: usize, ca: usize, cb: usize, offset: f32) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let a = rng.vec(l * ca, offset - 1.0, offset + 1.0);
    // The second half on a different scale, as the positional half differs from the BEV half.
    let b = rng.vec(l * cb, offset - 3.0, offset + 2.0);
    let c = ca + cb;
    let gm = rng.vec(c, 0.5, 1.5);
    let bt = rng.vec(c, -0.5, 0.5);
    let mut g = new_graph(&gpu.ctx);
    let ta = g.input("a", &[l, ca], DType::F32);
    let tb = g.input("b", &[l, cb], DType::F32);
    let tg = g.input("g", &[c], DType::F32);
    let tbe = g.input("beta", &[c], DType::F32);
    let y = norm::group_norm1_concat(&mut g, "y", ta, tb, Some(tg), Some(tbe), 1e-6).unwrap();
    assert_eq!(g.shape(y), &[l, c]);
    g.mark_output(y).unwrap();
    let (_, out) = run(g, &[("a", &a), ("b", &b), ("g", &gm), ("beta", &bt)]);
    let x = concat_last_reference(&a, ca, &b, cb);
    let want = group_norm1_reference(&x, c, Some(&gm), Some(&bt), 1e-6);
    let what = format!("group_norm1 concat [{l}, {ca}+{cb}] offset={offset}");
    eprintln!("{what}: rel error {:e}", rel_error(&out.tensors["y"], &want));
    assert_close(&what, &out.tensors["y"], &want, BOUND);
}

#[test]
fn group_norm_sizes() {
    let mut seed = 400;
    for &(l, c) in &[(1, 1), (1, 5), (5, 3), (1, 4), (37, 12), (1000, 257), (16, 256), (64, 256), (3001, 3)] {
        for affine in [true, false] {
            check_group_norm(seed, l, c, affine, 0.0);
            seed += 1;
        }
    }
}

#[test]
fn group_norm_large_offset_model_size() {
    // The TokenLearner's GroupNorm: 10000 x 512 = 5.12 M values around 100 ± 1.
    check_group_norm(450, 10000, 512, true, 100.0);
}

#[test]
fn group_norm_concat() {
    check_group_norm_concat(500, 1, 1, 2, 0.0);
    check_group_norm_concat(501, 333, 100, 7, 0.0);
    check_group_norm_concat(502, 17, 3, 256, -5.0);
    // Whole quads on both sides of the boundary (the vec4 path), a partial last chunk.
    check_group_norm_concat(504, 13, 4, 8, 1.0);
    // concat(B_navi, P) at model size, with a large offset.
    check_group_norm_concat(503, 10000, 256, 256, 100.0);
}

#[test]
fn group_norm_shape_errors() {
    let gpu = gpu();
    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[10, 256], DType::F32);
    let b = g.input("b", &[11, 256], DType::F32);
    let e = norm::group_norm1_concat(&mut g, "y", a, b, None, None, 1e-6).unwrap_err().to_string();
    assert!(e.contains("cannot concatenate [10, 256] and [11, 256]"), "{e}");
    let gm = g.input("g", &[256], DType::F32);
    let c = g.input("c", &[10, 256], DType::F32);
    let e = norm::group_norm1_concat(&mut g, "y2", a, c, Some(gm), None, 1e-6).unwrap_err().to_string();
    assert!(e.contains("gamma shape [256], expected [512]"), "{e}");
}

// ---------------------------------------------------------------- softmax

fn check_softmax(seed: u64, rows: usize, len: usize, scale: f32, variant: SoftmaxVariant) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(rows * len, -30.0, 30.0);
    let mut g = new_graph(&gpu.ctx);
    let tx = g.input("x", &[rows, len], DType::F32);
    let y = softmax::softmax_variant(&mut g, "y", tx, scale, variant).unwrap();
    g.mark_output(y).unwrap();
    let (_, out) = run(g, &[("x", &x)]);
    let want = softmax_reference(&x, len, scale);
    let what = format!("softmax {rows}x{len} scale={scale} {variant:?}");
    eprintln!("{what}: rel error {:e}", rel_error(&out.tensors["y"], &want));
    assert_close(&what, &out.tensors["y"], &want, BOUND);
}

#[test]
fn softmax_rows() {
    let mut seed = 600;
    for &(rows, len) in &[(1, 1), (3, 7), (1, 65), (37, 1000), (16, 10000), (2, 10007)] {
        for variant in [SoftmaxVariant::Auto, SoftmaxVariant::WorkgroupPerRow] {
            check_softmax(seed, rows, len, 1.0, variant);
            seed += 1;
        }
    }
    for &(rows, len) in &[(1, 1), (65, 16), (1000, 17), (7, 64), (3, 200)] {
        check_softmax(seed, rows, len, 0.125, SoftmaxVariant::ThreadPerRow);
        check_softmax(seed + 1, rows, len, -1.3, SoftmaxVariant::Auto);
        seed += 2;
    }
    // Attention-shaped: 8 heads x 16 queries over 64 keys, 3-D input.
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(8 * 16 * 64, -3.0, 3.0);
    let mut g = new_graph(&gpu.ctx);
    let tx = g.input("x", &[8, 16, 64], DType::F32);
    let y = softmax::softmax(&mut g, "y", tx, 0.176_776_7).unwrap();
    g.mark_output(y).unwrap();
    let (_, out) = run(g, &[("x", &x)]);
    assert_close("softmax [8,16,64]", &out.tensors["y"], &softmax_reference(&x, 64, 0.176_776_7), BOUND);
}

#[test]
fn softmax_shape_errors() {
    let gpu = gpu();
    let mut g = new_graph(&gpu.ctx);
    let x = g.input("x", &[4, 0], DType::F32);
    let e = softmax::softmax(&mut g, "y", x, 1.0).unwrap_err().to_string();
    assert!(e.contains("softmax of a tensor of shape [4, 0]"), "{e}");
}

// ---------------------------------------------------------------- permute

fn check_permute(seed: u64, shape: &[usize], perm: &[usize], variant: PermuteVariant) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(numel(shape), -1.0, 1.0);
    let mut g = new_graph(&gpu.ctx);
    let tx = g.input("x", shape, DType::F32);
    let y = permute::permute_variant(&mut g, "y", tx, perm, variant).unwrap();
    g.mark_output(y).unwrap();
    let (_, out) = run(g, &[("x", &x)]);
    let want = permute_reference(&x, shape, perm);
    assert_close(&format!("permute {shape:?} by {perm:?} {variant:?}"), &out.tensors["y"], &want, BOUND);
}

fn all_perms(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for p in all_perms(n - 1) {
        for i in 0..n {
            let mut q = p.clone();
            q.insert(i, n - 1);
            out.push(q);
        }
    }
    out
}

#[test]
fn permute_every_axis_order() {
    let mut seed = 700;
    for p in all_perms(3) {
        check_permute(seed, &[5, 7, 3], &p, PermuteVariant::Auto);
        seed += 1;
    }
    for p in all_perms(4) {
        check_permute(seed, &[2, 3, 4, 5], &p, PermuteVariant::Auto);
        seed += 1;
    }
    check_permute(seed, &[1], &[0], PermuteVariant::Auto);
    check_permute(seed + 1, &[1, 1], &[1, 0], PermuteVariant::Auto);
    check_permute(seed + 2, &[3, 1, 5], &[2, 1, 0], PermuteVariant::Auto);
}

#[test]
fn permute_transposes_gather_and_tiled() {
    let mut seed = 800;
    for (shape, perm) in [
        (vec![1000usize, 256], vec![1usize, 0]),
        (vec![33, 65], vec![1, 0]),
        (vec![3, 50, 33], vec![0, 2, 1]),
        (vec![2, 5], vec![1, 0]),
        (vec![2, 3, 38, 64], vec![0, 2, 3, 1]),
        (vec![1, 37, 3], vec![0, 2, 1]),
    ] {
        for v in [PermuteVariant::Gather, PermuteVariant::Tiled] {
            check_permute(seed, &shape, &perm, v);
            seed += 1;
        }
    }
    // NCHW -> NHWC of the camera input at model size.
    check_permute(seed, &[6, 3, 384, 640], &[0, 2, 3, 1], PermuteVariant::Auto);
}

#[test]
fn permute_shape_errors() {
    let gpu = gpu();
    let mut g = new_graph(&gpu.ctx);
    let x = g.input("x", &[2, 3, 4], DType::F32);
    let e = permute::permute(&mut g, "y", x, &[0, 0, 1]).unwrap_err().to_string();
    assert!(e.contains("[0, 0, 1] is not a permutation of the axes of [2, 3, 4]"), "{e}");
    let e = permute::permute_variant(&mut g, "y2", x, &[1, 0, 2], PermuteVariant::Tiled).unwrap_err().to_string();
    assert!(e.contains("not a batched 2-D transpose"), "{e}");
}

// ---------------------------------------------------------------- the other adapter class

/// The variants the other adapter class selects (workgroup sizes, elements per invocation),
/// run on whatever adapter the tests have: GPU-class shapes on lavapipe, and vice versa.
#[test]
fn other_adapter_class_variants() {
    OTHER_CLASS.with(|f| f.set(true));
    check_binary(900, &[6, 240, 256], &[6, 1, 256], BinaryOp::Add, Activation::Relu);
    check_binary(901, &[3, 1, 5], &[4, 1], BinaryOp::Mul, Activation::Gelu);
    check_layer_norm(902, 37, 257, (true, true), 1.0);
    check_layer_norm(903, 1, 1, (false, false), 0.0);
    check_group_norm(904, 1000, 257, true, 100.0);
    check_group_norm(905, 1, 1, true, 0.0);
    check_group_norm_concat(906, 333, 100, 7, 10.0);
    check_softmax(907, 16, 10000, 1.0, SoftmaxVariant::Auto);
    check_softmax(908, 100, 33, 0.5, SoftmaxVariant::Auto);
    check_softmax(909, 3, 5, 1.0, SoftmaxVariant::WorkgroupPerRow);
    check_permute(910, &[2, 3, 38, 64], &[0, 2, 3, 1], PermuteVariant::Auto);
    check_permute(911, &[3, 50, 33], &[0, 2, 1], PermuteVariant::Tiled);
    check_permute(912, &[2, 3, 4, 5], &[3, 1, 0, 2], PermuteVariant::Auto);
}

/// `Graph::stage_per_op` (bench --per-dispatch): every dispatch gets its own timed pass, named
/// "stage · label", and the results are those of the unsplit graph.
#[test]
fn per_dispatch_profile_times_each_op_and_keeps_results() {
    let gpu = gpu();
    assert!(gpu.ctx.caps.timestamps, "the test adapter (lavapipe) has timestamp queries");
    let mut rng = Rng::new(77);
    let (xv, bv) = (rng.vec(37 * 12, -1.0, 1.0), rng.vec(12, -1.0, 1.0));
    let build = |split: bool| {
        let mut g = new_graph(&gpu.ctx);
        g.set_stage("probe");
        let x = g.input("x", &[37, 12], DType::F32);
        let b = g.input("b", &[12], DType::F32);
        let s = elementwise::add(&mut g, "sum", x, b).unwrap();
        let y = norm::layer_norm(&mut g, "normed", s, None, None, 1e-5).unwrap();
        g.mark_output(y).unwrap();
        if split {
            g.stage_per_op();
        }
        let mut plan = g.compile(&gpu.ctx, &gpu.registry).unwrap();
        assert!(plan.enable_profiling(&gpu.ctx));
        plan.run(&gpu.ctx, &[("x", &xv), ("b", &bv)]).unwrap()
    };
    let (whole, split) = (build(false), build(true));
    let names = |o: &ssr_gpu::graph::RunOutputs| o.stage_ns.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&whole), ["probe"]);
    assert_eq!(names(&split), ["probe · sum", "probe · normed"]);
    assert_eq!(whole.tensors["normed"], split.tensors["normed"]);
    assert!(whole.tensors["normed"].iter().all(|v| v.is_finite()));
}

// ---------------------------------------------------------------- timings (not a check)

fn time_graph(what: &str, g: Graph, inputs: &[(&str, &[f32])]) {
    let gpu = gpu();
    let mut plan = g.compile(&gpu.ctx, &gpu.registry).expect("compile");
    let profiled = plan.enable_profiling(&gpu.ctx);
    plan.run(&gpu.ctx, inputs).expect("run");
    let reps = 5;
    let t = std::time::Instant::now();
    let mut gpu_ns = 0u64;
    for _ in 0..reps {
        let out = plan.run(&gpu.ctx, inputs).expect("run");
        gpu_ns += out.stage_ns.iter().map(|(_, ns)| ns).sum::<u64>();
    }
    let wall = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
    let kernels = if profiled { format!("{:.2} ms", gpu_ns as f64 * 1e-6 / reps as f64) } else { "n/a".into() };
    eprintln!("{what}: {wall:.2} ms per run (wall, with transfers), kernels {kernels}");
}

/// Wall time per run of the model-size core ops (`cargo test --release --test kernels_core --
/// --ignored --nocapture`), upload of the inputs and readback of a 16-value output included.
#[test]
#[ignore]
fn core_kernel_timings() {
    let gpu = gpu();
    let mut rng = Rng::new(9);
    let big = rng.vec(10000 * 512, -1.0, 1.0);
    let chan = rng.vec(512, 0.5, 1.5);
    // Each graph ends in a tiny LayerNorm-free probe: mark a 16-value softmax of the result's
    // first row as output would add work, so just mark the result itself (readback included).
    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[10000, 256], DType::F32);
    let b = g.input("b", &[256], DType::F32);
    let y = elementwise::mul(&mut g, "y", a, b).unwrap();
    g.mark_output(y).unwrap();
    time_graph("mul [10000,256]*[256]", g, &[("a", &big[..2_560_000]), ("b", &chan[..256])]);

    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[10000, 256], DType::F32);
    let y = norm::layer_norm(&mut g, "y", a, None, None, 1e-5).unwrap();
    g.mark_output(y).unwrap();
    time_graph("layer_norm [10000,256]", g, &[("a", &big[..2_560_000])]);

    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[10000, 256], DType::F32);
    let b = g.input("b", &[10000, 256], DType::F32);
    let gm = g.input("g", &[512], DType::F32);
    let y = norm::group_norm1_concat(&mut g, "y", a, b, Some(gm), Some(gm), 1e-6).unwrap();
    g.mark_output(y).unwrap();
    time_graph(
        "group_norm1 concat [10000,256+256]",
        g,
        &[("a", &big[..2_560_000]), ("b", &big[2_560_000..]), ("g", &chan)],
    );

    let mut g = new_graph(&gpu.ctx);
    let a = g.input("a", &[16, 10000], DType::F32);
    let y = softmax::softmax(&mut g, "y", a, 1.0).unwrap();
    g.mark_output(y).unwrap();
    time_graph("softmax [16,10000]", g, &[("a", &big[..160_000])]);

    for v in [PermuteVariant::Gather, PermuteVariant::Tiled] {
        let mut g = new_graph(&gpu.ctx);
        let a = g.input("a", &[10000, 256], DType::F32);
        let y = permute::permute_variant(&mut g, "y", a, &[1, 0], v).unwrap();
        g.mark_output(y).unwrap();
        time_graph(&format!("transpose [10000,256] {v:?}"), g, &[("a", &big[..2_560_000])]);
    }
    let img = rng.vec(6 * 3 * 384 * 640, 0.0, 1.0);
    for v in [PermuteVariant::Gather, PermuteVariant::Tiled] {
        let mut g = new_graph(&gpu.ctx);
        let a = g.input("a", &[6, 3, 384, 640], DType::F32);
        let y = permute::permute_variant(&mut g, "y", a, &[0, 2, 3, 1], v).unwrap();
        g.mark_output(y).unwrap();
        time_graph(&format!("NCHW->NHWC [6,3,384,640] {v:?}"), g, &[("a", &img)]);
    }
}
