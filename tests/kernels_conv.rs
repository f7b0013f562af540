//! The conv2d (implicit GEMM), im2col and max-pool kernels against their CPU references: every conv
//! shape class of ResNet-50 (7×7/2 p3 with C_in = 3 read from NCHW, 3×3/1, 3×3/2, 1×1/1, 1×1/2) on
//! awkward sizes (odd H/W, channel counts that are not tile multiples, batch 1 and 3), with and
//! without residual and ReLU, NCHW output, every tile configuration; NaN-poisoned outputs. On CPU
//! adapters strided convs of NHWC maps run as GEMMs (of the subsampled map or of the patch
//! matrix), bit-identical to the conv kernel, which the GPU class runs. The
//! f16 storage variants (input, weight, residual, output each f32 or f16; max-pool in f16) against
//! the references on the f16-rounded inputs: f32 rounding is all that is left for an f32 output,
//! half an f16 ulp more for an f16 one.
//!
//! Cost: lavapipe JIT-compiles each pipeline variant at its first dispatch, and a variant with the
//! CPU class's 32×32 register blocks takes 36–90 s (docs/perf.md, session 12), one with 8×8
//! blocks a few seconds. So the shape, epilogue and storage sweeps run with the GPU class's
//! default tiles for their conv class ([`case`]), and `cpu_class_default_tiles` runs the CPU
//! class's defaults in the variants of the model's layers, on sizes off the tile grid.

mod common;
use common::*;

use ssr_gpu::device::AdapterClass;
use ssr_gpu::kernels::conv2d::{self, conv2d_reference, Conv2dOptions, FeatureMap, Layout, RefConv};
use ssr_gpu::kernels::matmul::{Activation, Tiles};
use ssr_gpu::kernels::pool::{max_pool2d, max_pool_reference, subsample};
use ssr_gpu::kernels::tiles::{ConvClass, CPU_WIDE_KXK_TILES, CPU_WIDE_TILES};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

#[derive(Clone, Copy)]
struct Case {
    n: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    input: Layout,
    output: Layout,
    act: Activation,
    bias: bool,
    residual: bool,
    tiles: Option<Tiles>,
    types: Types,
    /// The graph's adapter class (None: the device's). On CPU adapters a strided k×k conv of an NHWC
    /// map runs as im2col + GEMM, on GPU adapters as the conv kernel (`conv2d::conv2d`).
    class: Option<AdapterClass>,
}

/// Element types of the input, weight, residual and output.
#[derive(Clone, Copy, Debug)]
struct Types {
    x: DType,
    w: DType,
    r: DType,
    y: DType,
}

const ALL_F32: Types = Types { x: DType::F32, w: DType::F32, r: DType::F32, y: DType::F32 };
const ALL_F16: Types = Types { x: DType::F16, w: DType::F16, r: DType::F16, y: DType::F16 };

/// A case with the GPU class's default tiles of its conv class (see the file's cost note; which
/// tiles a conv gets is `conv_classes_pick_their_tiles`), NHWC in and out, bias, f32.
fn case(n: usize, h: usize, w: usize, cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Case {
    Case {
        n,
        h,
        w,
        cin,
        cout,
        k,
        stride,
        pad,
        input: Layout::Nhwc,
        output: Layout::Nhwc,
        act: Activation::None,
        bias: true,
        residual: false,
        tiles: Some(ConvClass::of(cout, k, k).default_tiles(AdapterClass::Gpu)),
        types: ALL_F32,
        class: None,
    }
}

/// Both relative measures of `common::Errors` must stay below this with an f32 output: f32 sums of
/// exactly the values the reference sums (f16 operands are rounded in the reference too), so what
/// is left is f32 rounding: measured on lavapipe ≤ 1.9e-6 (K = 4608).
const F32_OUTPUT_BOUND: f64 = 1e-5;
/// With an f16 output: its rounding, half an f16 ulp (2^-11 ≈ 4.9e-4) of each value at most;
/// measured ≤ 4.7e-4.
const F16_OUTPUT_BOUND: f64 = 1e-3;

/// Run case `c` and compare with the reference on the stored (f16-rounded) inputs:
/// [`F32_OUTPUT_BOUND`] or [`F16_OUTPUT_BOUND`] by the output type. Returns the measured errors.
fn check(seed: u64, c: Case) -> Errors {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let kk = c.k * c.k * c.cin;
    let x = rng.vec(c.n * c.h * c.w * c.cin, -1.0, 1.0);
    let bound = (3.0 / kk as f32).sqrt();
    let w = rng.vec(c.cout * kk, -bound, bound);
    let b = rng.vec(c.cout, -0.5, 0.5);
    let ho = (c.h + 2 * c.pad - c.k) / c.stride + 1;
    let wo = (c.w + 2 * c.pad - c.k) / c.stride + 1;
    let r = rng.vec(c.n * ho * wo * c.cout, -1.0, 1.0);

    let mut g = Graph::new(&gpu.ctx);
    if let Some(class) = c.class {
        g.target_mut().class = class;
    }
    let xs = FeatureMap::graph_shape(c.input, c.n, c.h, c.w, c.cin);
    let ty = c.types;
    let tx = g.input("x", &xs, ty.x);
    let tw = g.input("w", &[c.cout, kk], ty.w);
    let tb = c.bias.then(|| g.input("b", &[c.cout], DType::F32));
    let tr = c.residual.then(|| g.input("r", &FeatureMap::graph_shape(c.output, c.n, ho, wo, c.cout), ty.r));
    let fm = FeatureMap::wrap(&g, tx, c.input, c.n, c.h, c.w, c.cin).unwrap();
    let mut opts = Conv2dOptions::square(c.k, c.stride, c.pad).act(c.act).output(c.output).out_dtype(ty.y);
    opts.tiles = c.tiles;
    let y = conv2d::conv2d(&mut g, "y", fm, tw, tb, tr, opts).unwrap();
    assert_eq!((y.h, y.w, y.c), (ho, wo, c.cout));
    g.mark_output(y.id).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("x", &x), ("w", &w)];
    if c.bias {
        inputs.push(("b", &b));
    }
    if c.residual {
        inputs.push(("r", &r));
    }
    let g_class = g.target().class;
    let (_, out) = run(g, &inputs);
    let geo = RefConv {
        n: c.n,
        h: c.h,
        w: c.w,
        cin: c.cin,
        cout: c.cout,
        kh: c.k,
        kw: c.k,
        stride: c.stride,
        pad: c.pad,
        input: c.input,
        output: c.output,
        act: c.act,
    };
    let (x, w, r) = (as_stored(&x, ty.x), as_stored(&w, ty.w), as_stored(&r, ty.r));
    let want = conv2d_reference(&x, &w, c.bias.then_some(&b[..]), c.residual.then_some(&r[..]), geo);
    let what = format!(
        "conv n{} {}x{} {}->{} k{} s{} p{} {:?}->{:?} {:?} bias={} res={} tiles={:?} {:?} {:?}",
        c.n,
        c.h,
        c.w,
        c.cin,
        c.cout,
        c.k,
        c.stride,
        c.pad,
        c.input,
        c.output,
        c.act,
        c.bias,
        c.residual,
        c.tiles,
        ty,
        g_class
    );
    let bound = if ty.y == DType::F16 { F16_OUTPUT_BOUND } else { F32_OUTPUT_BOUND };
    let e = assert_close(&what, &out.tensors["y"], &want, bound);
    eprintln!("{what}: {e}");
    e
}

