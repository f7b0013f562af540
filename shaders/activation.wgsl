// Activation functions shared by kernels with fused epilogues (included via `//!include activation`).
// ACT: 0 = identity, 1 = ReLU, 2 = exact (erf) GELU, 3 = sigmoid.

// erf with absolute error below 1.2e-7 (Numerical Recipes' erfc Chebyshev fit), odd-symmetric.
// WGSL has no erf builtin, and the tanh form of GELU deviates by a few 1e-4 (ssr-head.md §9.9).
fn erf_f32(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277))))))));
    let r = 1.0 - t * exp(poly);
    return select(-r, r, x >= 0.0);
}

fn activate(v: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(v, 0.0); }
        case 2u: { return 0.5 * v * (1.0 + erf_f32(v * 0.70710678118654752)); }
        case 3u: { return 1.0 / (1.0 + exp(-v)); }
        default: { return v; }
    }
}
