//! The engine can be shared between threads and a session moved to another thread (issue 9 asks
//! for this; checked at compile time, so it costs no GPU work).

use ssr_gpu::engine::{Engine, Session};

fn assert_send_sync<T: Send + Sync>() {}
fn assert_send<T: Send>() {}

#[test]
fn engine_is_send_and_sync_and_sessions_are_send() {
    assert_send_sync::<Engine>();
    assert_send::<Session>();
}

mod common;

/// Two threads, each with its own plan on the shared context and registry (as sessions share an
/// engine), run different inputs many times; every result must equal the single-threaded one bit
/// for bit. Small graphs, so that many interleavings are cheap.
#[test]
fn plans_on_two_threads_match_single_threaded_bit_for_bit() {
    use ssr_gpu::kernels::matmul::{linear, Activation};
    use ssr_gpu::kernels::Graph;
    use ssr_gpu::tensor::DType;
    let gpu = common::gpu();
    let (m, k, n) = (77, 129, 65);
    let build = || {
        let mut g = Graph::new(&gpu.ctx);
        let x = g.input("x", &[m, k], DType::F32);
        let w = g.input("w", &[n, k], DType::F32);
        let y = linear(&mut g, "y", x, w, None, Activation::Gelu).unwrap();
        let z = ssr_gpu::kernels::softmax::softmax(&mut g, "z", y, 0.5).unwrap();
        g.mark_output(z).unwrap();
        g.compile(&gpu.ctx, &gpu.registry).unwrap()
    };
    let inputs: Vec<(Vec<f32>, Vec<f32>)> = (0..2)
        .map(|t| {
            let mut r = common::Rng::new(40 + t);
            (r.vec(m * k, -1.0, 1.0), r.vec(n * k, -0.2, 0.2))
        })
        .collect();
    let single: Vec<Vec<f32>> = inputs
        .iter()
        .map(|(x, w)| build().run(&gpu.ctx, &[("x", x), ("w", w)]).unwrap().tensors.remove("z").unwrap())
        .collect();
    std::thread::scope(|s| {
        for (t, (x, w)) in inputs.iter().enumerate() {
            let want = &single[t];
            let plan = build();
            s.spawn(move || {
                for i in 0..25 {
                    let got = plan.run(&gpu.ctx, &[("x", x), ("w", w)]).unwrap().tensors.remove("z").unwrap();
                    assert!(got.iter().all(|v| v.is_finite()), "thread {t} run {i}: non-finite output");
                    assert!(got == *want, "thread {t} run {i}: differs from the single-threaded result");
                }
            });
        }
    });
}
