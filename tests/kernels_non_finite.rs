//! The non-finite count (the engine's output check) against the CPU count: awkward sizes (1, odd,
//! not multiples of the workgroup or chunk), NaN/±Inf at random places including the first and
//! last element, F32 and F16 inputs, both adapter classes' workgroup sizes, several tensors per
//! check, and the counts buffer poisoned (all ones) before the run.

mod common;
use common::*;

use ssr_gpu::device::AdapterClass;
use ssr_gpu::kernels::non_finite::{count_non_finite, count_non_finite_reference};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::DType;

const SPECIALS: [f32; 3] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];

/// Random finite values with `bad` specials at random positions (and at both ends when bad >= 2).
fn data(rng: &mut Rng, n: usize, bad: usize) -> Vec<f32> {
    let mut v = rng.vec(n, -1e4, 1e4);
    for k in 0..bad {
        let i = match k {
            0 => 0,
            1 => n - 1,
            _ => (rng.next_u64() % n as u64) as usize,
        };
        v[i] = SPECIALS[(rng.next_u64() % 3) as usize];
    }
    v
}

fn check(sizes: &[usize], bad: &[usize], dtype: DType, other_class: bool, seed: u64) {
    let gpu = gpu();
    let mut rng = Rng::new(seed);
    let mut g = Graph::new(&gpu.ctx);
    if other_class {
        let t = g.target_mut();
        t.class = match t.class {
            AdapterClass::Cpu => AdapterClass::Gpu,
            AdapterClass::Gpu => AdapterClass::Cpu,
        };
    }
    let names: Vec<String> = (0..sizes.len()).map(|i| format!("x{i}")).collect();
    let values: Vec<Vec<f32>> = sizes.iter().zip(bad).map(|(&n, &b)| data(&mut rng, n, b)).collect();
    let ids: Vec<_> = sizes.iter().zip(&names).map(|(&n, name)| g.input(name, &[n], dtype)).collect();
    let counts = count_non_finite(&mut g, "check", &ids).unwrap();
    g.mark_output(counts).unwrap();
    let inputs: Vec<(&str, &[f32])> =
        names.iter().map(|s| s.as_str()).zip(values.iter().map(|v| v.as_slice())).collect();
    let (_, out) = run(g, &inputs);
    let got = &out.tensors["check"];
    for (i, v) in values.iter().enumerate() {
        // The reference counts what the GPU holds: f16 conversion turns |x| > 65504 into ±Inf.
        let held = as_stored(v, dtype);
        let want = count_non_finite_reference(&held);
        assert_eq!(
            got[i],
            want as f32,
            "{dtype:?} tensor {i} of {} elements: GPU count {} != CPU count {want}",
            v.len(),
            got[i]
        );
    }
}

#[test]
fn counts_match_cpu_f32() {
    let sizes = [1, 2, 17, 1000, 4099, 300_001, 2_560_000];
    let bad = [1, 2, 0, 5, 37, 1001, 3];
    for other in [false, true] {
        check(&sizes, &bad, DType::F32, other, 11);
    }
    // All finite: every count must be exactly zero (the poison is all ones).
    check(&[3, 12345], &[0, 0], DType::F32, false, 12);
}

#[test]
fn counts_match_cpu_f16() {
    // Odd lengths put the last element in the low half of a word whose high half is padding.
    let sizes = [1, 3, 1001, 65_537];
    let bad = [1, 2, 9, 100];
    for other in [false, true] {
        check(&sizes, &bad, DType::F16, other, 21);
    }
}

#[test]
fn every_element_non_finite() {
    let gpu = gpu();
    let n = 70_001;
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("x", &[n], DType::F32);
    let c = count_non_finite(&mut g, "c", &[x]).unwrap();
    g.mark_output(c).unwrap();
    let v = vec![f32::NAN; n];
    let (_, out) = run(g, &[("x", &v)]);
    assert_eq!(out.tensors["c"], vec![n as f32]);
}

#[test]
fn bad_arguments_are_graph_errors() {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    assert!(matches!(count_non_finite(&mut g, "c", &[]), Err(ssr_gpu::Error::Graph(m)) if m.contains("no tensors")));
    let u = g.input("u", &[4], DType::U32);
    assert!(matches!(count_non_finite(&mut g, "c", &[u]), Err(ssr_gpu::Error::Graph(m)) if m.contains("'u'")));
}
