// The bias of a register block's columns, shared by the register-tiled kernels (matmul, conv2d;
// included via `//!include block_bias`). The including shader supplies HAS_BIAS, `p.n` (the number
// of columns) and the `bias` binding.

// Bias of columns col..col+3 (0 past N, or without a bias). The generated epilogue loads it once
// per column of the block, not once per element: on a CPU rasteriser every per-lane load is a
// loop over the SIMD lanes.
fn bias4(col: u32) -> vec4<f32> {
    if (!HAS_BIAS) {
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
