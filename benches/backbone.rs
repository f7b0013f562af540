//! Backbone throughput: every distinct conv shape class of ResNet-50 at the real model shapes
//! (6 cameras × 384 × 640), the max-pool, and the whole backbone + FPN at full size.
//! Criterion reports "elements/s"; each element is one FLOP (2·M·N·K per conv), so read the
//! throughput as FLOP/s.
//!
//! The whole stage (~243 GFLOP, tens of seconds per run on lavapipe) is timed outside criterion:
//! `SSR_BENCH_FULL_RUNS` runs (default 3) after one warm-up, best and median printed with the
//! FLOPs and GPU time of every stage. `SSR_BENCH_SHAPES=<substring>` filters the per-shape
//! benches (`SSR_BENCH_SHAPES=none` skips them); `SSR_BENCH_FULL_RUNS=0` skips the whole stage.

use std::collections::BTreeMap;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ssr_gpu::kernels::conv2d::{conv2d, Conv2dOptions, FeatureMap, Layout};
use ssr_gpu::kernels::matmul::Activation;
use ssr_gpu::kernels::pool::max_pool2d;
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::Graph;
use ssr_gpu::model::backbone::BackboneWeights;
use ssr_gpu::model::keys::{model_keys, KeyGroup};
use ssr_gpu::tensor::DType;
use ssr_gpu::weights::{encode_f32, write_safetensors, Dtype, Weights};
use ssr_gpu::{DeviceOptions, GpuContext};

/// (name, input layout, N, H, W, C_in, C_out, k, stride, pad, residual)
type Shape = (&'static str, Layout, usize, usize, usize, usize, usize, usize, usize, usize, bool);

const SHAPES: &[Shape] = &[
    ("stem_7x7s2_3to64_384x640", Layout::Nchw, 6, 384, 640, 3, 64, 7, 2, 3, false),
    ("layer1_3x3s1_64to64_96x160", Layout::Nhwc, 6, 96, 160, 64, 64, 3, 1, 1, false),
    ("layer2_3x3s2_128to128_96x160", Layout::Nhwc, 6, 96, 160, 128, 128, 3, 2, 1, false),
    ("layer3_3x3s1_256to256_24x40", Layout::Nhwc, 6, 24, 40, 256, 256, 3, 1, 1, false),
    ("layer4_3x3s1_512to512_12x20", Layout::Nhwc, 6, 12, 20, 512, 512, 3, 1, 1, false),
    ("layer1_1x1s1_64to256_96x160_res", Layout::Nhwc, 6, 96, 160, 64, 256, 1, 1, 0, true),
    ("layer3_1x1s1_1024to256_24x40", Layout::Nhwc, 6, 24, 40, 1024, 256, 1, 1, 0, false),
    ("layer2_1x1s2_256to512_96x160_down", Layout::Nhwc, 6, 96, 160, 256, 512, 1, 2, 0, false),
    ("fpn_3x3s1_256to256_12x20_nchw", Layout::Nhwc, 6, 12, 20, 256, 256, 3, 1, 1, false),
];

fn fill(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(12345);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 0.1
        })
        .collect()
}

fn bench_shapes(c: &mut Criterion, ctx: &GpuContext, registry: &KernelRegistry) {
    let filter = std::env::var("SSR_BENCH_SHAPES").ok();
    let mut group = c.benchmark_group("conv");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(3));
    for &(name, layout, n, h, w, cin, cout, k, stride, pad, res) in SHAPES {
        if let Some(f) = &filter {
            if !name.contains(f.as_str()) {
                continue;
            }
        }
        let mut g = Graph::new(ctx);
        let x = g.input("x", &FeatureMap::graph_shape(layout, n, h, w, cin), DType::F32);
        let fm = FeatureMap::wrap(&g, x, layout, n, h, w, cin).unwrap();
        let wt = g.input("w", &[cout, k * k * cin], DType::F32);
        let b = g.input("b", &[cout], DType::F32);
        let ho = (h + 2 * pad - k) / stride + 1;
        let wo = (w + 2 * pad - k) / stride + 1;
        let r = res.then(|| g.input("r", &[n * ho * wo, cout], DType::F32));
        let out = if name.contains("nchw") { Layout::Nchw } else { Layout::Nhwc };
        let act = if name.starts_with("fpn") { Activation::None } else { Activation::Relu };
        conv2d(&mut g, "y", fm, wt, Some(b), r, Conv2dOptions::square(k, stride, pad).act(act).output(out)).unwrap();
        let flops: u64 = g
            .ops()
            .iter()
            .map(|o| match &o.kind {
                ssr_gpu::graph::OpKind::Dispatch(d) => d.flops,
                _ => 0,
            })
            .sum();
        let plan = g.compile(ctx, registry).unwrap();
        let xv = fill(n * h * w * cin, 1);
        let wv = fill(cout * k * k * cin, 2);
        let bv = fill(cout, 3);
        let rv = fill(n * ho * wo * cout, 4);
        let mut inputs: Vec<(&str, &[f32])> = vec![("x", &xv), ("w", &wv), ("b", &bv)];
        if res {
            inputs.push(("r", &rv));
        }
        plan.run(ctx, &inputs).unwrap();
        group.throughput(Throughput::Elements(flops));
        group.bench_function(name, |bch| bch.iter(|| plan.run(ctx, &inputs).unwrap()));
    }
    if filter.as_deref().is_none_or(|f| "max_pool".contains(f)) {
        let (n, h, w, ch) = (6, 192, 320, 64);
        let mut g = Graph::new(ctx);
        let x = g.input("x", &[n * h * w, ch], DType::F32);
        let fm = FeatureMap::wrap(&g, x, Layout::Nhwc, n, h, w, ch).unwrap();
        max_pool2d(&mut g, "y", fm, 3, 2, 1).unwrap();
        let plan = g.compile(ctx, registry).unwrap();
        let xv = fill(n * h * w * ch, 5);
        let inputs: Vec<(&str, &[f32])> = vec![("x", &xv)];
        plan.run(ctx, &inputs).unwrap();
        // Elements = input bytes here (memory-bound op): elem/s reads as B/s.
        group.throughput(Throughput::Elements((n * h * w * ch * 4) as u64));
        group.bench_function("max_pool_3x3s2_64ch_192x320_bytes", |bch| bch.iter(|| plan.run(ctx, &inputs).unwrap()));
    }
    group.finish();
}