#[test]
fn stem_7x7_s2_p3_from_nchw() {
    for (i, &(n, h, w, cout)) in [(1, 37, 29, 64), (3, 21, 18, 10)].iter().enumerate() {
        let mut c = case(n, h, w, 3, cout, 7, 2, 3);
        c.input = Layout::Nchw;
        c.act = Activation::Relu;
        check(10 + i as u64, c);
    }
    // NHWC input too (the conv kernel's other address formula). On CPU adapters both are the patch
    // matrix, K = 147 padded to 148, and a GEMM.
    let mut c = case(1, 15, 13, 3, 20, 7, 2, 3);
    c.act = Activation::Relu;
    check(19, c);
}

/// In the device's class: on lavapipe (CPU class) stride 2 is the patch matrix and a GEMM; the conv
/// kernel's stride 2 runs in the GPU class in `long_k_is_split` and
/// `strided_kxk_conv_as_im2col_and_gemm_matches_the_conv_kernel_bit_for_bit`.
#[test]
fn conv_3x3_stride_1_and_2() {
    let mut seed = 30;
    for &(n, h, w, cin, cout, s) in
        &[(1, 13, 11, 20, 70, 1), (3, 9, 7, 33, 130, 1), (1, 17, 15, 24, 65, 2), (3, 8, 11, 19, 36, 2)]
    {
        for (act, res) in [(Activation::None, false), (Activation::Relu, true)] {
            let mut c = case(n, h, w, cin, cout, 3, s, 1);
            c.act = act;
            c.residual = res;
            check(seed, c);
            seed += 1;
        }
    }
}

#[test]
fn conv_1x1_stride_1_and_2() {
    let mut seed = 50;
    for &(n, h, w, cin, cout, s) in
        &[(1, 11, 9, 37, 150, 1), (3, 7, 5, 64, 45, 1), (1, 13, 11, 70, 129, 2), (3, 9, 6, 24, 40, 2)]
    {
        for (act, res, bias) in
            [(Activation::None, false, false), (Activation::Relu, true, true), (Activation::Relu, false, true)]
        {
            let mut c = case(n, h, w, cin, cout, 1, s, 0);
            c.act = act;
            c.residual = res;
            c.bias = bias;
            check(seed, c);
            seed += 1;
        }
    }
}

#[test]
fn nchw_output_and_residual() {
    // The FPN's output conv writes img_feats in NCHW; the residual follows the output layout.
    let mut c = case(3, 5, 7, 40, 33, 3, 1, 1);
    c.output = Layout::Nchw;
    check(70, c);
    c.residual = true;
    c.act = Activation::Relu;
    check(71, c);
}

/// The tuner's candidate tiles (the CPU class's defaults run in `cpu_class_default_tiles`), each on
/// a 3×3/1 conv with C_in = 13 (scalar im2col and weight loads) and C_in = 12 (vec4 loads), the
/// conv kernel in either class, and a 7×7/2 conv reading NCHW (on CPU adapters the patch matrix
/// and a GEMM on these tiles).
#[test]
fn every_tile_configuration() {
    let tiles = [
        Tiles { bm: 128, bn: 128, bk: 8, tm: 16, tn: 16 },
        Tiles { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 },
        Tiles { bm: 128, bn: 64, bk: 8, tm: 8, tn: 8 },
        Tiles { bm: 32, bn: 32, bk: 8, tm: 4, tn: 4 },
    ];
    for (i, t) in tiles.into_iter().enumerate() {
        let mut c = case(2, 11, 9, 13, 70, 3, 1, 1);
        c.tiles = Some(t);
        c.residual = true;
        c.act = Activation::Relu;
        check(80 + i as u64, c);
        // C_in % 4 == 0: the vec4 im2col and weight loads with these tiles.
        let mut c = case(2, 11, 9, 12, 70, 3, 1, 1);
        c.tiles = Some(t);
        c.residual = true;
        check(85 + i as u64, c);
        let mut c = case(1, 19, 17, 3, 64, 7, 2, 3);
        c.input = Layout::Nchw;
        c.tiles = Some(t);
        check(90 + i as u64, c);
    }
}

