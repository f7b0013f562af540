//! The matmul kernel against its CPU reference: awkward sizes (not tile multiples, including 1),
//! both B layouts, every epilogue, batches, and every tile configuration; f16 storage of each
//! operand (A, B, residual, C) against the reference on the f16-rounded inputs.
//!
//! Cost: lavapipe JIT-compiles each pipeline variant at its first dispatch, about a minute for
//! one with the CPU class's 32×32 register blocks and a few seconds with 8×8 blocks
//! (docs/perf.md, session 12). So the sweeps run with the GPU class's default tiles for their
//! matmul class ([`check_typed`] with `tiles: None`), and `cpu_class_default_tiles` runs the CPU
//! class's defaults in the variants of the model's main layers, on sizes off the tile grid.

mod common;
use common::*;

use ssr_gpu::device::AdapterClass;
use ssr_gpu::kernels::matmul::{self, matmul_reference, Activation, BLayout, MatmulOptions, Tiles};
use ssr_gpu::kernels::tiles::{small_m_tiles, MatmulClass, TileTable, CPU_WIDE_TILES};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

#[allow(clippy::too_many_arguments)]
fn check(
    seed: u64,
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    layout: BLayout,
    act: Activation,
    bias: bool,
    residual: bool,
    b_batched: bool,
    tiles: Option<Tiles>,
) {
    check_typed(seed, batch, m, n, k, layout, act, bias, residual, b_batched, tiles, ALL_F32);
}

/// Element types of A, B, the residual and C.
#[derive(Clone, Copy, Debug)]
struct Types {
    a: DType,
    b: DType,
    r: DType,
    c: DType,
}

const ALL_F32: Types = Types { a: DType::F32, b: DType::F32, r: DType::F32, c: DType::F32 };
const ALL_F16: Types = Types { a: DType::F16, b: DType::F16, r: DType::F16, c: DType::F16 };
/// What the encoder runs: f16 weights, f32 activations.
const F16_WEIGHTS: Types = Types { a: DType::F32, b: DType::F16, r: DType::F32, c: DType::F32 };

/// Both relative measures of `common::Errors` must stay below this with an f32 C: f32 sums of
/// exactly the values the reference sums (f16 operands are rounded in the reference too), so what
/// is left is f32 rounding: measured on lavapipe ≤ 3.7e-6 (K = 10000), 2.6e-6 with f16 weights.
const F32_OUTPUT_BOUND: f64 = 1e-5;
/// With an f16 C: its rounding, half an f16 ulp (2^-11 ≈ 4.9e-4) of each value at most; measured
/// ≤ 4.0e-4.
const F16_OUTPUT_BOUND: f64 = 1e-3;

