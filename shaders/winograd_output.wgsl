// Winograd F(M×M, 3×3) output transform with the conv epilogue (kernels/winograd.rs):
//   y[n, oy, ox, c] = act((Aᵀ · M_tile · A)[oy − tile_y·M, ox − tile_x·M] + bias[c] + residual)
// M (the batched GEMM's output) is [(M+2)², tiles, C_out], read as vec4 channel groups; the
// residual joins before the activation (as in conv2d.wgsl). The output (and residual) is NHWC
// (vec4 elements) or NCHW (scalars), as the generated `io` block declares; output pixels past the
// map's edge (the last tiles of a row or column) are not stored. One invocation per (tile,
// channel group); straight-line generated transform (no loops, see winograd_input.wgsl).
// Header: M, WG, HAS_BIAS, HAS_RESIDUAL, ACT, storage types M_T, R_T, Y_T; the arithmetic is f32.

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

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> mm: array<vec4<M_T>>;
@group(0) @binding(2) var<storage, read> bias: array<vec4<f32>>;
// residual, y, load_r(img, pix, cg) and store_y(img, pix, cg, v) (generated for the layout).
//!gen io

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
    let cg = idx % p.c4;
    let tile = idx / p.c4;
    let per_img = p.tiles_h * p.tiles_w;
    let img = tile / per_img;
    let t = tile % per_img;
    let oy0 = (t / p.tiles_w) * M;
    let ox0 = (t % p.tiles_w) * M;
    var b = vec4<f32>(0.0);
    if (HAS_BIAS) {
        b = bias[cg];
    }
    // m_<r>_<c> = load_m(ξ, ..), s = Aᵀ·M, store_out(.., (s·A)[r][c] + b) (generated).
    //!gen transform
}
