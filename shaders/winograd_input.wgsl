// Winograd F(M×M, 3×3) input transform (kernels/winograd.rs):
//   V[ξ, tile, c] = (Bᵀ · d · B)[ξ],  d = the (M+2)×(M+2) input patch of the tile at rows
//   tile_y·M − PAD .., columns tile_x·M − PAD .. (taps outside the image read as 0: zero padding,
//   and the last tiles of a row or column may hang over the image's edge).
// x is NHWC [N·H·W, C] and V is [(M+2)², tiles, C], both read as vec4 channel groups (C % 4 == 0);
// tiles run over (n, tile_y, tile_x) row-major. One invocation per (tile, channel group), the
// channel group fastest. The transform is straight-line generated code (no loops: lavapipe ends a
// shader invocation's loops after 65 535 iterations in all, docs/perf.md).
// Header: M, PAD (i32), WG, and the storage element types X_T, V_T (f32 or f16); the arithmetic is
// f32.

struct Params {
    h: u32,
    w: u32,
    // channel groups: C / 4
    c4: u32,
    tiles_h: u32,
    tiles_w: u32,
    tiles: u32,
    _pad0: u32,
    _pad1: u32,
}

//!include winograd_tile

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<X_T>>;
@group(0) @binding(2) var<storage, read_write> v: array<vec4<V_T>>;

// Channel group cg of input pixel (iy, ix) of the image starting at pixel img_base; 0 outside the
// image (negative coordinates wrap to huge u32 values and fail the bound test).
fn load_x(img_base: u32, iy: i32, ix: i32, cg: u32) -> vec4<f32> {
    if (u32(iy) < p.h && u32(ix) < p.w) {
        return vec4<f32>(x[(img_base + u32(iy) * p.w + u32(ix)) * p.c4 + cg]);
    }
    return vec4<f32>(0.0);
}

fn store_v(xi: u32, tile: u32, cg: u32, val: vec4<f32>) {
    v[(xi * p.tiles + tile) * p.c4 + cg] = vec4<V_T>(val);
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
    let iy0 = i32(wt.y0) - PAD;
    let ix0 = i32(wt.x0) - PAD;
    let img_base = img * p.h * p.w;
    // d_<r>_<c> = load_x(..), t_<r>_<c> = (Bᵀ·d), store_v(ξ, ..) of (Bᵀ·d)·B (generated).
    //!gen transform
}
