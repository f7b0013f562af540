//! The fused deformable sampling kernel (TSA and SCA variants) against its CPU reference:
//! random awkward sizes, points outside the map (zero padding), points exactly on the borders
//! (px = -1, -0.5, 0, W-1, W-0.5, W and their neighbours), huge coordinates (±1e7, as anchors
//! behind a camera produce), queries that no camera hits; NaN-poisoned outputs; rel error < 1e-4.

mod common;
use common::*;

use ssr_gpu::kernels::deformable::{
    deformable_sca, deformable_sca_reference, deformable_tsa, deformable_tsa_reference, DeformShape, ROW_PER_HEAD,
};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

struct TsaCase {
    s: DeformShape,
    offlog: Vec<f32>,
    refs: Vec<f32>,
    v0: Vec<f32>,
    v1: Vec<f32>,
}

fn run_tsa(c: &TsaCase, same_value: bool) -> (Vec<f32>, Vec<f32>) {
    let gpu = gpu();
    let s = c.s;
    let mut g = Graph::new(&gpu.ctx);
    let off = g.input("offlog", &[s.n, s.heads * ROW_PER_HEAD], DType::F32);
    let refs = g.input("refs", &[2, s.n, 2], DType::F32);
    let v0 = g.input("v0", &[s.h * s.w, s.channels()], DType::F32);
    let v1 = if same_value { v0 } else { g.input("v1", &[s.h * s.w, s.channels()], DType::F32) };
    let out = deformable_tsa(&mut g, "out", off, refs, v0, v1, s.heads, (s.h, s.w)).unwrap();
    g.mark_output(out).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![("offlog", &c.offlog), ("refs", &c.refs), ("v0", &c.v0)];
    if !same_value {
        inputs.push(("v1", &c.v1));
    }
    let (_, o) = run(g, &inputs);
    let want = deformable_tsa_reference(&c.offlog, &c.refs, &c.v0, if same_value { &c.v0 } else { &c.v1 }, s);
    (o.tensors["out"].clone(), want)
}

fn random_tsa(seed: u64, s: DeformShape, ref_lo: f32, ref_hi: f32) -> TsaCase {
    let mut rng = Rng::new(seed);
    let mut offlog = rng.vec(s.n * s.heads * ROW_PER_HEAD, -3.0, 3.0);
    // Logits in a wider range so the softmax is far from uniform.
    for q in 0..s.n {
        for k in 0..s.heads * 8 {
            offlog[q * s.heads * ROW_PER_HEAD + s.heads * 16 + k] *= 2.0;
        }
    }
    TsaCase {
        s,
        offlog,
        refs: rng.vec(2 * s.n * 2, ref_lo, ref_hi),
        v0: rng.vec(s.h * s.w * s.channels(), -1.0, 1.0),
        v1: rng.vec(s.h * s.w * s.channels(), -1.0, 1.0),
    }
}

#[test]
fn tsa_random_awkward_sizes() {
    for (i, &(n, heads, dh, h, w)) in
        [(1, 1, 4, 1, 1), (37, 3, 8, 7, 11), (130, 8, 32, 13, 29), (257, 2, 12, 100, 3)].iter().enumerate()
    {
        let s = DeformShape { n, heads, head_dim: dh, h, w };
        let c = random_tsa(10 + i as u64, s, -0.3, 1.3);
        let (got, want) = run_tsa(&c, false);
        let e = rel_error(&got, &want);
        eprintln!("tsa {s:?}: rel error {e:e}");
        assert_close(&format!("tsa {s:?}"), &got, &want, 1e-4);
        let (got, want) = run_tsa(&c, true);
        assert_close(&format!("tsa {s:?} same value in both slots"), &got, &want, 1e-4);
    }
}

#[test]
fn tsa_full_head_layout_100x100() {
    let s = DeformShape { n: 611, heads: 8, head_dim: 32, h: 100, w: 100 };
    let c = random_tsa(20, s, 0.0, 1.0);
    let (got, want) = run_tsa(&c, false);
    eprintln!("tsa {s:?}: rel error {:e}", rel_error(&got, &want));
    assert_close("tsa 8x32 100x100", &got, &want, 1e-4);
}

/// Special pixel positions along one axis of a map of size `size` (exact in f32 for size 16/8).
fn border_px(size: f32) -> Vec<f32> {
    vec![
        -1.0,
        -0.999,
        -0.5,
        0.0,
        0.25,
        size - 1.0,
        size - 0.75,
        size - 0.5,
        size - 0.001,
        size,
        size + 0.5,
        -1.5,
        1e7,
        -1e7,
    ]
}

