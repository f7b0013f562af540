//! Tile table and autotuner (src/kernels/tuning.rs): the default table is the hand-picked tiles; a
//! graph with a non-default table still matches the CPU reference (awkward sizes, poisoned
//! outputs) and really compiles the table's tiles; a tuned table round-trips through the JSON
//! cache, a corrupt or mismatched cache file is ignored; a wrong or invalid candidate is never
//! chosen.

mod common;
use common::*;

use std::sync::Arc;

use ssr_gpu::device::AdapterClass;
use ssr_gpu::kernels::conv2d::{self, conv2d_reference, Conv2dOptions, FeatureMap, Layout, RefConv};
use ssr_gpu::kernels::matmul::{self, matmul_reference, Activation, BLayout, MatmulOptions, Tiles};
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::tiles::{ConvClass, MatmulClass, TileTable, CPU_WIDE_KXK_TILES, CPU_WIDE_TILES};
use ssr_gpu::kernels::tuning::{
    cache_path, load_cached, load_or_tune, save_cached, tune_class, Autotune, Candidates, ShapeClass, TileSource,
    TuneKey, TuneOptions, TuneReport,
};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

const fn t(bm: u32, bn: u32, tm: u32, tn: u32) -> Tiles {
    Tiles { bm, bn, bk: 8, tm, tn }
}

/// A table unlike both adapter classes' defaults, every entry a valid tile.
fn odd_table() -> TileTable {
    TileTable {
        matmul: [t(128, 64, 16, 8), t(256, 256, 16, 16), t(128, 192, 16, 12), t(64, 128, 8, 8), t(256, 128, 16, 16)],
        conv: [t(128, 64, 16, 8), t(128, 256, 16, 16), t(256, 64, 32, 8), t(32, 64, 4, 4)],
    }
}

#[test]
fn default_table_is_the_hand_picked_tiles() {
    // The CPU adapters' general tile: the 32×32 blocks.
    assert_eq!(Tiles::for_class(AdapterClass::Cpu), CPU_WIDE_TILES);
    for class in [AdapterClass::Cpu, AdapterClass::Gpu] {
        let d = TileTable::defaults(class);
        for (n, k) in
            [(1, 1), (12, 256), (64, 4096), (65, 64), (192, 256), (192, 512), (256, 257), (512, 256), (2048, 512)]
        {
            let c = MatmulClass::of(n, k);
            assert_eq!(d.matmul(n, k), c.default_tiles(class), "{class:?} matmul N={n} K={k}");
            // Only the classes whose N the general tile's columns do not divide differ from it.
            let narrow = matches!(c, MatmulClass::NarrowN | MatmulClass::MidNOdd);
            assert_eq!(d.matmul(n, k) == Tiles::for_class(class), !narrow, "{class:?} matmul N={n} K={k}");
            if narrow && [64, 192].contains(&n) {
                assert_eq!(n % d.matmul(n, k).bn as usize, 0, "{class:?}: the model's N={n} fills whole tiles");
            }
        }
        for (cout, kk) in [(64, 1), (64, 3), (64, 7), (1, 3), (65, 1), (128, 3), (256, 1), (2048, 1)] {
            // The hand-picked conv tiles, as they were chosen before the table held them.
            let want = match (class, cout <= 64) {
                (AdapterClass::Cpu, false) if kk == 1 => CPU_WIDE_TILES,
                (AdapterClass::Cpu, false) => CPU_WIDE_KXK_TILES,
                (AdapterClass::Cpu, true) => t(256, 64, 32, 8),
                (AdapterClass::Gpu, false) => t(128, 128, 8, 8),
                (AdapterClass::Gpu, true) => t(128, 64, 8, 8),
            };
            assert_eq!(d.conv(cout, kk, kk), want, "{class:?} conv C_out={cout} {kk}x{kk}");
        }
    }
    let gpu = gpu();
    assert_eq!(*Graph::new(&gpu.ctx).target().tiles, TileTable::defaults(gpu.ctx.class));
}

/// GEMMs of at most `SMALL_M` = 32 rows (the head's token matmuls, its way-point output of 18 rows)
/// get 16-row tiles on CPU adapters only.
#[test]
fn small_m_rule_is_cpu_only() {
    use ssr_gpu::kernels::tiles::{small_m_tiles, SMALL_M};
    let t = small_m_tiles(AdapterClass::Cpu, 16).expect("CPU, M = 16");
    assert_eq!((t.bm, t.tm), (16, 16), "one row of invocations covers all 16 rows");
    assert_eq!(small_m_tiles(AdapterClass::Cpu, 1), Some(t));
    assert_eq!((SMALL_M, small_m_tiles(AdapterClass::Cpu, 18)), (32, Some(t)));
    assert_eq!(small_m_tiles(AdapterClass::Cpu, SMALL_M + 1), None);
    assert_eq!(small_m_tiles(AdapterClass::Gpu, 16), None);
}

