// Quad tile stores shared by the register-tiled kernels (matmul, conv2d; included via
// `//!include tile_quads`). The including shader declares `a_tile` [BK][BM / 4] and `b_tile`
// [BK][BN / 4] (vec4 of f32, k-major) and the constants BM, BN.

// 4 consecutive k values of one A-tile row (idx = k · BM + m, k % 4 == 0) into their 4 k rows:
// the vec4 tile loads read a quad along k, the tiles are k-major.
fn set_a_quad(idx: u32, v: vec4<f32>) {
    let i = idx / 4u;
    let lane = idx % 4u;
    a_tile[i][lane] = v.x;
    a_tile[i + BM / 4u][lane] = v.y;
    a_tile[i + BM / 2u][lane] = v.z;
    a_tile[i + 3u * BM / 4u][lane] = v.w;
}

// The same for one B-tile column (idx = k · BN + n, k % 4 == 0).
fn set_b_quad(idx: u32, v: vec4<f32>) {
    let i = idx / 4u;
    let lane = idx % 4u;
    b_tile[i][lane] = v.x;
    b_tile[i + BN / 4u][lane] = v.y;
    b_tile[i + BN / 2u][lane] = v.z;
    b_tile[i + 3u * BN / 4u][lane] = v.w;
}