#[test]
fn tsa_points_on_borders_and_far_outside() {
    // W = 16, H = 8 (powers of two): lx = (px + 0.5) / W is exact, so the kernel sees exactly
    // px = -1, 0, W - 1, W - 0.5, W, ... Reference points are 0 and the offsets carry the position
    // (loc = 0 + off / W, off = px + 0.5).
    let (h, w) = (8usize, 16usize);
    let xs = border_px(w as f32);
    let ys = border_px(h as f32);
    let heads = 2;
    let mut pairs = Vec::new();
    for &x in &xs {
        for &y in &ys {
            pairs.push((x, y));
        }
    }
    // Each query's 2 heads × 8 points take 16 consecutive pairs.
    let per_q = heads * 8;
    let n = pairs.len().div_ceil(per_q) + 1;
    let s = DeformShape { n, heads, head_dim: 8, h, w };
    let mut rng = Rng::new(31);
    let row = heads * ROW_PER_HEAD;
    let mut offlog = vec![0f32; n * row];
    for q in 0..n {
        for hd in 0..heads {
            for k in 0..8 {
                let idx = (q * per_q + hd * 8 + k) % pairs.len();
                let (px, py) = pairs[idx];
                offlog[q * row + 16 * hd + 2 * k] = px + 0.5;
                offlog[q * row + 16 * hd + 2 * k + 1] = py + 0.5;
                offlog[q * row + heads * 16 + 8 * hd + k] = rng.uniform(-2.0, 2.0);
            }
        }
    }
    let refs = vec![0f32; 2 * n * 2];
    let c = TsaCase {
        s,
        offlog,
        refs,
        v0: rng.vec(h * w * s.channels(), -1.0, 1.0),
        v1: rng.vec(h * w * s.channels(), -1.0, 1.0),
    };
    let (got, want) = run_tsa(&c, false);
    eprintln!("tsa borders: rel error {:e}", rel_error(&got, &want));
    assert_close("tsa border points", &got, &want, 1e-4);

    // Huge reference points alone (every point far outside): exact zeros.
    let mut c2 = c;
    for (i, r) in c2.refs.iter_mut().enumerate() {
        *r = if i % 3 == 0 { 1e7 } else { -1e7 };
    }
    let (got, _) = run_tsa(&c2, false);
    assert!(got.iter().all(|&v| v == 0.0), "points at |loc| = 1e7 must sample zeros");
}

struct ScaCase {
    s: DeformShape,
    cams: usize,
    offlog: Vec<f32>,
    refs: Vec<f32>,
    hit: Vec<f32>,
    count: Vec<f32>,
    value: Vec<f32>,
}

fn run_sca(c: &ScaCase) -> (Vec<f32>, Vec<f32>) {
    let gpu = gpu();
    let s = c.s;
    let mut g = Graph::new(&gpu.ctx);
    let off = g.input("offlog", &[s.n, s.heads * ROW_PER_HEAD], DType::F32);
    let refs = g.input("refs", &[c.cams, s.n, 4, 2], DType::F32);
    let hit = g.input("hit", &[c.cams, s.n], DType::F32);
    let count = g.input("count", &[s.n], DType::F32);
    let value = g.input("value", &[c.cams, s.h * s.w, s.channels()], DType::F32);
    let out = deformable_sca(&mut g, "out", off, refs, hit, count, value, c.cams, s.heads, (s.h, s.w)).unwrap();
    g.mark_output(out).unwrap();
    let inputs: Vec<(&str, &[f32])> =
        vec![("offlog", &c.offlog), ("refs", &c.refs), ("hit", &c.hit), ("count", &c.count), ("value", &c.value)];
    let (_, o) = run(g, &inputs);
    let want = deformable_sca_reference(&c.offlog, &c.refs, &c.hit, &c.count, &c.value, c.cams, s);
    (o.tensors["out"].clone(), want)
}

fn random_sca(seed: u64, cams: usize, s: DeformShape, p_hit: f32, huge: bool) -> ScaCase {
    let mut rng = Rng::new(seed);
    let mut offlog = rng.vec(s.n * s.heads * ROW_PER_HEAD, -4.0, 4.0);
    for q in 0..s.n {
        for k in 0..s.heads * 8 {
            offlog[q * s.heads * ROW_PER_HEAD + s.heads * 16 + k] *= 2.0;
        }
    }
    let mut refs = rng.vec(cams * s.n * 8, -0.3, 1.3);
    if huge {
        // About one anchor in five behind the camera: |loc| ~ 1e7, any sign.
        for r in refs.iter_mut() {
            let u = rng.uniform(0.0, 1.0);
            if u < 0.1 {
                *r = 1.3e7;
            } else if u < 0.2 {
                *r = -0.9e7;
            }
        }
    }
    let mut hit: Vec<f32> = (0..cams * s.n).map(|_| if rng.uniform(0.0, 1.0) < p_hit { 1.0 } else { 0.0 }).collect();
    // Every 7th query is hit by no camera at all.
    for q in (0..s.n).step_by(7) {
        for c in 0..cams {
            hit[c * s.n + q] = 0.0;
        }
    }
    let count: Vec<f32> = (0..s.n).map(|q| (0..cams).map(|c| hit[c * s.n + q]).sum::<f32>().max(1.0)).collect();
    ScaCase { s, cams, offlog, refs, hit, count, value: rng.vec(cams * s.h * s.w * s.channels(), -1.0, 1.0) }
}

