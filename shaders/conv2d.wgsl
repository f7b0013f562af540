// 2-D convolution as an implicit GEMM with a fused epilogue:
//   y[m, co] = act(sum_k A[m, k] * W[co, k] + bias[co] + residual[m, co])
// M = N * HO * WO (output pixels, row-major n, oy, ox), K = KH * KW * C_in with C_in fastest
// (k = (ky * KW + kx) * C_in + ci), N = C_out. W is [C_out, KH, KW, C_in] row-major (re-laid out
// from PyTorch's [C_out, C_in, KH, KW] at load). A is never materialised: the tile loader computes
// the input address of each (m, k) on the fly (zero padding = out-of-range taps read as 0).
//
// Layouts: the input is NHWC ([N, H, W, C_in] = [M_in, C_in]) or, with INPUT_NCHW, NCHW (the stem
// reads the camera images as delivered). The output (and residual) is NHWC ([M, C_out]) or, with
// OUTPUT_NCHW, NCHW (the FPN writes img_feats in the spec's layout directly).
// NOTE: unlike matmul.wgsl's default, the residual is added BEFORE the activation (ResNet:
// out = ReLU(bn3(conv3(x)) + shortcut)).
//
// Header constants: BM, BN, BK, TM, TN (tiles as in matmul.wgsl), KH, KW, STRIDE, PAD,
// INPUT_NCHW, OUTPUT_NCHW, HAS_BIAS, HAS_RESIDUAL, ACT (KH, KW, STRIDE: u32; PAD: i32).
// Requires THREADS % BK == 0, so that each invocation loads one fixed k column of the A tile and
// the output pixels of its A rows can be decomposed once, outside the K loop.

//!include activation

struct Params {
    m: u32,
    n: u32,
    k: u32,
    cin: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    // This dispatch sums k in [k_begin, k_end) (a K split: see conv2d.rs).
    k_begin: u32,
    k_end: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

const WG_X: u32 = BN / TN;
const WG_Y: u32 = BM / TM;
const THREADS: u32 = WG_X * WG_Y;
const TN4: u32 = TN / 4u;
const A_LOADS: u32 = (BM * BK) / THREADS;
const B_LOADS: u32 = (BN * BK) / THREADS;
// Rows of the A tile between two loads of one invocation.
const A_ROW_STEP: u32 = THREADS / BK;

var<workgroup> a_tile: array<f32, BK * BM>;            // [k][m]
var<workgroup> b_tile: array<vec4<f32>, BK * BN / 4u>; // [k][n / 4]

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let tid = lid.y * WG_X + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    let hw = p.h * p.w;
    let howo = p.ho * p.wo;

    // This invocation loads A-tile column kk_a, rows r_a + l * A_ROW_STEP. The output pixel of each
    // of those rows is fixed over the K loop: decompose it once.
    let kk_a = tid % BK;
    let r_a = tid / BK;
    var rbase: array<u32, A_LOADS>;
    var riy: array<i32, A_LOADS>;
    var rix: array<i32, A_LOADS>;
    for (var l = 0u; l < A_LOADS; l++) {
        let gr = row0 + r_a + l * A_ROW_STEP;
        let img = gr / howo;
        let pix = gr % howo;
        rbase[l] = img * hw * p.cin;
        riy[l] = i32((pix / p.wo) * STRIDE) - PAD;
        rix[l] = i32((pix % p.wo) * STRIDE) - PAD;
        if (gr >= p.m) {
            riy[l] = -1000000; // every tap out of range: the row loads zeros
        }
    }

    var acc: array<vec4<f32>, TM * TN4>;
    for (var i = 0u; i < TM * TN4; i++) {
        acc[i] = vec4<f32>(0.0);
    }

    for (var k0 = p.k_begin; k0 < p.k_end; k0 += BK) {
        // im2col for column gk of A: tap (ky, kx), channel ci.
        let gk = k0 + kk_a;
        let ci = gk % p.cin;
        let tap = gk / p.cin;
        let kx = i32(tap % KW);
        var ky = i32(tap / KW);
        if (gk >= p.k_end) {
            ky = -1000000; // past this K range: zeros
        }
        for (var l = 0u; l < A_LOADS; l++) {
            let iy = riy[l] + ky;
            let ix = rix[l] + kx;
            var v = 0.0;
            // Negative coordinates wrap to huge u32 values and fail the bound test.
            if (u32(iy) < p.h && u32(ix) < p.w) {
                let pixoff = u32(iy) * p.w + u32(ix);
                if (INPUT_NCHW) {
                    v = x[rbase[l] + ci * hw + pixoff];
                } else {
                    v = x[rbase[l] + pixoff * p.cin + ci];
                }
            }
            a_tile[kk_a * BM + r_a + l * A_ROW_STEP] = v;
        }
        for (var l = 0u; l < B_LOADS; l++) {
            let e = tid + l * THREADS;
            let nn = e / BK;
            let kk = e % BK;
            let gn = col0 + nn;
            let gkb = k0 + kk;
            var v = 0.0;
            if (gn < p.n && gkb < p.k_end) {
                v = wt[gn * p.k + gkb];
            }
            let idx = kk * BN + nn;
            b_tile[idx / 4u][idx % 4u] = v;
        }
        workgroupBarrier();

        for (var kk = 0u; kk < BK; kk++) {
            var bv: array<vec4<f32>, TN4>;
            for (var j = 0u; j < TN4; j++) {
                bv[j] = b_tile[(kk * BN + lid.x * TN) / 4u + j];
            }
            for (var i = 0u; i < TM; i++) {
                let av = vec4<f32>(a_tile[kk * BM + lid.y * TM + i]);
                for (var j = 0u; j < TN4; j++) {
                    acc[i * TN4 + j] = fma(av, bv[j], acc[i * TN4 + j]);
                }
            }
        }
        workgroupBarrier();
    }

    for (var i = 0u; i < TM; i++) {
        let r = row0 + lid.y * TM + i;
        if (r >= p.m) {
            continue;
        }
        var obase = r * p.n;
        var ostride = 1u;
        if (OUTPUT_NCHW) {
            obase = (r / howo) * p.n * howo + r % howo;
            ostride = howo;
        }
        for (var j = 0u; j < TN; j++) {
            let col = col0 + lid.x * TN + j;
            if (col < p.n) {
                var v = acc[i * TN4 + j / 4u][j % 4u];
                if (HAS_BIAS) {
                    v += bias[col];
                }
                let o = obase + col * ostride;
                if (HAS_RESIDUAL) {
                    v += residual[o];
                }
                y[o] = activate(v, ACT);
            }
        }
    }
}
