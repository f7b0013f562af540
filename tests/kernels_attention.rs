//! The fused short-sequence attention kernel against its CPU reference: sequence lengths 1, 16
//! and 18, odd head dimensions, column windows of wider buffers (fused q|k projections), and
//! NaN-poisoned outputs (every element must be written).

mod common;
use common::*;

use ssr_gpu::kernels::attention::{attention, attention_reference, Cols};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

/// Extract columns `col .. col + e` of a row-major [rows, w] buffer.
fn window(x: &[f32], w: usize, col: usize, e: usize) -> Vec<f32> {
    x.chunks(w).flat_map(|r| r[col..col + e].to_vec()).collect()
}

/// q and k as windows of one [L, wq] buffer when `fused` (self-attention layout), v separate.
fn check(seed: u64, lq: usize, lk: usize, heads: usize, dh: usize, fused: bool) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let e = heads * dh;
    let scale = 1.0 / (dh as f32).sqrt();
    let mut g = Graph::new(&gpu.ctx);
    let (q_cols, k_cols, qbuf, kbuf, vbuf, q_ref, k_ref);
    let v_w = e + 3;
    let vv = rng.vec(lk * v_w, -2.0, 2.0);
    let v_t = g.input("v", &[lk, v_w], DType::F32);
    if fused {
        assert_eq!(lq, lk);
        let w = 2 * e + 1;
        let qk = rng.vec(lq * w, -2.0, 2.0);
        let t = g.input("qk", &[lq, w], DType::F32);
        q_cols = Cols::at(t, 1);
        k_cols = Cols::at(t, 1 + e);
        q_ref = window(&qk, w, 1, e);
        k_ref = window(&qk, w, 1 + e, e);
        qbuf = ("qk", qk);
        kbuf = None;
    } else {
        let qv = rng.vec(lq * e, -2.0, 2.0);
        let kv = rng.vec(lk * e, -2.0, 2.0);
        let tq = g.input("q", &[lq, e], DType::F32);
        let tk = g.input("k", &[lk, e], DType::F32);
        q_cols = Cols::all(tq);
        k_cols = Cols::all(tk);
        q_ref = qv.clone();
        k_ref = kv.clone();
        qbuf = ("q", qv);
        kbuf = Some(("k", kv));
    }
    vbuf = ("v", vv);
    let o = attention(&mut g, "o", q_cols, k_cols, Cols::at(v_t, 2), heads, dh, scale).unwrap();
    g.mark_output(o).unwrap();
    let mut inputs: Vec<(&str, &[f32])> = vec![(qbuf.0, &qbuf.1), (vbuf.0, &vbuf.1)];
    if let Some((n, d)) = &kbuf {
        inputs.push((n, d));
    }
    let (_, out) = run(g, &inputs);
    let v_ref = window(&vbuf.1, v_w, 2, e);
    let want = attention_reference(&q_ref, &k_ref, &v_ref, lq, lk, heads, dh, scale);
    assert_close(&format!("attention lq={lq} lk={lk} h={heads} d={dh} fused={fused}"), &out.tensors["o"], &want, 1e-4);
}

#[test]
fn sequence_lengths_1_16_18() {
    for (seed, &(lq, lk)) in (1..).zip(&[(1, 1), (16, 16), (18, 16), (1, 18), (18, 18), (16, 1), (5, 33)]) {
        check(seed, lq, lk, 8, 32, false);
    }
}

#[test]
fn odd_head_dims() {
    check(20, 16, 16, 3, 7, false);
    check(21, 18, 16, 5, 33, false);
    check(22, 1, 18, 1, 1, false);
    check(23, 7, 9, 2, 65, false);
}

#[test]
fn fused_qk_windows() {
    check(30, 16, 16, 8, 32, true);
    check(31, 18, 18, 3, 11, true);
    check(32, 1, 1, 8, 32, true);
}

/// Softmax rows must sum to one: with v = all ones every output is exactly 1 (up to rounding).
#[test]
fn weights_sum_to_one() {
    let gpu = gpu();
    let mut rng = Rng::new(40);
    let (lq, lk, h, d) = (18, 16, 8, 32);
    let mut g = Graph::new(&gpu.ctx);
    let q = g.input("q", &[lq, h * d], DType::F32);
    let k = g.input("k", &[lk, h * d], DType::F32);
    let v = g.input("v", &[lk, h * d], DType::F32);
    let o = attention(&mut g, "o", Cols::all(q), Cols::all(k), Cols::all(v), h, d, 0.5).unwrap();
    g.mark_output(o).unwrap();
    let (qv, kv) = (rng.vec(lq * h * d, -3.0, 3.0), rng.vec(lk * h * d, -3.0, 3.0));
    let ones = vec![1.0f32; lk * h * d];
    let (_, out) = run(g, &[("q", &qv), ("k", &kv), ("v", &ones)]);
    for &x in &out.tensors["o"] {
        assert!((x - 1.0).abs() < 1e-5, "{x}");
    }
}

#[test]
fn rejects_bad_shapes() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let q = g.input("q", &[4, 64], DType::F32);
    let k = g.input("k", &[5, 64], DType::F32);
    let v = g.input("v", &[6, 64], DType::F32);
    let e = attention(&mut g, "o", Cols::all(q), Cols::all(k), Cols::all(v), 2, 32, 1.0).unwrap_err();
    assert!(e.to_string().contains("rows"), "{e}");
    let e = attention(&mut g, "o", Cols::at(q, 8), Cols::all(k), Cols::all(k), 2, 32, 1.0).unwrap_err();
    assert!(e.to_string().contains("exceed"), "{e}");
}
