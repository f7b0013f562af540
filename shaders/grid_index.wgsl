// Index helpers shared by the 1-D elementwise kernels (included via `//!include grid_index`). The
// including shader declares the workgroup size WG.

// The linear invocation index of a 1-D grid that Graph::grid_1d spread over x and y.
fn linear_invocation(lid: vec3<u32>, wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.y * nwg.x + wg.x) * WG + lid.x;
}

// The 4-D index (x, y, z, w; w fastest) of the linear element `e` of a tensor of `shape`.
fn unravel4(e: u32, shape: vec4<u32>) -> vec4<u32> {
    var i: vec4<u32>;
    var r = e;
    i.w = r % shape.w;
    r = r / shape.w;
    i.z = r % shape.z;
    r = r / shape.z;
    i.y = r % shape.y;
    i.x = r / shape.y;
    return i;
}
