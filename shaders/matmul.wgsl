// Tiled matrix multiply with a fused epilogue:
//   C[b] = act(A[b] · op(B[b]) + bias) + residual[b]
//   (with EPI_RESIDUAL_BEFORE_ACT: act(A[b] · op(B[b]) + bias + residual[b]), the conv epilogue of
//   a 1×1 convolution run as a GEMM). Bias, a ReLU and the residual's place are switched by the
//   EPI_* bits of Params.epilogue (block_bias.wgsl); ACT is the variant's other activation.
// A: [M, K] row-major. B: [K, N] (B_TRANSPOSED = false) or [N, K] (true: nn.Linear weights as
// stored). bias: [N]. residual and C: [M, N]. Batches along workgroup z with element strides.
//
// Each invocation computes a TM x TN block; the workgroup a BM x BN tile, stepping K by BK through
// workgroup memory. The header supplies BM, BN, BK, TM, TN, B_TRANSPOSED, HAS_RESIDUAL, ACT,
// VEC4_OUT (N % 4 == 0: C and the residual stored as vec4), VEC4_A / VEC4_B (K % 4 == 0, B as
// [N, K] for VEC4_B: the tile loads read 4 consecutive k of one row as one vec4), and the storage
// element types A_T, B_T, R_T (residual), C_T as aliases (f32 or f16). Loads convert to f32: tiles,
// accumulation and epilogue are f32 whatever the storage. Bias is f32.
// Big per-invocation blocks suit CPU rasterisers (one invocation = one SIMD lane); GPUs get
// smaller blocks and more invocations. Any M, N, K: tiles are zero-filled past the edges and the
// epilogue stores only in-range elements.

//!include activation
//!include block_bias
//!include tile_quads

struct Params {
    m: u32,
    n: u32,
    k: u32,
    stride_a: u32,
    stride_b: u32,
    stride_c: u32,
    // EPI_* bits (block_bias.wgsl): bias, a ReLU, the residual (in a HAS_RESIDUAL variant) and
    // whether it joins before the activation.
    epilogue: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//!if VEC4_A
@group(0) @binding(1) var<storage, read> a: array<vec4<A_T>>;
//!else
@group(0) @binding(1) var<storage, read> a: array<A_T>;
//!endif
//!if VEC4_B
@group(0) @binding(2) var<storage, read> b: array<vec4<B_T>>;
//!else
@group(0) @binding(2) var<storage, read> b: array<B_T>;
//!endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;
//!if VEC4_OUT
// N % 4 == 0: C and the residual as vec4 elements, one store per 4 columns (every per-lane buffer
// access is a loop over the SIMD lanes on a CPU rasteriser; on GPUs, wider transactions).
@group(0) @binding(4) var<storage, read> residual: array<vec4<R_T>>;
@group(0) @binding(5) var<storage, read_write> c: array<vec4<C_T>>;
//!else
@group(0) @binding(4) var<storage, read> residual: array<R_T>;
@group(0) @binding(5) var<storage, read_write> c: array<C_T>;
//!endif

const WG_X: u32 = BN / TN;
const WG_Y: u32 = BM / TM;
const THREADS: u32 = WG_X * WG_Y;
const TN4: u32 = TN / 4u;

var<workgroup> a_tile: array<vec4<f32>, BK * BM / 4u>; // [k][m / 4]
var<workgroup> b_tile: array<vec4<f32>, BK * BN / 4u>; // [k][n / 4]

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let tid = lid.y * WG_X + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    let a_base = wg.z * p.stride_a;
    let b_base = wg.z * p.stride_b;
    let c_base = wg.z * p.stride_c;

    // The TM x TN register block as named vec4 accumulators acc_<row>_<col4> (generated).
    //!gen acc_decl

    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // load_a_elem(tid + l * THREADS, ..) for l < BM·BK / THREADS, then load_b_elem likewise
        // for l < BN·BK / THREADS, as straight-line calls (generated): lavapipe ends every loop of
        // a shader invocation after 65 535 iterations in all (its loop limiter), so loops nested
        // in the K loop silently cut long reductions short (docs/perf.md). The K loop is the only
        // loop but for the row loop of the stores on CPU adapters (at most TM iterations).
        //!gen tile_loads
        workgroupBarrier();

        // acc_i_j += Σ_k a_tile[k][i] · b_tile[k][j] over the BK values of k, unrolled (generated).
        //!gen acc_step
        workgroupBarrier();
    }

    let r0 = row0 + lid.y * TM;
    let c0 = col0 + lid.x * TN;
    // store4(c_base, r0 + i, c0 + 4j, acc_i_j) for every block element (generated: a loop over
    // the rows on CPU adapters, else straight-line; matmul.rs stores_in_row_loop).
    //!gen acc_store
}

