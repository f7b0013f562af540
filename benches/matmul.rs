//! Matmul throughput at the shapes the model uses most. Criterion reports "elements/s"; each
//! element is one FLOP (2·M·N·K per matmul), so read the throughput as FLOP/s.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ssr_gpu::kernels::matmul::{self, Activation, BLayout, MatmulOptions};
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;
use ssr_gpu::{DeviceOptions, GpuContext};

/// (name, M, N, K): 1024³, the encoder's FFN and projections, ResNet-50 1×1 convs as GEMMs
/// (M = 6 cameras × H × W).
const SHAPES: &[(&str, usize, usize, usize)] = &[
    ("square_1024", 1024, 1024, 1024),
    ("ffn_up_10000x512x256", 10000, 512, 256),
    ("ffn_down_10000x256x512", 10000, 256, 512),
    ("proj_10000x256x256", 10000, 256, 256),
    ("layer1_conv3_92160x256x64", 92160, 256, 64),
    ("layer3_conv1_5760x256x1024", 5760, 256, 1024),
    ("layer4_conv3_1440x2048x512", 1440, 2048, 512),
    ("offlog_10000x192x256", 10000, 192, 256),
    ("tl_fc1_10000x64x512", 10000, 64, 512),
];

/// `SSR_BENCH_TILES=BMxBN/TMxTN` (BK 8) times every shape with these tiles instead of the table's.
fn tiles_override() -> Option<matmul::Tiles> {
    let s = std::env::var("SSR_BENCH_TILES").ok()?;
    let nums: Vec<u32> = s.split(['x', '/']).map(|v| v.trim().parse().expect("SSR_BENCH_TILES=BMxBN/TMxTN")).collect();
    assert_eq!(nums.len(), 4, "SSR_BENCH_TILES=BMxBN/TMxTN");
    Some(matmul::Tiles { bm: nums[0], bn: nums[1], bk: 8, tm: nums[2], tn: nums[3] })
}

fn bench(c: &mut Criterion) {
    let ctx = GpuContext::new(&DeviceOptions::default()).expect("adapter");
    eprintln!("adapter: {}", ctx.describe());
    let registry = KernelRegistry::new(&ctx);
    let mut group = c.benchmark_group("matmul");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(3));
    let filter: Option<String> = std::env::var("SSR_BENCH_SHAPES").ok();
    for &(name, m, n, k) in SHAPES {
        if let Some(f) = &filter {
            if !name.contains(f.as_str()) {
                continue;
            }
        }
        let mut g = Graph::new(&ctx);
        let a = g.input("a", &[m, k], DType::F32);
        let w = g.input("w", &[n, k], DType::F32);
        let bias = g.input("bias", &[n], DType::F32);
        let opts = MatmulOptions {
            b_layout: BLayout::NK,
            act: Activation::Relu,
            tiles: tiles_override(),
            ..Default::default()
        };
        // The result stays on the GPU: the benchmark times the kernel, not a readback.
        matmul::matmul(&mut g, "c", a, w, Some(bias), None, opts).unwrap();
        let plan = g.compile(&ctx, &registry).unwrap();
        let av = vec![0.5f32; m * k];
        let wv = vec![0.25f32; n * k];
        let bv = vec![0.1f32; n];
        let inputs: Vec<(&str, &[f32])> = vec![("a", &av), ("w", &wv), ("bias", &bv)];
        plan.run(&ctx, &inputs).unwrap();
        group.throughput(Throughput::Elements(2 * (m * n * k) as u64));
        group.bench_function(name, |bch| bch.iter(|| plan.run(&ctx, &inputs).unwrap()));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