/// Run one case against the reference on the stored (f16-rounded) inputs: [`F32_OUTPUT_BOUND`] or
/// [`F16_OUTPUT_BOUND`] by the type of C. Returns the measured errors. `tiles: None` runs the GPU
/// class's default tiles of the case's matmul class (see the file's cost note).
#[allow(clippy::too_many_arguments)]
fn check_typed(
    seed: u64,
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    layout: BLayout,
    act: Activation,
    bias: bool,
    residual: bool,
    b_batched: bool,
    tiles: Option<Tiles>,
    ty: Types,
) -> Errors {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let a = rng.vec(batch * m * k, -1.0, 1.0);
    let nb = if b_batched { batch } else { 1 };
    let b = rng.vec(nb * n * k, -1.0, 1.0);
    let bias_v = rng.vec(n, -0.5, 0.5);
    let res_v = rng.vec(batch * m * n, -1.0, 1.0);

    let mut g = Graph::new(&gpu.ctx);
    let a_shape: Vec<usize> = if batch > 1 { vec![batch, m, k] } else { vec![m, k] };
    let mut b_shape: Vec<usize> = match layout {
        BLayout::KN => vec![k, n],
        BLayout::NK => vec![n, k],
    };
    if b_batched {
        b_shape.insert(0, batch);
    }
    let ta = g.input("a", &a_shape, ty.a);
    let tb = g.input("b", &b_shape, ty.b);
    let tbias = bias.then(|| g.input("bias", &[n], DType::F32));
    let c_shape: Vec<usize> = if batch > 1 { vec![batch, m, n] } else { vec![m, n] };
    let tres = residual.then(|| g.input("res", &c_shape, ty.r));
    let tiles = tiles.or(Some(MatmulClass::of(n, k).default_tiles(AdapterClass::Gpu)));
    let opts = MatmulOptions { b_layout: layout, act, tiles, out_dtype: ty.c };
    let c = matmul::matmul(&mut g, "c", ta, tb, tbias, tres, opts).unwrap();
    g.mark_output(c).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("a", &a), ("b", &b)];
    if bias {
        inputs.push(("bias", &bias_v));
    }
    if residual {
        inputs.push(("res", &res_v));
    }
    let (_, out) = run(g, &inputs);
    let (a, b, res_v) = (as_stored(&a, ty.a), as_stored(&b, ty.b), as_stored(&res_v, ty.r));
    let want = matmul_reference(
        &a,
        &b,
        bias.then_some(&bias_v[..]),
        residual.then_some(&res_v[..]),
        batch,
        m,
        n,
        k,
        layout,
        act,
    );
    let what =
        format!("matmul b{batch} {m}x{n}x{k} {layout:?} {act:?} bias={bias} res={residual} tiles={tiles:?} {ty:?}");
    let bound = if ty.c == DType::F16 { F16_OUTPUT_BOUND } else { F32_OUTPUT_BOUND };
    let e = assert_close(&what, &out.tensors["c"], &want, bound);
    eprintln!("{what}: {e}");
    e
}

/// The CPU general tile before session 7 (16×16 blocks), still a tuner candidate.
const CPU_TILES: Tiles = Tiles { bm: 128, bn: 128, bk: 8, tm: 16, tn: 16 };
const GPU_TILES: Tiles = Tiles { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 };
const SMALL_TILES: Tiles = Tiles { bm: 32, bn: 32, bk: 8, tm: 4, tn: 4 };
/// `tuning::small_m_tiles` on CPU adapters: one row of 8 invocations (WG_Y = 1), scalar loads and
/// stores there.
const SMALL_M_TILES: Tiles = Tiles { bm: 16, bn: 32, bk: 8, tm: 16, tn: 4 };
/// `MatmulClass::default_tiles` of the narrow classes: N ≤ 64 (CPU, GPU) and the 192-column class
/// (CPU: 12 columns per invocation, three vec4 accumulators per row).
const CPU_NARROW_TILES: Tiles = Tiles { bm: 256, bn: 64, bk: 8, tm: 32, tn: 8 };
const GPU_NARROW_TILES: Tiles = Tiles { bm: 128, bn: 64, bk: 8, tm: 8, tn: 8 };
const CPU_192_TILES: Tiles = Tiles { bm: 128, bn: 192, bk: 8, tm: 16, tn: 12 };

#[test]
fn awkward_sizes_both_layouts() {
    let mut seed = 1;
    for &(m, n, k) in &[(1, 1, 1), (1, 7, 3), (5, 1, 9), (17, 33, 13), (130, 129, 31), (200, 70, 257)] {
        for layout in [BLayout::KN, BLayout::NK] {
            check(seed, 1, m, n, k, layout, Activation::None, false, false, false, None);
            seed += 1;
        }
    }
}

#[test]
fn epilogues() {
    let mut seed = 100;
    for act in [Activation::None, Activation::Relu, Activation::Gelu, Activation::Sigmoid] {
        for (bias, res) in [(true, false), (false, true), (true, true)] {
            check(seed, 1, 37, 45, 29, BLayout::NK, act, bias, res, false, None);
            seed += 1;
        }
    }
}

#[test]
fn batched_and_shared_b() {
    check(200, 3, 19, 23, 11, BLayout::KN, Activation::None, false, false, true, None);
    check(201, 3, 19, 23, 11, BLayout::NK, Activation::Relu, true, true, true, None);
    check(202, 2, 40, 9, 16, BLayout::NK, Activation::None, true, false, false, None);
}

