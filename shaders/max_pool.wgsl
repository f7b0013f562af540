// Max-pool over an NHWC map: y[n, oy, ox, c] = max over the WIN x WIN window at
// (oy * STRIDE - PAD, ox * STRIDE - PAD) of x[n, iy, ix, c]. Padding acts as -inf (out-of-range
// taps are skipped, as in PyTorch). One invocation per output element, 1-D grid spread over x/y
// (index = (wg.y * num_workgroups.x + wg.x) * WG + lid.x). A 1 x 1 window without padding is the
// strided subsample x[n, oy * STRIDE, ox * STRIDE, c], copied as it is (NaN and -0.0 too, which a
// max with -inf need not keep): pool.rs `subsample`.
//
// Header constants: WIN, STRIDE, PAD, VEC4. Header alias X_T: the element type of input and output
// (f32 or f16; the max is exact in either). VEC4 (C % 4 == 0): one invocation per output pixel and
// channel quad, every access a vec4 (a quarter of the buffer accesses, each a loop over the SIMD
// lanes on a CPU rasteriser); `total` and `c` then count quads.

struct Params {
    total: u32,
    c: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//!if VEC4
@group(0) @binding(1) var<storage, read> x: array<vec4<X_T>>;
@group(0) @binding(2) var<storage, read_write> y: array<vec4<X_T>>;
alias V = vec4<f32>;
alias Y = vec4<X_T>;
//!else
@group(0) @binding(1) var<storage, read> x: array<X_T>;
@group(0) @binding(2) var<storage, read_write> y: array<X_T>;
alias V = f32;
alias Y = X_T;
//!endif

const WG: u32 = 64u;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = (wg.y * nwg.x + wg.x) * WG + lid.x;
    if (idx >= p.total) {
        return;
    }
    let c = idx % p.c;
    let t = idx / p.c;
    let ox = t % p.wo;
    let t2 = t / p.wo;
    let oy = t2 % p.ho;
    let img = t2 / p.ho;
    let base = img * p.h * p.w * p.c + c;
    if (WIN == 1u && PAD == 0) {
        y[idx] = x[base + (oy * STRIDE * p.w + ox * STRIDE) * p.c];
        return;
    }
    let iy0 = i32(oy * STRIDE) - PAD;
    let ix0 = i32(ox * STRIDE) - PAD;
    var m = V(bitcast<f32>(0xff800000u)); // -inf
    for (var ky = 0; ky < i32(WIN); ky++) {
        let iy = iy0 + ky;
        if (u32(iy) >= p.h) {
            continue;
        }
        for (var kx = 0; kx < i32(WIN); kx++) {
            let ix = ix0 + kx;
            if (u32(ix) < p.w) {
                m = max(m, V(x[base + (u32(iy) * p.w + u32(ix)) * p.c]));
            }
        }
    }
    y[idx] = Y(m);
}