/// The CPU class's default tiles (what an engine on lavapipe runs), in the variants of the model's
/// main layers, once each: the element types and vec4 flags of the model's layers (C_in and
/// C_out multiples of 4), with M, C_out and the spatial size off the tile grid. In f32 and as the
/// f16 engine runs them (f16 weights and maps; the stem reads the f32 image).
#[test]
fn cpu_class_default_tiles() {
    let cpu = |mut c: Case, ty: Types| {
        c.tiles = Some(ConvClass::of(c.cout, c.k, c.k).default_tiles(AdapterClass::Cpu));
        c.types = ty;
        c
    };
    let stem16 = Types { x: DType::F32, ..ALL_F16 };
    for (seed, ty, stem_ty) in [(700, ALL_F32, ALL_F32), (710, ALL_F16, stem16)] {
        // Stem 7×7/2 from the NCHW image (narrow k×k: 256×64 tiles, 32×8 blocks; the patch matrix
        // and the GEMM of the narrow 1×1 convs' variant).
        let mut c = case(1, 37, 29, 3, 64, 7, 2, 3);
        c.input = Layout::Nchw;
        c.act = Activation::Relu;
        check(seed, cpu(c, stem_ty));
        // Narrow 3×3/1 and 1×1/1 (layer1), the 1×1 with the shortcut.
        let mut c = case(2, 9, 7, 64, 60, 3, 1, 1);
        c.act = Activation::Relu;
        check(seed + 1, cpu(c, ty));
        let mut c = case(2, 9, 7, 64, 60, 1, 1, 0);
        c.act = Activation::Relu;
        c.residual = true;
        check(seed + 2, cpu(c, ty));
        // Wide 1×1/1 (a GEMM with 32×32 blocks), without and with the shortcut.
        let mut c = case(1, 13, 11, 64, 260, 1, 1, 0);
        c.act = Activation::Relu;
        check(seed + 3, cpu(c, ty));
        c.residual = true;
        check(seed + 4, cpu(c, ty));
        // Wide 1×1/2 (the downsample shortcut) and 3×3/2 (32×16 blocks), each the GEMM of a
        // subsampled map or of the patch matrix.
        check(seed + 5, cpu(case(1, 13, 11, 64, 260, 1, 2, 0), ty));
        let mut c = case(1, 13, 11, 64, 132, 3, 2, 1);
        c.act = Activation::Relu;
        check(seed + 6, cpu(c, ty));
    }
}

/// Which tiles a conv gets without explicit ones: the adapter class's default for its conv class
/// (C_out ≤ 64 or not, 1×1 or k×k).
#[test]
fn conv_classes_pick_their_tiles() {
    use ssr_gpu::kernels::tiles::TileTable;
    assert_eq!(ConvClass::of(64, 1, 1), ConvClass::Narrow1x1);
    assert_eq!(ConvClass::of(64, 7, 7), ConvClass::NarrowKxK);
    assert_eq!(ConvClass::of(65, 1, 1), ConvClass::Wide1x1);
    assert_eq!(ConvClass::of(65, 3, 3), ConvClass::WideKxK);
    assert_eq!(ConvClass::of(2048, 1, 3), ConvClass::WideKxK);
    let cpu = TileTable::defaults(AdapterClass::Cpu);
    assert_eq!(cpu.conv(256, 1, 1), CPU_WIDE_TILES);
    assert_eq!(cpu.conv(512, 3, 3), CPU_WIDE_KXK_TILES);
    assert_eq!(cpu.conv(64, 7, 7), Tiles { bm: 256, bn: 64, bk: 8, tm: 32, tn: 8 });
    assert_eq!(cpu.conv(64, 1, 1), Tiles { bm: 256, bn: 64, bk: 8, tm: 32, tn: 8 });
    let gpu_class = TileTable::defaults(AdapterClass::Gpu);
    for (cout, k) in [(256, 1), (512, 3)] {
        assert_eq!(gpu_class.conv(cout, k, k), Tiles { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 });
    }
    for k in [1, 3, 7] {
        assert_eq!(gpu_class.conv(64, k, k), Tiles { bm: 128, bn: 64, bk: 8, tm: 8, tn: 8 });
    }
    // The graph's target holds its adapter class's defaults (a conv without explicit tiles reads
    // them there: `long_k_is_split` runs one).
    let ctx = &gpu().ctx;
    let g = Graph::new(ctx);
    assert_eq!(g.target().tiles.conv(260, 1, 1), TileTable::defaults(ctx.class).conv(260, 1, 1));
}

#[test]
fn rejects_bad_shapes() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("x", &[2 * 5 * 5, 8], DType::F32);
    let fm = FeatureMap::wrap(&g, x, Layout::Nhwc, 2, 5, 5, 8).unwrap();
    let w = g.input("w", &[16, 8 * 3 * 3 + 1], DType::F32);
    let e = conv2d::conv2d(&mut g, "y", fm, w, None, None, Conv2dOptions::square(3, 1, 1)).unwrap_err();
    assert!(e.to_string().contains("weight shape"), "{e}");
    assert!(FeatureMap::wrap(&g, x, Layout::Nhwc, 2, 5, 4, 8).is_err());
    let w = g.input("w2", &[16, 8 * 9], DType::F32);
    let e = conv2d::conv2d(&mut g, "y", fm, w, None, None, Conv2dOptions::square(9, 1, 1)).unwrap_err();
    assert!(e.to_string().contains("does not fit"), "{e}");
}

fn check_pool(seed: u64, n: usize, h: usize, w: usize, c: usize) {
    check_pool_as(seed, n, h, w, c, DType::F32);
}