#[test]
fn every_tile_configuration() {
    // (The CPU class's defaults, 32×32, 32×8, 16×12 and the small-M tile, run in
    // cpu_class_default_tiles.)
    let all = [CPU_TILES, GPU_TILES, SMALL_TILES, GPU_NARROW_TILES];
    for (i, t) in all.into_iter().enumerate() {
        check(300 + i as u64, 1, 150, 260, 67, BLayout::NK, Activation::Gelu, true, true, false, Some(t));
        check(310 + i as u64, 2, 3, 5, 300, BLayout::KN, Activation::None, false, false, true, Some(t));
    }
    // The narrow classes' tiles at the model's widths, rows off the tile grid: N = 192 (offsets +
    // logits) and 64.
    for (i, t) in [CPU_NARROW_TILES, GPU_NARROW_TILES, CPU_192_TILES].into_iter().enumerate() {
        // (N = 192 and 64 are multiples of 4, as in the model, so these are the model's variants.)
        check(320 + i as u64, 1, 301, 192, 45, BLayout::NK, Activation::None, true, false, false, Some(t));
        check(330 + i as u64, 1, 263, 64, 70, BLayout::NK, Activation::Gelu, true, true, false, Some(t));
    }
}

/// The CPU class's default tiles (what an engine on lavapipe runs), in the variants of the model's
/// main layers: B as [N, K] (the linears' weights), K and N multiples of 4 (vec4
/// loads and stores, as at the model's widths), M and N off the tile grid. The wide classes (32×32
/// blocks) without and with a residual, also with f16 weights (the f16 engine's encoder linears)
/// and with GELU (a GELU pass after the GEMM on CPU adapters); the narrow class (32×8), the 192-column
/// class (16×12) and the small-M tile (M ≤ 32: the planning head's token matmuls, scalar loads
/// and stores: `small_m_gemms_share_one_pipeline_per_b_layout`).
#[test]
fn cpu_class_default_tiles() {
    let cpu = TileTable::defaults(AdapterClass::Cpu);
    let tiles = |m: usize, n: usize, k: usize| small_m_tiles(AdapterClass::Cpu, m).unwrap_or(cpu.matmul(n, k));
    assert_eq!(tiles(150, 260, 68), CPU_WIDE_TILES);
    assert_eq!(tiles(301, 60, 68), CPU_NARROW_TILES);
    assert_eq!(tiles(263, 192, 68), CPU_192_TILES);
    assert_eq!(tiles(18, 2, 256), SMALL_M_TILES);
    assert_eq!(tiles(16, 260, 300), SMALL_M_TILES);
    let nk = BLayout::NK;
    let mut seed = 700;
    for ty in [ALL_F32, F16_WEIGHTS] {
        for res in [false, true] {
            check_typed(seed, 1, 150, 260, 68, nk, Activation::None, true, res, false, Some(tiles(150, 260, 68)), ty);
            seed += 1;
        }
    }
    let cases = [
        (150, 260, 68, Activation::Gelu, false),
        (301, 60, 68, Activation::None, true),
        (263, 192, 68, Activation::None, false),
        (16, 260, 300, Activation::None, false),
    ];
    for (m, n, k, act, res) in cases {
        check(seed, 1, m, n, k, nk, act, true, res, false, Some(tiles(m, n, k)));
        seed += 1;
    }
}