/// A weights file with only the backbone and neck keys (values irrelevant for timing).
fn backbone_weights_file(dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("backbone.safetensors");
    let keys: Vec<_> =
        model_keys().into_iter().filter(|k| matches!(k.group, KeyGroup::Backbone | KeyGroup::Neck)).collect();
    let data: Vec<Vec<u8>> = keys
        .iter()
        .enumerate()
        .map(|(i, k)| {
            let mut v = fill(k.numel(), i as u32);
            if k.name.ends_with("running_var") || k.name.ends_with("bn1.weight") || k.name.ends_with("bn2.weight") {
                v.iter_mut().for_each(|x| *x = 1.0 + *x);
            }
            encode_f32(&v)
        })
        .collect();
    let views: Vec<(&str, &[usize], Dtype, &[u8])> =
        keys.iter().zip(&data).map(|(k, d)| (k.name.as_str(), k.shape.as_slice(), Dtype::F32, d.as_slice())).collect();
    write_safetensors(&path, &views, None).unwrap();
    path
}

fn bench_full(ctx: &GpuContext, registry: &KernelRegistry) {
    let runs: usize = std::env::var("SSR_BENCH_FULL_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
    if runs == 0 {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let weights = Weights::open_unchecked(&backbone_weights_file(dir.path())).unwrap();
    let bw = BackboneWeights::load(ctx, &weights, &ssr_gpu::model::StageOptions::default()).unwrap();
    let mut g = Graph::new(ctx);
    let shape = [6, 3, 384, 640];
    let x = g.input("img", &shape, DType::F32);
    bw.build(&mut g, x).unwrap();
    let mut per_stage: BTreeMap<String, (usize, u64)> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for op in g.ops() {
        if let ssr_gpu::graph::OpKind::Dispatch(d) = &op.kind {
            if !per_stage.contains_key(&op.stage) {
                order.push(op.stage.clone());
            }
            let e = per_stage.entry(op.stage.clone()).or_default();
            e.0 += 1;
            e.1 += d.flops;
        }
    }
    let total: u64 = per_stage.values().map(|v| v.1).sum();
    let mut plan = g.compile(ctx, registry).unwrap();
    let profiling = plan.enable_profiling(ctx);
    let img = fill(shape.iter().product(), 9);
    let inputs: Vec<(&str, &[f32])> = vec![("img", &img)];
    let t = Instant::now();
    let warm = plan.run(ctx, &inputs).unwrap();
    eprintln!("backbone+fpn [6,3,384,640]: warm-up run {:.2} s", t.elapsed().as_secs_f64());
    let mut times = Vec::new();
    let mut stage_ns: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for (s, ns) in &warm.stage_ns {
        stage_ns.entry(s.clone()).or_default();
        let _ = ns;
    }
    for i in 0..runs {
        let t = Instant::now();
        let out = plan.run(ctx, &inputs).unwrap();
        let dt = t.elapsed().as_secs_f64();
        eprintln!("  run {i}: {dt:.2} s = {:.2} GFLOP/s", total as f64 / dt / 1e9);
        times.push(dt);
        let mut sums: BTreeMap<String, u64> = BTreeMap::new();
        for (s, ns) in &out.stage_ns {
            *sums.entry(s.clone()).or_default() += ns;
        }
        for (s, ns) in sums {
            stage_ns.entry(s).or_default().push(ns);
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let best = times[0];
    let median = times[times.len() / 2];
    eprintln!("stage                 dispatches        GFLOP   best ms  GFLOP/s (best GPU time)");
    for s in &order {
        let (d, f) = per_stage[s];
        let best_ns = stage_ns.get(s).and_then(|v| v.iter().min().copied());
        match best_ns {
            Some(ns) if profiling && ns > 0 => eprintln!(
                "{s:<22}{d:>10}{:>13.3}{:>10.1}{:>9.2}",
                f as f64 / 1e9,
                ns as f64 / 1e6,
                f as f64 / ns as f64
            ),
            _ => eprintln!("{s:<22}{d:>10}{:>13.3}", f as f64 / 1e9),
        }
    }
    eprintln!(
        "backbone+fpn total {:.3} GFLOP: best {best:.2} s = {:.2} GFLOP/s, median {median:.2} s = {:.2} GFLOP/s ({runs} runs)",
        total as f64 / 1e9,
        total as f64 / best / 1e9,
        total as f64 / median / 1e9
    );
}

fn bench(c: &mut Criterion) {
    let ctx = GpuContext::new(&DeviceOptions::default()).expect("adapter");
    eprintln!("adapter: {}", ctx.describe());
    let registry = KernelRegistry::new(&ctx);
    if std::env::var("SSR_BENCH_SHAPES").as_deref() != Ok("none") {
        bench_shapes(c, &ctx, &registry);
    }
    bench_full(&ctx, &registry);
}

criterion_group!(benches, bench);
criterion_main!(benches);
