//! Winograd F(2×2,3×3) and F(4×4,3×3) convolutions (`kernels::winograd`, through `conv2d` with
//! `Conv2dOptions::winograd`) against the direct CPU reference `conv2d_reference`: every 3×3
//! stride-1 shape class of the model at its real spatial size (C = 64/128/256/512 at 96×160,
//! 48×80, 24×40, 12×20, and the FPN's NCHW output), then awkward sizes (odd H/W, H or W of 1, 2,
//! 3 — tiles hanging over every edge —, C_out not a tile multiple, batch > 1, padding 0 and 2),
//! with and without bias, residual and ReLU, every GEMM tile configuration, and f16 storage.
//! Outputs and intermediates (the transformed input and the GEMM output) are NaN-poisoned before
//! each run. Errors are printed as (‖err‖₂/‖ref‖₂, max|err|/max|ref|).

mod common;
use common::*;

use ssr_gpu::kernels::conv2d::{self, conv2d_reference, Conv2dOptions, FeatureMap, Layout, RefConv};
use ssr_gpu::kernels::matmul::{Activation, Tiles};
use ssr_gpu::kernels::tiles::CPU_WIDE_KXK_TILES;
use ssr_gpu::kernels::winograd::{transform_weights, ConvAlgo, WinogradTile};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

const F2: WinogradTile = WinogradTile::F2;
const F4: WinogradTile = WinogradTile::F4;

#[derive(Clone, Copy)]
struct Case {
    n: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    pad: usize,
    output: Layout,
    act: Activation,
    bias: bool,
    residual: bool,
    tiles: Option<Tiles>,
    /// Storage type of the input (and so of the intermediates), weight, residual and output.
    dtype: DType,
}

fn case(n: usize, h: usize, w: usize, cin: usize, cout: usize) -> Case {
    Case {
        n,
        h,
        w,
        cin,
        cout,
        pad: 1,
        output: Layout::Nhwc,
        act: Activation::Relu,
        bias: true,
        residual: false,
        tiles: None,
        dtype: DType::F32,
    }
}

/// Run `c` by Winograd `tile` and compare with the direct reference; both relative errors must be
/// below `bound`. Returns (L2 ratio, max ratio).
fn check(seed: u64, c: Case, tile: WinogradTile, bound: f64) -> (f64, f64) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let k = 9 * c.cin;
    let x = as_stored(&rng.vec(c.n * c.h * c.w * c.cin, -1.0, 1.0), c.dtype);
    let wb = (3.0 / k as f32).sqrt();
    let w = rng.vec(c.cout * k, -wb, wb);
    let b = rng.vec(c.cout, -0.5, 0.5);
    let (ho, wo) = (c.h + 2 * c.pad - 2, c.w + 2 * c.pad - 2);
    let r = as_stored(&rng.vec(c.n * ho * wo * c.cout, -1.0, 1.0), c.dtype);
    let u = transform_weights(&w, c.cout, c.cin, tile);

    let mut g = Graph::new(&gpu.ctx);
    let tx = g.input("x", &[c.n * c.h * c.w, c.cin], c.dtype);
    let tu = g.input("u", &[tile.positions(), c.cout, c.cin], c.dtype);
    let tb = c.bias.then(|| g.input("b", &[c.cout], DType::F32));
    let tr = c.residual.then(|| g.input("r", &FeatureMap::graph_shape(c.output, c.n, ho, wo, c.cout), c.dtype));
    let fm = FeatureMap::wrap(&g, tx, Layout::Nhwc, c.n, c.h, c.w, c.cin).unwrap();
    let mut opts =
        Conv2dOptions::square(3, 1, c.pad).act(c.act).output(c.output).out_dtype(c.dtype).winograd(Some(tile));
    opts.tiles = c.tiles;
    let y = conv2d::conv2d(&mut g, "y", fm, tu, tb, tr, opts).unwrap();
    assert_eq!((y.h, y.w, y.c), (ho, wo, c.cout));
    assert_eq!(g.ops().len(), 3, "input transform, GEMM, output transform");
    g.mark_output(y.id).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("x", &x), ("u", &u)];
    if c.bias {
        inputs.push(("b", &b));
    }
    if c.residual {
        inputs.push(("r", &r));
    }
    let (_, out) = run(g, &inputs);
    let geo = RefConv {
        n: c.n,
        h: c.h,
        w: c.w,
        cin: c.cin,
        cout: c.cout,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: c.pad,
        input: Layout::Nhwc,
        output: c.output,
        act: c.act,
    };
    let want = conv2d_reference(&x, &w, c.bias.then_some(&b[..]), c.residual.then_some(&r[..]), geo);
    let got = &out.tensors["y"];
    let e = errors(got, &want);
    let (l2, mx) = (e.l2, e.max);
    let what = format!(
        "winograd {} n{} {}x{} {}->{} p{} {:?} {:?} bias={} res={} tiles={:?} {:?}",
        tile.name(),
        c.n,
        c.h,
        c.w,
        c.cin,
        c.cout,
        c.pad,
        c.output,
        c.act,
        c.bias,
        c.residual,
        c.tiles.map(|t| t.to_string()),
        c.dtype
    );
    eprintln!("{what}: rel error L2 {l2:.2e}, max {mx:.2e}");
    assert_close(&what, got, &want, bound);
    assert!(mx < bound, "{what}: max|err|/max|ref| {mx:e} >= {bound:e}");
    (l2, mx)
}