/// On CPU adapters the register-tiled variants store their block in a loop over its rows
/// (`matmul::stores_in_row_loop`: it halves lavapipe's JIT time of a 32×32 block, docs/perf.md
/// session 13) and read the residual behind a run-time switch, so GEMMs with and without a
/// residual are one pipeline (session 18); a GELU GEMM there is the plain GEMM and a GELU pass
/// (session 19). On GPUs the stores are straight-line code, a variant has the residual code only
/// when it reads one, and GELU is the epilogue's constant ACT. Both forms must store the same bits:
/// the same GEMM (bias, M and N off the tile grid) with and without a residual, with a ReLU and
/// with GELU, built for each class with the same tiles, and the generated code of each form.
#[test]
fn residual_row_loop_stores_match_straight_line_stores_bit_for_bit() {
    assert!(matmul::stores_in_row_loop(AdapterClass::Cpu, true));
    assert!(!matmul::stores_in_row_loop(AdapterClass::Cpu, false));
    assert!(!matmul::stores_in_row_loop(AdapterClass::Gpu, true));
    let (_, _, looped) = matmul::register_tile_code(&CPU_WIDE_TILES, false, "c_base, ", true);
    let (_, _, straight) = matmul::register_tile_code(&CPU_WIDE_TILES, false, "c_base, ", false);
    assert_eq!(looped.matches("store4(").count(), 8, "{looped}");
    assert!(looped.contains("for (var i = 0u; i < rows; i++)"), "{looped}");
    assert_eq!(straight.matches("store4(").count(), 256);
    assert!(!straight.contains("for ("));

    let gpu = gpu();
    let (m, n, k) = (150, 260, 68);
    let mut rng = Rng::new(808);
    let (a, b) = (rng.vec(m * k, -1.0, 1.0), rng.vec(n * k, -1.0, 1.0));
    let (bias, res) = (rng.vec(n, -0.5, 0.5), rng.vec(m * n, -1.0, 1.0));
    // The GPU class's 8×8 blocks: seconds to JIT in either form (a 32×32 block: a minute).
    let tiles = MatmulClass::of(n, k).default_tiles(AdapterClass::Gpu);
    let run_as = |class: AdapterClass, with_res: bool, act: Activation| {
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().class = class;
        let ta = g.input("a", &[m, k], DType::F32);
        let tb = g.input("b", &[n, k], DType::F32);
        let tbias = g.input("bias", &[n], DType::F32);
        let tres = g.input("res", &[m, n], DType::F32);
        let opts = MatmulOptions { act, tiles: Some(tiles), ..Default::default() };
        let c = matmul::matmul(&mut g, "c", ta, tb, Some(tbias), with_res.then_some(tres), opts).unwrap();
        g.mark_output(c).unwrap();
        let keys: Vec<_> = g.kernel_keys().cloned().collect();
        let (_, out) = run(g, &[("a", &a), ("b", &b), ("bias", &bias), ("res", &res)]);
        (keys, out.tensors["c"].clone())
    };
    let mut keys = Vec::new();
    for (with_res, act) in [(true, Activation::Relu), (false, Activation::Relu), (false, Activation::Gelu)] {
        let ((cpu_keys, looped), (gpu_keys, straight)) =
            (run_as(AdapterClass::Cpu, with_res, act), run_as(AdapterClass::Gpu, with_res, act));
        // The GEMM first; on CPU adapters a GELU GEMM without a residual has its GELU pass after it.
        let (cpu_key, gpu_key) = (cpu_keys[0].clone(), gpu_keys[0].clone());
        let gelu_pass = act == Activation::Gelu && !with_res;
        assert_eq!(cpu_keys.len(), 1 + usize::from(gelu_pass), "{cpu_keys:?}");
        assert_eq!(gpu_keys.len(), 1, "{gpu_keys:?}");
        if gelu_pass {
            assert!(cpu_keys[1].label().starts_with("elementwise/main[ACT=2,"), "{}", cpu_keys[1].label());
        }
        assert!(cpu_key.label().contains("HAS_RESIDUAL=1"), "{}", cpu_key.label());
        assert_eq!(gpu_key.label().contains("HAS_RESIDUAL=1"), with_res, "{}", gpu_key.label());
        keys.push((cpu_key, gpu_key));
        let want = matmul_reference(&a, &b, Some(&bias), with_res.then_some(&res[..]), 1, m, n, k, BLayout::NK, act);
        let what = format!("row-loop stores, residual {with_res}, {act:?}");
        assert_close(&what, &looped, &want, F32_OUTPUT_BOUND);
        let differ = looped.iter().zip(&straight).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        assert_eq!(differ, 0, "{what}: {differ} of {} outputs differ between the two store forms", m * n);
    }
    // One CPU GEMM pipeline for all three, three on the GPU class.
    let [(cpu_res, gpu_res), (cpu_none, gpu_none), (cpu_gelu, gpu_gelu)] = &keys[..] else { unreachable!() };
    assert_eq!(cpu_res, cpu_none);
    assert_eq!(cpu_res, cpu_gelu);
    assert!(cpu_gelu.label().starts_with("matmul/main[ACT=0,"), "{}", cpu_gelu.label());
    assert_ne!(gpu_res, gpu_none);
    assert_ne!(gpu_none, gpu_gelu);
    assert!(gpu_gelu.label().starts_with("matmul/main[ACT=2,"), "{}", gpu_gelu.label());
}