#[test]
fn shape_classes_separate_the_model_shapes() {
    assert_eq!(MatmulClass::of(12, 256), MatmulClass::NarrowN);
    assert_eq!(MatmulClass::of(192, 256), MatmulClass::MidNOdd);
    assert_eq!(MatmulClass::of(192, 512), MatmulClass::MidNOdd);
    assert_eq!(MatmulClass::of(256, 256), MatmulClass::MidNShortK);
    assert_eq!(MatmulClass::of(256, 512), MatmulClass::MidNLongK);
    assert_eq!(MatmulClass::of(512, 256), MatmulClass::WideN);
    assert_eq!(ConvClass::of(64, 7, 7), ConvClass::NarrowKxK);
    assert_eq!(ConvClass::of(64, 1, 1), ConvClass::Narrow1x1);
    assert_eq!(ConvClass::of(256, 1, 1), ConvClass::Wide1x1);
    assert_eq!(ConvClass::of(512, 3, 3), ConvClass::WideKxK);
    // Each class of odd_table has its own tiles, so the lookups below prove the class mapping.
    let o = odd_table();
    assert_eq!(o.matmul(300, 64), o.matmul[4]);
    assert_eq!(o.matmul(192, 256), o.matmul[2]);
    assert_eq!(o.conv(100, 1, 1), o.conv[2]);
}

/// Matmuls of each class through a graph with `odd_table`: NaN-poisoned outputs, sizes off the
/// tile grid, against the CPU reference; the pipelines they run carry the table's tiles.
#[test]
fn graph_with_non_default_table_matches_reference() {
    let gpu = gpu();
    let registry = KernelRegistry::new(&gpu.ctx);
    let table = Arc::new(odd_table());
    let mut rng = Rng::new(11);
    // (M above `SMALL_M`: a GEMM of fewer rows takes the small-M tiles on CPU adapters.)
    for (m, n, k) in [(77, 45, 130), (33, 200, 100), (41, 129, 300), (70, 300, 37)] {
        let (a, b, bias) = (rng.vec(m * k, -1.0, 1.0), rng.vec(n * k, -1.0, 1.0), rng.vec(n, -1.0, 1.0));
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().tiles = table.clone();
        let ai = g.input("a", &[m, k], DType::F32);
        let bi = g.input("b", &[n, k], DType::F32);
        let bb = g.input("bias", &[n], DType::F32);
        let opts = MatmulOptions { b_layout: BLayout::NK, act: Activation::Gelu, ..Default::default() };
        let c = matmul::matmul(&mut g, "c", ai, bi, Some(bb), None, opts).unwrap();
        g.mark_output(c).unwrap();
        let keys: Vec<String> = g.kernel_keys().map(|k| k.label()).collect();
        let plan = g.compile(&gpu.ctx, &registry).unwrap();
        plan.poison(&gpu.ctx, f32::NAN);
        let out = plan.run(&gpu.ctx, &[("a", &a), ("b", &b), ("bias", &bias)]).unwrap();
        let want = matmul_reference(&a, &b, Some(&bias), None, 1, m, n, k, BLayout::NK, Activation::Gelu);
        assert_close(&format!("matmul {m}x{n}x{k}"), &out.tensors["c"], &want, 1e-4);
        let tiles = table.matmul(n, k);
        let label = format!("BM={},BN={}", tiles.bm, tiles.bn);
        // (One pipeline may serve several of these dispatches: the epilogue switches. On CPU
        // adapters a GELU GEMM has a GELU pass after it.)
        let tiled: Vec<&String> =
            keys.iter().filter(|l| l.starts_with("matmul/") || l.starts_with("conv2d/")).collect();
        assert!(!tiled.is_empty() && tiled.iter().all(|l| l.contains(&label)), "{label} not in {keys:?}");
    }
    for (h, w, cin, cout, kk) in [(5, 7, 6, 13, 1), (6, 5, 5, 20, 3), (4, 9, 8, 70, 1), (7, 6, 3, 90, 3)] {
        let pad = kk / 2;
        let kdim = kk * kk * cin;
        let (x, wt, bias, res) = (
            rng.vec(h * w * cin, -1.0, 1.0),
            rng.vec(cout * kdim, -1.0, 1.0),
            rng.vec(cout, -1.0, 1.0),
            rng.vec(h * w * cout, -1.0, 1.0),
        );
        let mut g = Graph::new(&gpu.ctx);
        g.target_mut().tiles = table.clone();
        let xi = g.input("x", &[h * w, cin], DType::F32);
        let wi = g.input("w", &[cout, kdim], DType::F32);
        let bi = g.input("bias", &[cout], DType::F32);
        let ri = g.input("r", &[h * w, cout], DType::F32);
        let fm = FeatureMap::wrap(&g, xi, Layout::Nhwc, 1, h, w, cin).unwrap();
        let opts = Conv2dOptions::square(kk, 1, pad).act(Activation::Relu);
        let y = conv2d::conv2d(&mut g, "y", fm, wi, Some(bi), Some(ri), opts).unwrap();
        g.mark_output(y.id).unwrap();
        let keys: Vec<String> = g.kernel_keys().map(|k| k.label()).collect();
        let plan = g.compile(&gpu.ctx, &registry).unwrap();
        plan.poison(&gpu.ctx, f32::NAN);
        let out = plan.run(&gpu.ctx, &[("x", &x), ("w", &wt), ("bias", &bias), ("r", &res)]).unwrap();
        let geo = RefConv::nhwc(h, w, cin, cout, kk, pad, Activation::Relu);
        let want = conv2d_reference(&x, &wt, Some(&bias), Some(&res), geo);
        assert_close(&format!("conv {kk}x{kk} {cin}->{cout} at {h}x{w}"), &out.tensors["y"], &want, 1e-4);
        let tiles = table.conv(cout, kk, kk);
        let label = format!("BM={},BN={}", tiles.bm, tiles.bn);
        // (One pipeline may serve several of these dispatches: the epilogue switches. On CPU
        // adapters a GELU GEMM has a GELU pass after it.)
        let tiled: Vec<&String> =
            keys.iter().filter(|l| l.starts_with("matmul/") || l.starts_with("conv2d/")).collect();
        assert!(!tiled.is_empty() && tiled.iter().all(|l| l.contains(&label)), "{label} not in {keys:?}");
    }
}