/// fp32 bounds per tile: F(2×2) measures ~1e-7, F(4×4) ~1e-6 (its transform coefficients reach 8
/// and 1/24); a wrong transform, tap or edge is O(1).
fn bound(tile: WinogradTile) -> f64 {
    match tile {
        WinogradTile::F2 => 2e-6,
        WinogradTile::F4 => 2e-5,
    }
}

/// The model's 3×3 stride-1 convs at their real spatial size (one camera): layer1..layer4's conv2
/// (ReLU) and the FPN output conv (no activation, NCHW img_feats).
#[test]
fn model_shape_classes() {
    for tile in [F2, F4] {
        let mut worst = (0f64, 0f64);
        for (i, &(h, w, c)) in [(96, 160, 64), (48, 80, 128), (24, 40, 256), (12, 20, 512)].iter().enumerate() {
            let e = check(100 + i as u64, case(1, h, w, c, c), tile, bound(tile));
            worst = (worst.0.max(e.0), worst.1.max(e.1));
        }
        let mut fpn = case(1, 12, 20, 256, 256);
        fpn.act = Activation::None;
        fpn.output = Layout::Nchw;
        let e = check(110, fpn, tile, bound(tile));
        worst = (worst.0.max(e.0), worst.1.max(e.1));
        eprintln!("{}: worst over the model's classes: L2 {:.2e}, max {:.2e}", tile.name(), worst.0, worst.1);
    }
}

/// Tiles over every edge: odd sizes, sizes below one tile, one row or column, batch > 1.
#[test]
fn awkward_sizes() {
    let mut seed = 200;
    for tile in [F2, F4] {
        for &(n, h, w, cin, cout) in &[
            (1, 13, 11, 20, 68),
            (3, 7, 9, 12, 36),
            (2, 1, 1, 8, 4),
            (1, 1, 7, 4, 8),
            (1, 5, 1, 16, 12),
            (2, 2, 3, 8, 20),
            (1, 3, 2, 4, 4),
            (2, 6, 10, 36, 132),
        ] {
            check(seed, case(n, h, w, cin, cout), tile, bound(tile));
            seed += 1;
        }
    }
}

/// The epilogue variants (bias, residual before the ReLU, no activation, NCHW output with an NCHW
/// residual) and other paddings.
#[test]
fn epilogue_and_padding() {
    let mut seed = 300;
    for tile in [F2, F4] {
        let variants: [(Activation, bool, bool, Layout, usize); 6] = [
            (Activation::Relu, true, true, Layout::Nhwc, 1),
            (Activation::None, false, true, Layout::Nhwc, 1),
            (Activation::None, false, false, Layout::Nhwc, 1),
            (Activation::Relu, true, true, Layout::Nchw, 1),
            (Activation::Relu, true, false, Layout::Nhwc, 0),
            (Activation::None, true, true, Layout::Nhwc, 2),
        ];
        for (act, bias, residual, output, pad) in variants {
            let mut c = case(2, 9, 7, 24, 40);
            (c.act, c.bias, c.residual, c.output, c.pad) = (act, bias, residual, output, pad);
            check(seed, c, tile, bound(tile));
            seed += 1;
        }
    }
}

