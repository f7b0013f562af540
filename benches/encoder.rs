//! The BEV encoder per frame (bev-encoder.md §4–§10) at full size: weights regenerated from
//! tests/golden/seed7/recipe.json, frame 1's geometry, random FPN features. Criterion reports
//! "elements/s"; each element is one FLOP of `bev_encoder::encoder_flops` (matmuls 2·M·N·K,
//! sampling 10 FLOP per point and channel, SCA counted over the frame's Σ_c hit pairs), so read
//! the throughput as FLOP/s. One `Plan::run` per iteration: write the per-frame inputs
//! (~2.6 MB), one submit, B_t read back (10 MB).
//!
//! `SSR_BENCH_PER_OP=N` instead times every dispatch of the with-history frame in its own pass
//! (GPU timestamps), N runs after one warm-up, and prints each op's median ms: a quick loop for
//! tuning one kernel without the whole frame (`ssr-gpu bench --per-dispatch` does the frame).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::Graph;
use ssr_gpu::model::bev_encoder::{encoder_flops, EncoderFrameInputs, EncoderWeights};
use ssr_gpu::model::keys::model_keys;
use ssr_gpu::tensor::DType;
use ssr_gpu::weights::{LoadOptions, Weights};
use ssr_gpu::{synthetic, DeviceOptions, GpuContext};

fn bench(c: &mut Criterion) {
    let ctx = GpuContext::new(&DeviceOptions::default()).expect("adapter");
    eprintln!("adapter: {}", ctx.describe());
    let registry = KernelRegistry::new(&ctx);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7");
    let recipe = synthetic::Recipe::load(root.join("recipe.json")).expect("recipe");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    synthetic::write_weights_safetensors(&recipe, &path).expect("weights");
    let weights = Weights::open(&path, &model_keys(), &LoadOptions::default()).expect("load");
    let ew = EncoderWeights::load(&ctx, &weights, &ssr_gpu::model::StageOptions::default()).expect("encoder weights");
    let frame = synthetic::generate_frame(&recipe.frames[1], recipe.seed).expect("frame");
    let mut cb = frame.can_bus;
    cb[0] = 1.5;
    cb[1] = 2.0;
    cb[17] = 2.0;
    let fi = EncoderFrameInputs::new(&frame.lidar2img, &cb);
    let pairs = fi.geometry.hit.iter().filter(|&&h| h > 0.5).count();
    let feats: Vec<f32> = (0..6 * 256 * 240).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let prev: Vec<f32> = (0..10000 * 256).map(|i| ((i * 104729) % 1000) as f32 / 500.0 - 1.0).collect();

    if let Some(runs) = std::env::var("SSR_BENCH_PER_OP").ok().and_then(|v| v.parse::<usize>().ok()) {
        let mut g = Graph::new(&ctx);
        let f = g.input("img_feats", &[6, 256, 12, 20], DType::F32);
        let p = g.input("prev_bev", &[10000, 256], DType::F32);
        let o = ew.build(&mut g, f, p, true).unwrap();
        g.mark_output(o.bev).unwrap();
        g.stage_per_op();
        let mut plan = g.compile(&ctx, &registry).unwrap();
        assert!(plan.enable_profiling(&ctx), "SSR_BENCH_PER_OP needs timestamp queries");
        let mut inputs = fi.as_inputs();
        inputs.push(("img_feats", &feats));
        inputs.push(("prev_bev", &prev));
        plan.run(&ctx, &inputs).unwrap();
        let mut per_op: Vec<(String, Vec<f64>)> = Vec::new();
        for _ in 0..runs.max(1) {
            let out = plan.run(&ctx, &inputs).unwrap();
            for (i, (name, ns)) in out.stage_ns.iter().enumerate() {
                if per_op.len() <= i {
                    per_op.push((name.clone(), Vec::new()));
                }
                per_op[i].1.push(*ns as f64 / 1e6);
            }
        }
        let mut total = 0.0;
        for (name, mut ms) in per_op {
            ms.sort_by(f64::total_cmp);
            let med = ms[ms.len() / 2];
            total += med;
            println!("{med:10.3} ms  {name}");
        }
        println!("{total:10.3} ms  sum of medians");
        return;
    }
    let mut group = c.benchmark_group("encoder");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(20));
    for history in [false, true] {
        let mut g = Graph::new(&ctx);
        let f = g.input("img_feats", &[6, 256, 12, 20], DType::F32);
        let p = g.input("prev_bev", &[10000, 256], DType::F32);
        let o = ew.build(&mut g, f, p, history).unwrap();
        g.mark_output(o.bev).unwrap();
        let bytes: u64 = g
            .ops()
            .iter()
            .map(|op| match &op.kind {
                ssr_gpu::graph::OpKind::Dispatch(d) => d.bytes,
                _ => 0,
            })
            .sum();
        let plan = g.compile(&ctx, &registry).unwrap();
        let mut inputs = fi.as_inputs();
        inputs.push(("img_feats", &feats));
        inputs.push(("prev_bev", &prev));
        plan.run(&ctx, &inputs).unwrap();
        let flops = encoder_flops(history, pairs);
        eprintln!(
            "history={history}: {:.2} GFLOP, {:.0} MB compulsory traffic per frame ({pairs} hit pairs), plan {:?}",
            flops as f64 / 1e9,
            bytes as f64 / 1e6,
            plan.stats()
        );
        group.throughput(Throughput::Elements(flops));
        let name = if history { "frame_with_history" } else { "frame_no_history" };
        group.bench_function(name, |b| b.iter(|| plan.run(&ctx, &inputs).unwrap()));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