/// A candidate whose output is wrong (fault injected by `TuneOptions::corrupt`) and one that fails
/// validation are rejected and never win, whatever their speed.
#[test]
fn wrong_and_invalid_candidates_are_rejected() {
    let gpu = gpu();
    let class = gpu.ctx.class;
    let default = TileTable::defaults(class);
    let invalid = Tiles { bm: 128, bn: 128, bk: 8, tm: 6, tn: 16 };
    let other = match class {
        AdapterClass::Cpu => t(128, 64, 16, 8),
        AdapterClass::Gpu => t(64, 64, 4, 4),
    };
    // Corrupt the default: then only `other` is eligible and must win.
    let for_class = |d: Tiles| TuneOptions {
        candidates: Candidates { matmul: vec![invalid, other], conv: vec![invalid, other] },
        runs: 1,
        corrupt: Some(d),
        min_gain: 1.0,
    };
    for (shape, d) in [
        (ShapeClass::Matmul(MatmulClass::MidNShortK), default.matmul[1]),
        (ShapeClass::Conv(ConvClass::NarrowKxK), default.conv[1]),
    ] {
        let r = tune_class(&gpu.ctx, &gpu.registry, shape, &for_class(d));
        let get = |tl: Tiles| r.candidates.iter().find(|c| c.tiles == tl).unwrap_or_else(|| panic!("{tl} not tried"));
        let bad = get(d);
        assert!(bad.rejected.as_deref().is_some_and(|w| w.contains("wrong output")), "{shape:?}: {bad:?}");
        assert!(get(invalid).rejected.as_deref().is_some_and(|w| w.contains("invalid")), "{shape:?}: {r:?}");
        let good = get(other);
        assert!(good.rejected.is_none() && good.gflops.is_some_and(|g| g > 0.0), "{shape:?}: {good:?}");
        assert!(good.rel_error.is_some_and(|e| e < 1e-4));
        assert_eq!(r.winner, other, "{shape:?}: {r:?}");
    }
    // With every candidate rejected the default stays.
    let opts = TuneOptions {
        candidates: Candidates { matmul: vec![invalid], conv: vec![] },
        runs: 1,
        corrupt: Some(default.matmul[0]),
        min_gain: 1.0,
    };
    let r = tune_class(&gpu.ctx, &gpu.registry, ShapeClass::Matmul(MatmulClass::NarrowN), &opts);
    assert!(r.candidates.iter().all(|c| c.rejected.is_some()), "{r:?}");
    assert_eq!(r.winner, default.matmul[0]);
    // A correct default is only replaced by a candidate that is min_gain times faster.
    let opts = TuneOptions {
        candidates: Candidates { matmul: vec![other], conv: vec![] },
        runs: 1,
        corrupt: None,
        min_gain: f64::INFINITY,
    };
    let r = tune_class(&gpu.ctx, &gpu.registry, ShapeClass::Matmul(MatmulClass::WideN), &opts);
    assert!(r.candidates.iter().all(|c| c.rejected.is_none()), "{r:?}");
    assert_eq!(r.winner, default.matmul[4]);
}