/// On CPU adapters the GEMMs of at most `SMALL_M` rows (the planning head's, the CAN-bus MLP's)
/// run the small-M tiles with scalar loads and stores whatever K % 4 and N % 4, so those of one B
/// layout are one pipeline (docs/perf.md, session 19): each against the reference, at the model's
/// shapes (the CAN-bus MLP's K = 18, the token projections, the way-point output's N = 2) and
/// awkward ones.
#[test]
fn small_m_gemms_share_one_pipeline_per_b_layout() {
    let gpu = gpu();
    let mut keys = Vec::new();
    let cases = [
        (1, 256, 18, BLayout::NK, Activation::Relu, false),
        (16, 256, 256, BLayout::NK, Activation::None, true),
        (18, 2, 256, BLayout::NK, Activation::None, false),
        (32, 13, 5, BLayout::NK, Activation::Gelu, false),
        (16, 256, 300, BLayout::KN, Activation::None, false),
        (7, 9, 33, BLayout::KN, Activation::Sigmoid, true),
    ];
    for (seed, (m, n, k, layout, act, res)) in cases.into_iter().enumerate() {
        let mut rng = Rng::new(900 + seed as u64);
        let a = rng.vec(m * k, -1.0, 1.0);
        let b = rng.vec(n * k, -1.0, 1.0);
        let (bias, resv) = (rng.vec(n, -0.5, 0.5), rng.vec(m * n, -1.0, 1.0));
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().class = AdapterClass::Cpu;
        let ta = g.input("a", &[m, k], DType::F32);
        let b_shape = if layout == BLayout::NK { [n, k] } else { [k, n] };
        let tb = g.input("b", &b_shape, DType::F32);
        let tbias = g.input("bias", &[n], DType::F32);
        let tres = res.then(|| g.input("res", &[m, n], DType::F32));
        let opts = MatmulOptions { b_layout: layout, act, ..Default::default() };
        let c = matmul::matmul(&mut g, "c", ta, tb, Some(tbias), tres, opts).unwrap();
        g.mark_output(c).unwrap();
        let key = g.kernel_keys().next().unwrap().clone();
        let what = format!("small-M {m}x{n}x{k} {layout:?} {act:?} residual {res}: {}", key.label());
        assert!(key.label().contains("BM=16,BN=32,TM=16,TN=4"), "{what}");
        assert!(key.label().contains("VEC4_A=0,VEC4_B=0,VEC4_OUT=0"), "{what}");
        let mut inputs: Vec<(&str, &[f32])> = vec![("a", &a), ("b", &b), ("bias", &bias)];
        if res {
            inputs.push(("res", &resv));
        }
        let (_, out) = run(g, &inputs);
        let want = matmul_reference(&a, &b, Some(&bias), res.then_some(&resv[..]), 1, m, n, k, layout, act);
        assert_close(&what, &out.tensors["c"], &want, F32_OUTPUT_BOUND);
        keys.push((layout, act, key));
    }
    // ReLU is a switch and GELU a pass of its own; sigmoid is still a variant constant.
    let same_variant = |l: BLayout| {
        let mut ks = keys.iter().filter(|(kl, act, _)| *kl == l && *act != Activation::Sigmoid).map(|(_, _, k)| k);
        let first = ks.next().unwrap();
        ks.all(|k| k == first)
    };
    assert!(same_variant(BLayout::NK) && same_variant(BLayout::KN));
    assert_ne!(keys[0].2, keys[4].2);
}