/// The GEMM with every tile configuration the CPU and GPU tables use (and a small one).
#[test]
fn every_gemm_tile_configuration() {
    let tiles = [
        Tiles { bm: 128, bn: 128, bk: 8, tm: 16, tn: 16 },
        Tiles { bm: 256, bn: 64, bk: 8, tm: 32, tn: 8 },
        // The CPU default for C_out > 64.
        CPU_WIDE_KXK_TILES,
        Tiles { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 },
        Tiles { bm: 128, bn: 64, bk: 8, tm: 8, tn: 8 },
        Tiles { bm: 32, bn: 32, bk: 8, tm: 4, tn: 4 },
    ];
    for (i, t) in tiles.into_iter().enumerate() {
        for tile in [F2, F4] {
            let mut c = case(2, 11, 13, 20, 72);
            c.tiles = Some(t);
            c.residual = true;
            check(400 + i as u64, c, tile, bound(tile));
        }
    }
}

/// f16 storage of the input, the intermediates, the transformed weight, the residual and the
/// output (as `--precision f16` runs it), against the reference on the f16-rounded input and
/// residual with the f32 weights: bound 1e-2.
#[test]
fn f16_storage() {
    let mut worst = [0f64; 2];
    for (ti, tile) in [F2, F4].into_iter().enumerate() {
        for (i, &(n, h, w, c, res)) in
            [(1, 24, 40, 256, false), (1, 12, 20, 512, true), (2, 13, 11, 20, true), (1, 1, 3, 8, false)]
                .iter()
                .enumerate()
        {
            let mut cs = case(n, h, w, c, c);
            cs.residual = res;
            cs.dtype = DType::F16;
            let e = check(500 + i as u64, cs, tile, 1e-2);
            worst[ti] = worst[ti].max(e.0.max(e.1));
        }
    }
    eprintln!("f16 storage: worst rel error F(2x2) {:.2e}, F(4x4) {:.2e}", worst[0], worst[1]);
}

#[test]
fn rejects_what_it_cannot_run() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("x", &[2 * 5 * 5, 8], DType::F32);
    let fm = FeatureMap::wrap(&g, x, Layout::Nhwc, 2, 5, 5, 8).unwrap();
    let u = g.input("u", &[16, 12, 8], DType::F32);
    // A 36-position weight for the 16-position tile.
    let e =
        conv2d::conv2d(&mut g, "y", fm, u, None, None, Conv2dOptions::square(3, 1, 1).winograd(Some(F4))).unwrap_err();
    assert!(e.to_string().contains("transformed weight shape"), "{e}");
    let e =
        conv2d::conv2d(&mut g, "y", fm, u, None, None, Conv2dOptions::square(3, 2, 1).winograd(Some(F2))).unwrap_err();
    assert!(e.to_string().contains("stride-1"), "{e}");
    // C_in not a multiple of 4: Winograd refuses, and no algorithm choice sends such a conv there.
    let x6 = g.input("x6", &[25, 6], DType::F32);
    let fm6 = FeatureMap::wrap(&g, x6, Layout::Nhwc, 1, 5, 5, 6).unwrap();
    let u6 = g.input("u6", &[16, 12, 6], DType::F32);
    let e = conv2d::conv2d(&mut g, "y", fm6, u6, None, None, Conv2dOptions::square(3, 1, 1).winograd(Some(F2)))
        .unwrap_err();
    assert!(e.to_string().contains("multiples of 4"), "{e}");
    for algo in [ConvAlgo::Auto, ConvAlgo::Winograd(F2), ConvAlgo::Winograd(F4)] {
        assert_eq!(algo.winograd_tile(3, 1, 6, 12), None, "{algo}");
    }
}
