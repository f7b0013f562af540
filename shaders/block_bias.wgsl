// The epilogue switches and the bias of a register block's columns, shared by the register-tiled
// kernels (matmul, conv2d; included via `//!include block_bias`). The including shader supplies
// `p.n` (the number of columns), `p.epilogue` (EPI_* bits) and the `bias` binding.
//
// Bias, a ReLU and the residual's place are uniform switches, not variant constants, so that one
// pipeline serves all those epilogues of a tile shape: each variant of the big CPU register tiles
// costs seconds of LLVM JIT at its first dispatch on lavapipe (docs/perf.md, session 11). Where a
// switch is off the value is kept (a select, not an add of 0: -0.0 stays -0.0), so results are
// bit-identical to the former per-epilogue variants.
//
// The residual is both: HAS_RESIDUAL (a constant) says whether the variant has the code to read
// one, and EPI_RESIDUAL whether this dispatch adds it. On CPU adapters every register-tiled
// variant has the code and stores its block in a loop over rows, where the switch costs one
// branch per column quad, so a cold start on lavapipe compiles one pipeline per tile shape
// instead of two (matmul.rs `residual_variant`). Elsewhere the stores are straight-line code,
// where the switch in every unrolled store made lavapipe's JIT 2.7x slower (the 32x32 register
// tile), so there a variant without a residual has none of its code.
const EPI_RELU: u32 = 1u; // max(v, 0) after ACT
const EPI_RESIDUAL_BEFORE_ACT: u32 = 2u; // the residual joins before the activation, not after
const EPI_BIAS: u32 = 4u;
const EPI_RESIDUAL: u32 = 8u; // the residual binding is added (in a HAS_RESIDUAL variant)

fn epi(bit: u32) -> bool {
    return (p.epilogue & bit) != 0u;
}

// Whether this dispatch adds the residual binding.
fn residual_on() -> bool {
    return HAS_RESIDUAL && epi(EPI_RESIDUAL);
}

// Bias of columns col..col+3 (0 past N, or without a bias). The generated epilogue loads it once
// per column of the block, not once per element: on a CPU rasteriser every per-lane load is a
// loop over the SIMD lanes.
fn bias4(col: u32) -> vec4<f32> {
    if (!epi(EPI_BIAS)) {
        return vec4<f32>(0.0);
    }
    return vec4<f32>(bias_at(col), bias_at(col + 1u), bias_at(col + 2u), bias_at(col + 3u));
}

fn bias_at(col: u32) -> f32 {
    if (col < p.n) {
        return bias[col];
    }
    return 0.0;
}