/// Max-pool with elements of `dtype`: exact against the reference on the stored (rounded) input.
fn check_pool_as(seed: u64, n: usize, h: usize, w: usize, c: usize, dtype: DType) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    // Negative values too: padding must act as -inf, not 0.
    let x = as_stored(&rng.vec(n * h * w * c, -1.0, 1.0), dtype);
    let mut g = Graph::new(&gpu.ctx);
    let tx = g.input("x", &[n * h * w, c], dtype);
    let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, n, h, w, c).unwrap();
    let y = max_pool2d(&mut g, "y", fm, 3, 2, 1).unwrap();
    assert_eq!((y.h, y.w), ((h - 1) / 2 + 1, (w - 1) / 2 + 1));
    g.mark_output(y.id).unwrap();
    let (_, out) = run(g, &[("x", &x)]);
    let want = max_pool_reference(&x, (n, h, w, c), 3, 2, 1);
    assert_eq!(out.tensors["y"].len(), want.len());
    assert_close(&format!("max_pool n{n} {h}x{w}x{c} {dtype:?}"), &out.tensors["y"], &want, 1e-7);
    assert_eq!(out.tensors["y"], want, "max-pool must be exact");
}

#[test]
fn max_pool_3x3_s2_p1_odd_sizes() {
    check_pool(100, 1, 9, 7, 5);
    check_pool(101, 3, 10, 13, 64);
    check_pool(102, 2, 1, 1, 3);
    check_pool(103, 1, 2, 3, 17);
    check_pool(104, 2, 11, 6, 12);
}

/// K > MAX_K_PER_DISPATCH is split into chunks chained through the residual (lavapipe drops
/// stores of long-K dispatches of the 16x16 kernel, see conv2d.rs): layer4's 3×3/2 conv (K = 4608)
/// in both classes (on CPU adapters im2col and one GEMM over the whole K: 110 output rows, several
/// rows per invocation of the 32×16 blocks), a long 1×1 K, and a forced small split with residual,
/// ReLU and NCHW output.
#[test]
fn long_k_is_split() {
    for class in [AdapterClass::Cpu, AdapterClass::Gpu] {
        let mut c = case(1, 21, 19, 512, 132, 3, 2, 1);
        c.tiles = Some(ConvClass::of(132, 3, 3).default_tiles(class));
        c.class = Some(class);
        check(900, c);
    }
    let mut c = case(2, 5, 6, 4100, 40, 1, 1, 0);
    c.residual = true;
    c.act = Activation::Relu;
    check(901, c);
    let gpu = gpu();
    let mut rng = Rng::new(902);
    let (n, h, w, cin, cout) = (2, 7, 5, 48, 20);
    let x = rng.vec(n * h * w * cin, -1.0, 1.0);
    let wv = rng.vec(cout * 9 * cin, -0.1, 0.1);
    let b = rng.vec(cout, -0.5, 0.5);
    let r = rng.vec(n * h * w * cout, -1.0, 1.0);
    let mut g = Graph::new(&gpu.ctx);
    let tx = g.input("x", &[n * h * w, cin], DType::F32);
    let tw = g.input("w", &[cout, 9 * cin], DType::F32);
    let tb = g.input("b", &[cout], DType::F32);
    let tr = g.input("r", &[n, cout, h, w], DType::F32);
    let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, n, h, w, cin).unwrap();
    let mut opts = Conv2dOptions::square(3, 1, 1).act(Activation::Relu).output(Layout::Nchw);
    opts.max_k_per_dispatch = 100; // 432 = 5 chunks of 88 (multiples of BK)
    let y = conv2d::conv2d(&mut g, "y", fm, tw, Some(tb), Some(tr), opts).unwrap();
    assert_eq!(g.ops().len(), 5);
    g.mark_output(y.id).unwrap();
    let (_, out) = run(g, &[("x", &x), ("w", &wv), ("b", &b), ("r", &r)]);
    let geo = RefConv {
        n,
        h,
        w,
        cin,
        cout,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
        input: Layout::Nhwc,
        output: Layout::Nchw,
        act: Activation::Relu,
    };
    let want = conv2d_reference(&x, &wv, Some(&b), Some(&r), geo);
    assert_close("conv with forced K split", &out.tensors["y"], &want, F32_OUTPUT_BOUND);
}

#[test]
fn f16_storage_every_conv_class() {
    // Stem: f32 NCHW images, f16 weights, f16 output (as the F16 engine runs it).
    let stem = Types { x: DType::F32, ..ALL_F16 };
    for (i, &(n, h, w, cout)) in [(1, 37, 29, 64), (3, 21, 18, 10)].iter().enumerate() {
        let mut c = case(n, h, w, 3, cout, 7, 2, 3);
        c.input = Layout::Nchw;
        c.act = Activation::Relu;
        c.types = stem;
        check(600 + i as u64, c);
    }
    // 3x3 and 1x1, stride 1 and 2, every operand f16, with and without residual.
    let mut seed = 610;
    for &(n, h, w, cin, cout, k, s) in
        &[(1, 13, 11, 20, 70, 3, 1), (3, 8, 11, 19, 36, 3, 2), (1, 11, 9, 37, 150, 1, 1), (1, 13, 11, 70, 129, 1, 2)]
    {
        for res in [false, true] {
            let mut c = case(n, h, w, cin, cout, k, s, k / 2);
            c.act = Activation::Relu;
            c.residual = res;
            c.types = ALL_F16;
            check(seed, c);
            seed += 1;
        }
    }
    // Each operand f16 on its own.
    let singles = [
        Types { x: DType::F16, ..ALL_F32 },
        Types { w: DType::F16, ..ALL_F32 },
        Types { r: DType::F16, ..ALL_F32 },
        Types { y: DType::F16, ..ALL_F32 },
    ];
    for (i, ty) in singles.into_iter().enumerate() {
        let mut c = case(2, 9, 7, 33, 65, 3, 1, 1);
        c.residual = true;
        c.types = ty;
        check(630 + i as u64, c);
    }
    // FPN output conv: f16 map and weights, f32 NCHW img_feats.
    let mut c = case(3, 5, 7, 40, 33, 3, 1, 1);
    c.output = Layout::Nchw;
    c.types = Types { y: DType::F32, ..ALL_F16 };
    check(640, c);
    // Every tile configuration.
    let tiles = [
        Tiles { bm: 128, bn: 128, bk: 8, tm: 16, tn: 16 },
        Tiles { bm: 256, bn: 64, bk: 8, tm: 32, tn: 8 },
        Tiles { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 },
        Tiles { bm: 32, bn: 32, bk: 8, tm: 4, tn: 4 },
    ];
    for (i, t) in tiles.into_iter().enumerate() {
        let mut c = case(2, 11, 9, 13, 70, 3, 2, 1);
        c.tiles = Some(t);
        c.residual = true;
        c.act = Activation::Relu;
        c.types = ALL_F16;
        check(650 + i as u64, c);
    }
    // K split: the f16 residual enters the first chunk, partial sums stay f32, the last chunk
    // writes f16.
    let mut c = case(2, 5, 6, 4100, 40, 1, 1, 0);
    c.residual = true;
    c.act = Activation::Relu;
    c.types = ALL_F16;
    check(660, c);
}