fn assert_unhit_zero(c: &ScaCase, got: &[f32]) {
    let ch = c.s.channels();
    for q in 0..c.s.n {
        if (0..c.cams).all(|cam| c.hit[cam * c.s.n + q] == 0.0) {
            assert!(got[q * ch..(q + 1) * ch].iter().all(|&v| v == 0.0), "query {q} hit by no camera must be 0");
        }
    }
}

#[test]
fn sca_random_awkward_sizes() {
    for (i, &(cams, n, heads, dh, h, w)) in
        [(1, 1, 1, 4, 1, 1), (3, 29, 2, 12, 5, 9), (6, 200, 8, 32, 12, 20), (2, 77, 5, 8, 17, 3)].iter().enumerate()
    {
        let s = DeformShape { n, heads, head_dim: dh, h, w };
        let c = random_sca(40 + i as u64, cams, s, 0.45, false);
        let (got, want) = run_sca(&c);
        eprintln!("sca cams={cams} {s:?}: rel error {:e}", rel_error(&got, &want));
        assert_close(&format!("sca cams={cams} {s:?}"), &got, &want, 1e-4);
        assert_unhit_zero(&c, &got);
    }
}

#[test]
fn sca_huge_coordinates_and_unhit_queries() {
    let s = DeformShape { n: 301, heads: 8, head_dim: 32, h: 12, w: 20 };
    let c = random_sca(50, 6, s, 0.3, true);
    let (got, want) = run_sca(&c);
    eprintln!("sca huge: rel error {:e}", rel_error(&got, &want));
    assert_close("sca with |loc| ~ 1e7 anchors", &got, &want, 1e-4);
    assert_unhit_zero(&c, &got);

    // No camera hits any query: all slots are exactly 0.
    let mut c0 = random_sca(51, 6, s, 0.0, false);
    c0.hit.iter_mut().for_each(|v| *v = 0.0);
    c0.count.iter_mut().for_each(|v| *v = 1.0);
    let (got, _) = run_sca(&c0);
    assert!(got.iter().all(|&v| v == 0.0), "all-masked queries must give zero slots");
}

#[test]
fn sca_points_on_borders() {
    // W = 16, H = 8: reference point = 0, offsets put the points exactly on px = -1, 0, W-1, ...
    // (loc = 0 + off / W with off = px + 0.5, exact). All 4 anchors read the same refs.
    let (h, w) = (8usize, 16usize);
    let xs = border_px(w as f32);
    let ys = border_px(h as f32);
    let mut pairs = Vec::new();
    for &x in &xs {
        for &y in &ys {
            pairs.push((x, y));
        }
    }
    let (heads, cams) = (3usize, 2usize);
    let per_q = heads * 8;
    let n = pairs.len().div_ceil(per_q) + 1;
    let s = DeformShape { n, heads, head_dim: 4, h, w };
    let mut rng = Rng::new(61);
    let row = heads * ROW_PER_HEAD;
    let mut offlog = vec![0f32; n * row];
    for q in 0..n {
        for hd in 0..heads {
            for k in 0..8 {
                let (px, py) = pairs[(q * per_q + hd * 8 + k) % pairs.len()];
                offlog[q * row + 16 * hd + 2 * k] = px + 0.5;
                offlog[q * row + 16 * hd + 2 * k + 1] = py + 0.5;
                offlog[q * row + heads * 16 + 8 * hd + k] = rng.uniform(-2.0, 2.0);
            }
        }
    }
    let hit = vec![1f32; cams * n];
    let count = vec![2f32; n];
    let c = ScaCase {
        s,
        cams,
        offlog,
        refs: vec![0f32; cams * n * 8],
        hit,
        count,
        value: rng.vec(cams * h * w * s.channels(), -1.0, 1.0),
    };
    let (got, want) = run_sca(&c);
    eprintln!("sca borders: rel error {:e}", rel_error(&got, &want));
    assert_close("sca border points", &got, &want, 1e-4);
}

#[test]
fn shape_errors_are_reported() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let off = g.input("offlog", &[10, 8 * ROW_PER_HEAD], DType::F32);
    let refs = g.input("refs", &[2, 10, 2], DType::F32);
    let v = g.input("v", &[7 * 9, 256], DType::F32);
    // 6x9 map does not match 7*9 rows.
    assert!(deformable_tsa(&mut g, "bad", off, refs, v, v, 8, (6, 9)).is_err());
    // Wrong head count for the offlog row.
    assert!(deformable_tsa(&mut g, "bad", off, refs, v, v, 4, (7, 9)).is_err());
    assert!(deformable_tsa(&mut g, "ok", off, refs, v, v, 8, (7, 9)).is_ok());
}
