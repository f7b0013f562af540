// Activation functions shared by kernels with fused epilogues (included via `//!include activation`).
// ACT: 0 = identity, 1 = ReLU, 2 = exact (erf) GELU, 3 = sigmoid.

// erfc(z) for z >= 0 with relative error below 1.2e-7 (Numerical Recipes' Chebyshev fit).
// WGSL has no erf builtin, and the tanh form of GELU deviates by a few 1e-4 (ssr-head.md §9.9).
fn erfc_nonneg(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277))))))));
    return t * exp(poly);
}

fn erf_f32(x: f32) -> f32 {
    let r = 1.0 - erfc_nonneg(abs(x));
    return select(-r, r, x >= 0.0);
}

// Exact GELU 0.5·v·(1 + erf(v/√2)). For v < 0 it uses 1 + erf(z) = erfc(|z|) directly, so the
// small negative tail keeps its relative precision instead of cancelling.
fn gelu(v: f32) -> f32 {
    let e = erfc_nonneg(abs(v) * 0.70710678118654752);
    return 0.5 * v * select(e, 2.0 - e, v >= 0.0);
}

fn activate(v: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(v, 0.0); }
        case 2u: { return gelu(v); }
        case 3u: { return 1.0 / (1.0 + exp(-v)); }
        default: { return v; }
    }
}