#[test]
fn max_pool_f16_is_exact() {
    check_pool_as(670, 1, 9, 7, 5, DType::F16);
    check_pool_as(671, 3, 10, 13, 64, DType::F16);
    check_pool_as(672, 2, 1, 1, 3, DType::F16);
}

/// The conv's residual epilogue (`act(acc + bias + residual)`) stored in a loop over the block's
/// rows (CPU class, `matmul::stores_in_row_loop`) against the straight-line stores (GPU class),
/// same tiles: bit-identical. A 3×3 stride-2 conv with ReLU, M and C_out off the tile grid.
#[test]
fn residual_row_loop_stores_match_straight_line_stores_bit_for_bit() {
    let gpu = gpu();
    let (h, w, cin, cout) = (13, 11, 20, 70);
    let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let mut rng = Rng::new(909);
    let x = rng.vec(h * w * cin, -1.0, 1.0);
    let wt = rng.vec(cout * 9 * cin, -0.2, 0.2);
    let (b, r) = (rng.vec(cout, -0.5, 0.5), rng.vec(ho * wo * cout, -1.0, 1.0));
    let tiles = ConvClass::of(cout, 3, 3).default_tiles(AdapterClass::Gpu);
    let run_as = |class: AdapterClass| {
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().class = class;
        let tx = g.input("x", &FeatureMap::graph_shape(Layout::Nhwc, 1, h, w, cin), DType::F32);
        let tw = g.input("w", &[cout, 9 * cin], DType::F32);
        let tb = g.input("b", &[cout], DType::F32);
        let tr = g.input("r", &FeatureMap::graph_shape(Layout::Nhwc, 1, ho, wo, cout), DType::F32);
        let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, 1, h, w, cin).unwrap();
        let mut opts = Conv2dOptions::square(3, 2, 1).act(Activation::Relu);
        opts.tiles = Some(tiles);
        let y = conv2d::conv2d(&mut g, "y", fm, tw, Some(tb), Some(tr), opts).unwrap();
        g.mark_output(y.id).unwrap();
        let (_, out) = run(g, &[("x", &x), ("w", &wt), ("b", &b), ("r", &r)]);
        out.tensors["y"].clone()
    };
    let (looped, straight) = (run_as(AdapterClass::Cpu), run_as(AdapterClass::Gpu));
    let geo = RefConv {
        n: 1,
        h,
        w,
        cin,
        cout,
        kh: 3,
        kw: 3,
        stride: 2,
        pad: 1,
        input: Layout::Nhwc,
        output: Layout::Nhwc,
        act: Activation::Relu,
    };
    let want = conv2d_reference(&x, &wt, Some(&b), Some(&r), geo);
    assert_close("row-loop stores", &looped, &want, F32_OUTPUT_BOUND);
    let differ = looped.iter().zip(&straight).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
    assert_eq!(differ, 0, "{differ} of {} outputs differ between the row-loop and straight-line stores", looped.len());
}

/// A 1×1 window of the max-pool kernel is the strided subsample (`pool::subsample`): every kept
/// value copied bit for bit, NaN (payload and sign), ±inf and −0.0 included, which a max with −∞
/// need not keep. Odd sizes, C off the quads (scalar path) and on them (vec4), strides 2 and 3,
/// f32 and f16, NaN-poisoned output; specials also off the grid, where they must not show.
#[test]
fn subsample_copies_every_bit() {
    let gpu = gpu();
    let specials = [f32::from_bits(0x7fc0_1234), f32::from_bits(0xffc0_0001), f32::INFINITY, f32::NEG_INFINITY, -0.0];
    for (seed, n, h, w, c, s, dtype) in [
        (730, 1, 13, 11, 70, 2, DType::F32),
        (731, 3, 9, 6, 24, 2, DType::F32),
        (732, 2, 10, 7, 5, 3, DType::F32),
        (733, 2, 13, 11, 64, 2, DType::F16),
        (734, 1, 7, 9, 6, 3, DType::F16),
    ] {
        let mut rng = Rng::new(seed);
        let mut x = rng.vec(n * h * w * c, -1.0, 1.0);
        let (ho, wo) = ((h - 1) / s + 1, (w - 1) / s + 1);
        for (j, &v) in specials.iter().enumerate() {
            let img = j % n;
            let (oy, ox, ch) = ((j * 3) % ho, (j * 5 + 1) % wo, (j * 7) % c);
            x[((img * h + oy * s) * w + ox * s) * c + ch] = v;
            // Off the grid (rows oy·s ± 1 are never sampled): must not reach the output.
            let off = if oy * s + 1 < h { oy * s + 1 } else { oy * s - 1 };
            x[((img * h + off) * w + ox * s) * c + ch] = v;
        }
        let x = as_stored(&x, dtype);
        let mut g = Graph::new(&gpu.ctx);
        let tx = g.input("x", &[n * h * w, c], dtype);
        let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, n, h, w, c).unwrap();
        let y = subsample(&mut g, "y", fm, s).unwrap();
        assert_eq!((y.n, y.h, y.w, y.c), (n, ho, wo, c));
        g.mark_output(y.id).unwrap();
        let (_, out) = run(g, &[("x", &x)]);
        let mut want = Vec::with_capacity(n * ho * wo * c);
        for img in 0..n {
            for oy in 0..ho {
                for ox in 0..wo {
                    let at = ((img * h + oy * s) * w + ox * s) * c;
                    want.extend_from_slice(&x[at..at + c]);
                }
            }
        }
        let got = &out.tensors["y"];
        assert_eq!(got.len(), want.len());
        let differ = got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differ, 0, "subsample n{n} {h}x{w}x{c} /{s} {dtype:?}: {differ} values differ in their bits");
        let kept = want.iter().filter(|v| !v.is_finite() || v.to_bits() == (-0.0f32).to_bits()).count();
        assert_eq!(kept, specials.len(), "every special value on the grid is in the output once");
    }
}