fn report(table: TileTable) -> TuneReport {
    TuneReport { table, classes: Vec::new(), seconds: 1.5, compile_seconds: 1.0 }
}

#[test]
fn tuned_table_round_trips_through_the_json_cache() {
    let gpu = gpu();
    let dir = tempfile::tempdir().unwrap();
    let file = cache_path(dir.path(), &gpu.ctx);
    let cands = Candidates::for_class(gpu.ctx.class);
    let key = TuneKey::new(&gpu.ctx, &cands);
    save_cached(&file, &key, &report(odd_table())).unwrap();
    assert_eq!(load_cached(&file, &key).unwrap().table, odd_table());
    // Cached mode takes it without tuning.
    let opts = TuneOptions::for_class(gpu.ctx.class);
    let (table, source, _) = load_or_tune(&gpu.ctx, &gpu.registry, Autotune::Cached, Some(dir.path()), &opts).unwrap();
    assert_eq!((table, source), (odd_table(), TileSource::Cache(file.clone())));
    // Off ignores it.
    let (table, source, _) = load_or_tune(&gpu.ctx, &gpu.registry, Autotune::Off, Some(dir.path()), &opts).unwrap();
    assert_eq!((table, source), (TileTable::defaults(gpu.ctx.class), TileSource::Defaults));
}

#[test]
fn mismatched_or_corrupt_cache_is_ignored() {
    let gpu = gpu();
    let dir = tempfile::tempdir().unwrap();
    let file = cache_path(dir.path(), &gpu.ctx);
    let cands = Candidates::for_class(gpu.ctx.class);
    let key = TuneKey::new(&gpu.ctx, &cands);
    save_cached(&file, &key, &report(odd_table())).unwrap();
    let mismatched = [
        TuneKey { driver_info: "another driver build".into(), ..key.clone() },
        TuneKey { adapter: "another adapter".into(), ..key.clone() },
        TuneKey { crate_version: "0.0.0".into(), ..key.clone() },
        TuneKey::new(&gpu.ctx, &Candidates { matmul: vec![t(64, 64, 4, 4)], conv: cands.conv.clone() }),
    ];
    for k in &mismatched {
        assert!(load_cached(&file, k).is_none(), "{k:?} must not match {key:?}");
    }
    let text = std::fs::read(&file).unwrap();
    for bad in [&b"not json"[..], &text[..text.len() / 2], b"", b"{\"key\": 1}"] {
        std::fs::write(&file, bad).unwrap();
        assert!(load_cached(&file, &key).is_none());
    }
    // Cached mode over a corrupt file re-tunes (here with no candidates beyond the defaults, so
    // it stays cheap) and replaces the file with a valid one.
    std::fs::write(&file, b"\x00garbage").unwrap();
    let opts =
        TuneOptions { candidates: Candidates { matmul: vec![], conv: vec![] }, runs: 1, corrupt: None, min_gain: 1.0 };
    let (table, source, rep) =
        load_or_tune(&gpu.ctx, &gpu.registry, Autotune::Cached, Some(dir.path()), &opts).unwrap();
    assert!(matches!(source, TileSource::Tuned { .. }), "{source:?}");
    assert_eq!(table, TileTable::defaults(gpu.ctx.class));
    assert_eq!(rep.unwrap().classes.len(), MatmulClass::ALL.len() + ConvClass::ALL.len());
    let key0 = TuneKey::new(&gpu.ctx, &opts.candidates);
    assert_eq!(load_cached(&file, &key0).map(|r| r.table), Some(table));
}