//!if VEC4_A
// Quad e of the A tile (row e / (BK/4), k 4·(e % (BK/4)) .. +3) from global memory, as one vec4
// (K % 4 == 0: the quad is all in range or all past K); scattered into the 4 k rows of a_tile.
fn load_a_elem(e: u32, row0: u32, k0: u32, a_base: u32) {
    let r = e / (BK / 4u);
    let kk = 4u * (e % (BK / 4u));
    let gr = row0 + r;
    let gk = k0 + kk;
    var v = vec4<f32>(0.0);
    if (gr < p.m && gk < p.k) {
        v = vec4<f32>(a[(a_base + gr * p.k + gk) / 4u]);
    }
    set_a_quad(kk * BM + r, v);
}
//!else
// Element e of the A tile (row e / BK, k e % BK) from global memory; zero past M or K.
fn load_a_elem(e: u32, row0: u32, k0: u32, a_base: u32) {
    let r = e / BK;
    let kk = e % BK;
    let gr = row0 + r;
    let gk = k0 + kk;
    var v = 0.0;
    if (gr < p.m && gk < p.k) {
        v = f32(a[a_base + gr * p.k + gk]);
    }
    let ia = kk * BM + r;
    a_tile[ia / 4u][ia % 4u] = v;
}
//!endif

//!if VEC4_B
// Quad e of the B tile of B [N, K] (column e / (BK/4), k 4·(e % (BK/4)) .. +3), as one vec4.
fn load_b_elem(e: u32, col0: u32, k0: u32, b_base: u32) {
    let nn = e / (BK / 4u);
    let kk = 4u * (e % (BK / 4u));
    let gn = col0 + nn;
    let gk = k0 + kk;
    var v = vec4<f32>(0.0);
    if (gn < p.n && gk < p.k) {
        v = vec4<f32>(b[(b_base + gn * p.k + gk) / 4u]);
    }
    set_b_quad(kk * BN + nn, v);
}
//!else
// Element e of the B tile; zero past N or K.
fn load_b_elem(e: u32, col0: u32, k0: u32, b_base: u32) {
    var kk: u32;
    var nn: u32;
    if (B_TRANSPOSED) {
        nn = e / BK;
        kk = e % BK;
    } else {
        kk = e / BN;
        nn = e % BN;
    }
    let gn = col0 + nn;
    let gk = k0 + kk;
    var v = 0.0;
    if (gn < p.n && gk < p.k) {
        if (B_TRANSPOSED) {
            v = f32(b[b_base + gn * p.k + gk]);
        } else {
            v = f32(b[b_base + gk * p.n + gn]);
        }
    }
    let idx = kk * BN + nn;
    b_tile[idx / 4u][idx % 4u] = v;
}
//!endif

//!if VEC4_OUT
// Epilogue of 4 output columns col..col+3 (col % 4 == 0, so all four are in range or none).
fn store4(base: u32, r: u32, col: u32, x: vec4<f32>, b: vec4<f32>) {
    if (r < p.m && col < p.n) {
        let v0 = select(x, x + b, epi(EPI_BIAS));
        let o = (base + r * p.n + col) / 4u;
        let with_res = residual_on();
        let before = with_res && epi(EPI_RESIDUAL_BEFORE_ACT);
        var res = vec4<f32>(0.0);
        if (with_res) {
            res = vec4<f32>(residual[o]);
        }
        var v = select(v0, v0 + res, before);
        v = vec4<f32>(activate(v.x, ACT), activate(v.y, ACT), activate(v.z, ACT), activate(v.w, ACT));
        v = select(v, max(v, vec4<f32>(0.0)), epi(EPI_RELU));
        v = select(v, v + res, with_res && !before);
        c[o] = vec4<C_T>(v);
    }
}
//!else
// Epilogue of one output element: bias, activation, residual, bounds.
fn store1(base: u32, r: u32, col: u32, x: f32, b: f32) {
    if (r < p.m && col < p.n) {
        let v0 = select(x, x + b, epi(EPI_BIAS));
        let o = base + r * p.n + col;
        let with_res = residual_on();
        let before = with_res && epi(EPI_RESIDUAL_BEFORE_ACT);
        var res = 0.0;
        if (with_res) {
            res = f32(residual[o]);
        }
        var v = select(v0, v0 + res, before);
        v = activate(v, ACT);
        v = select(v, max(v, 0.0), epi(EPI_RELU));
        v = select(v, v + res, with_res && !before);
        c[o] = C_T(v);
    }
}

fn store4(base: u32, r: u32, col: u32, v: vec4<f32>, b: vec4<f32>) {
    store1(base, r, col, v.x, b.x);
    store1(base, r, col + 1u, v.y, b.y);
    store1(base, r, col + 2u, v.z, b.z);
    store1(base, r, col + 3u, v.w, b.w);
}
//!endif
