// Winograd F(M×M, 3×3) output transform with the conv epilogue (kernels/winograd.rs):
//   y[n, oy, ox, c] = act((Aᵀ · M_tile · A)[oy − tile_y·M, ox − tile_x·M] + bias[c] + residual)
// M (the batched GEMM's output) is [(M+2)², tiles, C_out], read as vec4 channel groups; the
// residual joins before the activation (as in conv2d.wgsl). The output (and residual) is NHWC
// (vec4 elements) or, with OUTPUT_NCHW, NCHW (scalars); output pixels past the
// map's edge (the last tiles of a row or column) are not stored. One invocation per (tile,
// channel group); straight-line generated transform (no loops, see winograd_input.wgsl).
// Header: M, WG, HAS_BIAS, HAS_RESIDUAL, ACT, OUTPUT_NCHW, storage types M_T, R_T, Y_T; the
// arithmetic is f32.

//!include activation

struct Params {
    ho: u32,
    wo: u32,
    // channel groups: C_out / 4
    c4: u32,
    cout: u32,
    tiles_h: u32,
    tiles_w: u32,
    tiles: u32,
    _pad0: u32,
}

//!include winograd_tile

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> mm: array<vec4<M_T>>;
@group(0) @binding(2) var<storage, read> bias: array<vec4<f32>>;
//!if OUTPUT_NCHW
@group(0) @binding(3) var<storage, read> residual: array<R_T>;
@group(0) @binding(4) var<storage, read_write> y: array<Y_T>;

// Element (img, pix, 4·cg + l) of an NCHW map sits at (img·C + 4·cg + l)·HW + pix.
fn load_r(img: u32, pix: u32, cg: u32) -> vec4<f32> {
    let hw = p.ho * p.wo;
    let o = (img * p.cout + 4u * cg) * hw + pix;
    return vec4<f32>(f32(residual[o]), f32(residual[o + hw]), f32(residual[o + 2u * hw]), f32(residual[o + 3u * hw]));
}

fn store_y(img: u32, pix: u32, cg: u32, v: vec4<f32>) {
    let hw = p.ho * p.wo;
    let o = (img * p.cout + 4u * cg) * hw + pix;
    y[o] = Y_T(v.x);
    y[o + hw] = Y_T(v.y);
    y[o + 2u * hw] = Y_T(v.z);
    y[o + 3u * hw] = Y_T(v.w);
}
//!else
@group(0) @binding(3) var<storage, read> residual: array<vec4<R_T>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<Y_T>>;

fn load_r(img: u32, pix: u32, cg: u32) -> vec4<f32> {
    return vec4<f32>(residual[(img * p.ho * p.wo + pix) * p.c4 + cg]);
}

fn store_y(img: u32, pix: u32, cg: u32, v: vec4<f32>) {
    y[(img * p.ho * p.wo + pix) * p.c4 + cg] = vec4<Y_T>(v);
}
//!endif

fn load_m(xi: u32, tile: u32, cg: u32) -> vec4<f32> {
    return vec4<f32>(mm[(xi * p.tiles + tile) * p.c4 + cg]);
}

// The epilogue of one output pixel's channel group: bias (added by the caller), residual,
// activation, bounds.
fn store_out(img: u32, oy: u32, ox: u32, cg: u32, acc: vec4<f32>) {
    if (oy < p.ho && ox < p.wo) {
        let pix = oy * p.wo + ox;
        var v = acc;
        if (HAS_RESIDUAL) {
            v += load_r(img, pix, cg);
        }
        store_y(img, pix, cg, vec4<f32>(activate(v.x, ACT), activate(v.y, ACT), activate(v.z, ACT), activate(v.w, ACT)));
    }
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let idx = (wg.y * nwg.x + wg.x) * WG + lid.x;
    if (idx >= p.tiles * p.c4) {
        return;
    }
    let wt = winograd_tile(idx);
    let cg = wt.cg;
    let tile = wt.tile;
    let img = wt.img;
    let oy0 = wt.y0;
    let ox0 = wt.x0;
    var b = vec4<f32>(0.0);
    if (HAS_BIAS) {
        b = bias[cg];
    }
    // m_<r>_<c> = load_m(ξ, ..), s = Aᵀ·M, store_out(.., (s·A)[r][c] + b) (generated).
    //!gen transform
}