/// On CPU adapters a strided 1×1 conv (ResNet's downsample shortcut) runs as the subsample and the
/// 1×1 GEMM (`conv2d::conv2d`), so a cold lavapipe compiles no conv variant for it; elsewhere it is
/// the conv kernel. Both sum the same products in the same k order with the same epilogue, so with
/// the same tiles they agree bit for bit: residual, ReLU and bias, C_in on and off the quads, M and
/// C_out off the tile grid, f32 and f16 storage; and both match the reference.
#[test]
fn strided_1x1_conv_as_subsample_and_gemm_matches_the_conv_kernel_bit_for_bit() {
    let gpu = gpu();
    for (seed, n, h, w, cin, cout, ty) in
        [(740, 1, 13, 11, 64, 70, ALL_F32), (741, 3, 9, 6, 37, 40, ALL_F32), (742, 2, 11, 9, 24, 36, ALL_F16)]
    {
        let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        let mut rng = Rng::new(seed);
        let x = as_stored(&rng.vec(n * h * w * cin, -1.0, 1.0), ty.x);
        let wt = as_stored(&rng.vec(cout * cin, -0.3, 0.3), ty.w);
        let (b, r) = (rng.vec(cout, -0.5, 0.5), as_stored(&rng.vec(n * ho * wo * cout, -1.0, 1.0), ty.r));
        let tiles = ConvClass::of(cout, 1, 1).default_tiles(AdapterClass::Gpu);
        let run_as = |class: AdapterClass| {
            let mut g = Graph::new(&gpu.ctx);
            g.target_mut().class = class;
            let tx = g.input("x", &FeatureMap::graph_shape(Layout::Nhwc, n, h, w, cin), ty.x);
            let tw = g.input("w", &[cout, cin], ty.w);
            let tb = g.input("b", &[cout], DType::F32);
            let tr = g.input("r", &FeatureMap::graph_shape(Layout::Nhwc, n, ho, wo, cout), ty.r);
            let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, n, h, w, cin).unwrap();
            let mut opts = Conv2dOptions::square(1, 2, 0).act(Activation::Relu).out_dtype(ty.y);
            opts.tiles = Some(tiles);
            let y = conv2d::conv2d(&mut g, "y", fm, tw, Some(tb), Some(tr), opts).unwrap();
            g.mark_output(y.id).unwrap();
            let shaders: Vec<&str> = g.kernel_keys().map(|k| k.shader).collect();
            let (_, out) = run(g, &[("x", &x), ("w", &wt), ("b", &b), ("r", &r)]);
            (shaders, out.tensors["y"].clone())
        };
        let ((cpu_shaders, via_gemm), (gpu_shaders, via_conv)) = (run_as(AdapterClass::Cpu), run_as(AdapterClass::Gpu));
        assert_eq!(cpu_shaders, ["max_pool", "matmul"], "CPU class: subsample, then the GEMM");
        assert_eq!(gpu_shaders, ["conv2d"], "GPU class: the conv kernel");
        let geo = RefConv {
            n,
            h,
            w,
            cin,
            cout,
            kh: 1,
            kw: 1,
            stride: 2,
            pad: 0,
            input: Layout::Nhwc,
            output: Layout::Nhwc,
            act: Activation::Relu,
        };
        let want = conv2d_reference(&x, &wt, Some(&b), Some(&r), geo);
        let bound = if ty.y == DType::F16 { F16_OUTPUT_BOUND } else { F32_OUTPUT_BOUND };
        assert_close("1×1/2 as subsample + GEMM", &via_gemm, &want, bound);
        let differ = via_gemm.iter().zip(&via_conv).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differ, 0, "seed {seed}: {differ} of {} outputs differ from the conv kernel's", via_gemm.len());
    }
}

