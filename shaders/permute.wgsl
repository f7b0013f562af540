// Permute (transpose) of a tensor: y (row-major over `shape`, 4 dims x outermost .. w innermost,
// padded with 1s) takes x[Σ i_d · stride_d], `stride` being x's element stride of the input axis
// that lands on output dimension d. The host collapses dimensions that stay adjacent, so most
// permutes here are 2-D or 3-D.
//
// main: PER consecutive outputs per invocation (index decomposed once, then stepped by carries).
// tile: batched 2-D transpose y[b, r, c] = x[b, c, r] through a TILE x TILE workgroup tile, so
//       that both the reads and the writes run along rows. Workgroups: (R/TILE, C/TILE, batch).
// The header supplies WG, PER, TILE.

struct Params {
    n: u32,
    rows: u32,  // tile: R (output rows = input columns)
    cols: u32,  // tile: C (output columns = input rows)
    _pad0: u32,
    shape: vec4<u32>,
    stride: vec4<u32>,
}

//!include grid_index

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let start = linear_invocation(lid, wg, nwg) * PER;
    if start >= p.n {
        return;
    }
    let end = min(start + PER, p.n);
    var i = unravel4(start, p.shape);
    var o = dot(i, p.stride);
    for (var e = start; e < end; e++) {
        y[e] = x[o];
        i.w += 1u;
        o += p.stride.w;
        if i.w == p.shape.w {
            i.w = 0u;
            i.z += 1u;
            if i.z == p.shape.z {
                i.z = 0u;
                i.y += 1u;
                if i.y == p.shape.y {
                    i.y = 0u;
                    i.x += 1u;
                }
            }
            o = dot(i, p.stride);
        }
    }
}

var<workgroup> tile_buf: array<f32, TILE * (TILE + 1u)>;

// Each invocation moves TILE / TILE_Y elements of a column strip (x is [batch, C, R]).
const TILE_Y: u32 = WG / TILE;

@compute @workgroup_size(TILE, TILE_Y, 1)
fn tile(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let base = wg.z * p.rows * p.cols;
    let r0 = wg.x * TILE; // input column / output row block
    let c0 = wg.y * TILE; // input row / output column block
    for (var k = lid.y; k < TILE; k += TILE_Y) {
        let ci = c0 + k;
        let ri = r0 + lid.x;
        if ci < p.cols && ri < p.rows {
            tile_buf[k * (TILE + 1u) + lid.x] = x[base + ci * p.rows + ri];
        }
    }
    workgroupBarrier();
    for (var k = lid.y; k < TILE; k += TILE_Y) {
        let ro = r0 + k;
        let co = c0 + lid.x;
        if ro < p.rows && co < p.cols {
            y[base + ro * p.cols + co] = tile_buf[lid.x * (TILE + 1u) + k];
        }
    }
}
