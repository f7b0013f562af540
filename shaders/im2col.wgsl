// The patch matrix of a convolution: y[m, k] = x at output pixel m's tap k, zero outside the map
// and for k >= K, with M = N * HO * WO (row-major n, oy, ox) and k = (ky * KW + kx) * C_in + ci for
// k < K = KH * KW * C_in: the implicit GEMM's A (conv2d.wgsl) written out, so that a plain GEMM of
// y [M, KP] with the weight [C_out, KP] is the conv, the same products in the same k order.
// KP (a multiple of 4) may exceed K: the columns past K are zeros, and a GEMM over them adds only
// zero products. The values are copied as they are (no conversion, NaN and -0.0 kept).
//
// One invocation per quad of k, 1-D grid spread over x/y (index = (wg.y * num_workgroups.x + wg.x)
// * WG + lid.x); y is stored as vec4. KH is implied by K; KW, STRIDE and PAD are parameters, so
// one variant serves every window. The rows are those of images img0, img0 + 1, ... of x (a patch
// matrix over a storage binding is made in parts).
//
// Header constant VEC4_X: an NHWC input with C_in % 4 == 0, read by channel quads (a quad of k is
// 4 channels of one tap); otherwise each k is read on its own, from NHWC or, with p.nchw = 1, NCHW
// (the camera images of the stem, a run-time switch). Header alias X_T: the element type of x and
// y (f32 or f16).

struct Params {
    // Invocations: M * KP / 4.
    total: u32,
    // KP / 4.
    kq: u32,
    k: u32,
    cin: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    kw: u32,
    stride: u32,
    pad: i32,
    img0: u32,
    nchw: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//!if VEC4_X
@group(0) @binding(1) var<storage, read> x: array<vec4<X_T>>;
//!else
@group(0) @binding(1) var<storage, read> x: array<X_T>;
//!endif
@group(0) @binding(2) var<storage, read_write> y: array<vec4<X_T>>;

const WG: u32 = 64u;

//!if VEC4_X
// Channels ci..ci+3 of tap (iy, ix) of image img, or zeros outside the map.
fn quad(img: u32, iy: i32, ix: i32, ci: u32) -> vec4<X_T> {
    if (u32(iy) >= p.h || u32(ix) >= p.w) {
        return vec4<X_T>();
    }
    return x[((img * p.h + u32(iy)) * p.w + u32(ix)) * (p.cin / 4u) + ci / 4u];
}
//!else
// Element k of output pixel (img, iy0 + ky, ix0 + kx), or zero outside the map or past K.
fn tap(img: u32, iy0: i32, ix0: i32, k: u32) -> X_T {
    if (k >= p.k) {
        return X_T();
    }
    let t = k / p.cin;
    let ci = k % p.cin;
    let iy = iy0 + i32(t / p.kw);
    let ix = ix0 + i32(t % p.kw);
    if (u32(iy) >= p.h || u32(ix) >= p.w) {
        return X_T();
    }
    if (p.nchw != 0u) {
        return x[((img * p.cin + ci) * p.h + u32(iy)) * p.w + u32(ix)];
    }
    return x[((img * p.h + u32(iy)) * p.w + u32(ix)) * p.cin + ci];
}
//!endif

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = (wg.y * nwg.x + wg.x) * WG + lid.x;
    if (idx >= p.total) {
        return;
    }
    let k0 = (idx % p.kq) * 4u;
    let row = idx / p.kq;
    let ox = row % p.wo;
    let t = row / p.wo;
    let oy = t % p.ho;
    let img = p.img0 + t / p.ho;
    let iy0 = i32(oy * p.stride) - p.pad;
    let ix0 = i32(ox * p.stride) - p.pad;
//!if VEC4_X
    if (k0 >= p.k) {
        y[idx] = vec4<X_T>();
        return;
    }
    let tp = k0 / p.cin;
    y[idx] = quad(img, iy0 + i32(tp / p.kw), ix0 + i32(tp % p.kw), k0 % p.cin);
//!else
    y[idx] = vec4<X_T>(tap(img, iy0, ix0, k0), tap(img, iy0, ix0, k0 + 1u), tap(img, iy0, ix0, k0 + 2u),
                       tap(img, iy0, ix0, k0 + 3u));
//!endif
}