/// The patch matrix (`im2col::im2col`) against its reference, bit for bit: every tap copied as it
/// is (NaN payloads, ±inf and −0.0 included), zeros outside the map and in the columns past K.
/// NHWC by channel quads (C_in % 4 == 0) and by single channels, NCHW (the camera images), the
/// stem's K = 147 padded to 148 and wider padding, strides 1–3, windows that are not square, a
/// range of images (a patch matrix made in parts), f32 and f16, NaN-poisoned output; and
/// `pad_columns`, which pads a weight matrix the same way.
#[test]
fn im2col_copies_every_tap_bit_for_bit() {
    use ssr_gpu::kernels::im2col::{im2col, im2col_reference, pad_columns, padded_k, Window};
    let gpu = gpu();
    let specials = [f32::from_bits(0x7fc0_1234), f32::INFINITY, f32::NEG_INFINITY, -0.0];
    let win = |kh, kw, stride, pad| Window { kh, kw, stride, pad };
    let (nhwc, nchw) = (Layout::Nhwc, Layout::Nchw);
    for (seed, layout, n, h, w, c, wi, extra, images, dtype) in [
        (760, nhwc, 2, 9, 7, 12, win(3, 3, 2, 1), 0, 0..2, DType::F32),
        (761, nhwc, 1, 11, 13, 5, win(3, 3, 2, 1), 0, 0..1, DType::F32),
        (762, nchw, 3, 8, 6, 3, win(7, 7, 2, 3), 0, 0..3, DType::F32),
        (763, nhwc, 1, 6, 5, 8, win(3, 2, 1, 0), 8, 0..1, DType::F32),
        (764, nchw, 5, 9, 11, 3, win(7, 7, 2, 3), 4, 2..5, DType::F32),
        (765, nhwc, 2, 13, 11, 24, win(3, 3, 2, 1), 0, 0..2, DType::F16),
        (766, nhwc, 3, 7, 9, 7, win(3, 3, 3, 2), 4, 1..2, DType::F16),
    ] {
        let mut rng = Rng::new(seed);
        let mut x = rng.vec(n * h * w * c, -1.0, 1.0);
        // In the last image, which every range of this table reads.
        for (j, &v) in specials.iter().enumerate() {
            let per = x.len() / n;
            x[(images.end - 1) * per + (j * 7919 + 13) % per] = v;
        }
        let x = as_stored(&x, dtype);
        let kp = padded_k(wi.kh * wi.kw * c) + extra;
        let mut g = Graph::new(&gpu.ctx);
        let tx = g.input("x", &FeatureMap::graph_shape(layout, n, h, w, c), dtype);
        let fm = FeatureMap::wrap(&g, tx, layout, n, h, w, c).unwrap();
        let y = im2col(&mut g, "y", fm, wi, kp, images.clone()).unwrap();
        g.mark_output(y).unwrap();
        let (_, out) = run(g, &[("x", &x)]);
        let all = im2col_reference(&x, layout, (n, h, w, c), wi, kp);
        let per_image = all.len() / n;
        let want = &all[images.start * per_image..images.end * per_image];
        let got = &out.tensors["y"];
        assert_eq!(got.len(), want.len());
        let differ = got.iter().zip(want).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        let what = format!("im2col {layout:?} n{n} {h}x{w}x{c} {wi:?} to {kp} columns, images {images:?} {dtype:?}");
        assert_eq!(differ, 0, "{what}: {differ} values differ");
        assert!(want.iter().any(|v| v.is_nan()) && want.iter().any(|v| v.to_bits() == (-0.0f32).to_bits()), "{what}");
    }
    // A [37, 147] weight to 148 and to 152 columns.
    let mut rng = Rng::new(767);
    let a = rng.vec(37 * 147, -1.0, 1.0);
    for kp in [148, 152] {
        let mut g = Graph::new(&gpu.ctx);
        let ta = g.input("a", &[37, 147], DType::F32);
        let y = pad_columns(&mut g, "y", ta, kp).unwrap();
        g.mark_output(y).unwrap();
        let (_, out) = run(g, &[("a", &a)]);
        let want: Vec<f32> =
            a.chunks(147).flat_map(|r| r.iter().copied().chain(std::iter::repeat_n(0.0, kp - 147))).collect();
        assert!(out.tensors["y"].iter().zip(&want).all(|(x, y)| x.to_bits() == y.to_bits()), "pad_columns to {kp}");
    }
    // Bad column counts and image ranges are graph errors.
    let mut g = Graph::new(&gpu.ctx);
    let tx = g.input("x", &[2 * 5 * 5, 3], DType::F32);
    let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, 2, 5, 5, 3).unwrap();
    for kp in [26, 30] {
        let e = im2col(&mut g, "y", fm, win(3, 3, 1, 1), kp, 0..2).unwrap_err();
        assert!(e.to_string().contains("multiple of 4, at least K"), "{e}");
    }
    for images in [1..3, 1..1] {
        let e = im2col(&mut g, "y", fm, win(3, 3, 1, 1), 28, images).unwrap_err();
        assert!(e.to_string().contains("of a map of 2 images"), "{e}");
    }
}