#[test]
fn rejects_mismatched_shapes() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let a = g.input("a", &[4, 5], DType::F32);
    let b = g.input("b", &[6, 7], DType::F32);
    let e = matmul::matmul(&mut g, "c", a, b, None, None, MatmulOptions::default()).unwrap_err();
    assert!(e.to_string().contains("incompatible shapes"), "{e}");
}

/// Long reductions: the TokenLearner's pooling T = A·X has K = 10000, layer4's 3×3 conv as a GEMM
/// K = 4608. (A 16×16-per-invocation conv kernel was seen to stop writing rows past K ≈ 3600 on
/// lavapipe; the matmul must not.)
#[test]
fn long_k() {
    // The CPU class's tiles: the small-M one and the 192-column class's (N = 70 is off every grid).
    check(400, 1, 16, 512, 10000, BLayout::KN, Activation::None, false, false, false, Some(SMALL_M_TILES));
    check(401, 1, 130, 70, 4608, BLayout::NK, Activation::Relu, true, true, false, Some(CPU_192_TILES));
    // The GPU class's.
    check(404, 1, 130, 70, 4608, BLayout::NK, Activation::Relu, true, true, false, None);
    // lavapipe ends a shader invocation's loops after 65 535 iterations in all. While the tile
    // loads were loops inside the K loop, these lost most of their output at K = 10 000: the
    // one-row tile (8 invocations, 128 B loads per K step) and the 32×32 block (32 + 32).
    check(402, 1, 16, 300, 10000, BLayout::KN, Activation::None, false, false, false, Some(SMALL_M_TILES));
    check(403, 1, 20, 260, 10000, BLayout::NK, Activation::None, true, false, false, Some(CPU_WIDE_TILES));
}

/// f16 storage: every operand f16, f16 weights only (the encoder's linears), each other operand
/// alone; awkward sizes, epilogues, both layouts, a batch, long K, every tile configuration. The
/// reference sums the f16-rounded inputs exactly, so what is left is f32 rounding, and with an
/// f16 C the rounding of C.
#[test]
fn f16_storage() {
    let mut seed = 500;
    let a16 = Types { a: DType::F16, ..ALL_F32 };
    let r16 = Types { r: DType::F16, ..ALL_F32 };
    let c16 = Types { c: DType::F16, ..ALL_F32 };
    for ty in [ALL_F16, F16_WEIGHTS, a16, r16, c16] {
        for &(m, n, k, layout) in &[
            (1, 7, 3, BLayout::KN),
            (17, 33, 13, BLayout::NK),
            (130, 129, 31, BLayout::NK),
            (200, 70, 257, BLayout::KN),
        ] {
            check_typed(seed, 1, m, n, k, layout, Activation::Gelu, true, true, false, None, ty);
            seed += 1;
        }
    }
    for act in [Activation::None, Activation::Relu, Activation::Sigmoid] {
        check_typed(seed, 1, 37, 45, 29, BLayout::NK, act, true, false, false, None, ALL_F16);
        seed += 1;
    }
    check_typed(seed, 3, 19, 23, 11, BLayout::NK, Activation::Relu, true, true, true, None, ALL_F16);
    check_typed(seed + 1, 1, 130, 70, 4608, BLayout::NK, Activation::Relu, true, true, false, None, F16_WEIGHTS);
    for (i, t) in [CPU_TILES, GPU_TILES, SMALL_TILES].into_iter().enumerate() {
        check_typed(
            seed + 2 + i as u64,
            1,
            150,
            260,
            67,
            BLayout::NK,
            Activation::Gelu,
            true,
            true,
            false,
            Some(t),
            ALL_F16,
        );
    }
}