/// On CPU adapters a strided k×k conv (the stem, layers 2–4's 3×3/2) runs as the patch matrix and
/// the GEMM (`conv2d::conv2d`), so a cold lavapipe compiles no conv variant for it; elsewhere it is
/// the conv kernel. Both sum the same products in the same k order with the same epilogue, so with
/// the same tiles they agree bit for bit: residual, ReLU and bias, C_in on and off the quads (the
/// weight then padded to the patch matrix's columns), the stem's 7×7 window on NHWC and NCHW
/// input, M and C_out off the tile grid, f32 and f16 storage; and both match the reference.
#[test]
fn strided_kxk_conv_as_im2col_and_gemm_matches_the_conv_kernel_bit_for_bit() {
    let gpu = gpu();
    let (nhwc, nchw) = (Layout::Nhwc, Layout::Nchw);
    for (seed, layout, n, h, w, cin, cout, k, ty) in [
        (770, nhwc, 1, 13, 11, 20, 70, 3, ALL_F32),
        (771, nhwc, 3, 9, 6, 13, 40, 3, ALL_F32),
        (772, nhwc, 2, 15, 13, 3, 64, 7, ALL_F32),
        (773, nchw, 2, 19, 17, 3, 64, 7, ALL_F32),
        (774, nhwc, 2, 11, 9, 24, 36, 3, ALL_F16),
        (775, nchw, 1, 21, 18, 3, 64, 7, Types { x: DType::F32, ..ALL_F16 }),
    ] {
        let (pad, kk) = (k / 2, k * k * cin);
        let (ho, wo) = ((h + 2 * pad - k) / 2 + 1, (w + 2 * pad - k) / 2 + 1);
        let mut rng = Rng::new(seed);
        let x = as_stored(&rng.vec(n * h * w * cin, -1.0, 1.0), ty.x);
        let wt = as_stored(&rng.vec(cout * kk, -0.3, 0.3), ty.w);
        let (b, r) = (rng.vec(cout, -0.5, 0.5), as_stored(&rng.vec(n * ho * wo * cout, -1.0, 1.0), ty.r));
        let tiles = ConvClass::of(cout, k, k).default_tiles(AdapterClass::Gpu);
        let run_as = |class: AdapterClass| {
            let mut g = Graph::new(&gpu.ctx);
            g.target_mut().class = class;
            let tx = g.input("x", &FeatureMap::graph_shape(layout, n, h, w, cin), ty.x);
            let tw = g.input("w", &[cout, kk], ty.w);
            let tb = g.input("b", &[cout], DType::F32);
            let tr = g.input("r", &FeatureMap::graph_shape(Layout::Nhwc, n, ho, wo, cout), ty.r);
            let fm = FeatureMap::wrap(&g, tx, layout, n, h, w, cin).unwrap();
            let mut opts = Conv2dOptions::square(k, 2, pad).act(Activation::Relu).out_dtype(ty.y);
            opts.tiles = Some(tiles);
            let y = conv2d::conv2d(&mut g, "y", fm, tw, Some(tb), Some(tr), opts).unwrap();
            g.mark_output(y.id).unwrap();
            let shaders: Vec<&str> = g.kernel_keys().map(|k| k.shader).collect();
            let (_, out) = run(g, &[("x", &x), ("w", &wt), ("b", &b), ("r", &r)]);
            (shaders, out.tensors["y"].clone())
        };
        let ((cpu_shaders, via_gemm), (gpu_shaders, via_conv)) = (run_as(AdapterClass::Cpu), run_as(AdapterClass::Gpu));
        let want_shaders: &[&str] = if kk % 4 == 0 { &["im2col", "matmul"] } else { &["im2col", "im2col", "matmul"] };
        assert_eq!(cpu_shaders, want_shaders, "CPU class: the patch matrix (and the padded weight), then the GEMM");
        assert_eq!(gpu_shaders, ["conv2d"], "GPU class: the conv kernel");
        let geo = RefConv {
            n,
            h,
            w,
            cin,
            cout,
            kh: k,
            kw: k,
            stride: 2,
            pad,
            input: layout,
            output: Layout::Nhwc,
            act: Activation::Relu,
        };
        let want = conv2d_reference(&x, &wt, Some(&b), Some(&r), geo);
        let bound = if ty.y == DType::F16 { F16_OUTPUT_BOUND } else { F32_OUTPUT_BOUND };
        assert_close(&format!("{k}×{k}/2 from {layout:?} as im2col + GEMM"), &via_gemm, &want, bound);
        let differ = via_gemm.iter().zip(&via_conv).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differ, 0, "seed {seed}: {differ} of {} outputs differ from the conv kernel's", via_gemm.len());
    }
}

/// How a strided k×k conv runs on a CPU adapter (graphs built, not run): the patch matrix and the
/// GEMM, from NHWC and from NCHW (the stem reading the camera images), with the weight padded where
/// K % 4 != 0; a patch matrix over the engine's storage binding size in parts of whole images,
/// each part's GEMM output copied into place (the stem: 218 MB for six cameras); and the conv
/// kernel where parts do not apply (a residual, or one image's patches over a binding).
#[test]
fn strided_kxk_conv_on_cpu_adapters_runs_as_patches_and_gemm_in_parts_that_fit_a_binding() {
    let gpu = gpu();
    let ops = |layout: Layout, n: usize, h: usize, w: usize, cin: usize, k: usize, residual: bool| {
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().class = AdapterClass::Cpu;
        let tx = g.input("x", &FeatureMap::graph_shape(layout, n, h, w, cin), DType::F32);
        let tw = g.input("w", &[64, k * k * cin], DType::F32);
        let (ho, wo) = ((h + 2 * (k / 2) - k) / 2 + 1, (w + 2 * (k / 2) - k) / 2 + 1);
        let tr = residual.then(|| g.input("r", &[n * ho * wo, 64], DType::F32));
        let fm = FeatureMap::wrap(&g, tx, layout, n, h, w, cin).unwrap();
        conv2d::conv2d(&mut g, "y", fm, tw, None, tr, Conv2dOptions::square(k, 2, k / 2)).unwrap();
        g.ops()
            .iter()
            .map(|op| match &op.kind {
                ssr_gpu::graph::OpKind::Dispatch(d) => d.key.shader.to_string(),
                ssr_gpu::graph::OpKind::Copy { dst_offset, .. } => format!("copy to {dst_offset}"),
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(ops(Layout::Nchw, 2, 37, 29, 3, 7, false), ["im2col", "im2col", "matmul"], "NCHW, K = 147");
    assert_eq!(ops(Layout::Nhwc, 2, 37, 29, 12, 3, true), ["im2col", "matmul"], "NHWC, residual");
    // The model's largest in one part: layer2's first 3×3/2, 6 cameras of 96×160×128 (106 MB).
    assert_eq!(ops(Layout::Nhwc, 6, 96, 160, 128, 3, false), ["im2col", "matmul"]);
    // The stem: 6 × 192·320 rows of 148 columns (36.4 MB an image) in two parts of three images.
    let part = 3 * 192 * 320 * 64 * 4;
    let stem = ["im2col", "im2col", "matmul", "copy to 0", "im2col", "matmul"].map(String::from).to_vec();
    let mut want = stem;
    want.push(format!("copy to {part}"));
    assert_eq!(ops(Layout::Nchw, 6, 384, 640, 3, 7, false), want);
    // In parts only without a residual; one image's patches over a binding: the conv kernel.
    assert_eq!(ops(Layout::Nchw, 6, 384, 640, 3, 7, true), ["conv2d"], "parts and a residual");
    assert_eq!(ops(Layout::Nhwc, 1, 1100, 1100, 12, 7, false), ["conv2d"], "one image's patches over 128 MiB");
}
