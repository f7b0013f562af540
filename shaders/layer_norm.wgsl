// LayerNorm over the last axis of a row-major [rows, c] tensor:
//   y = (x - mean) / sqrt(var + eps) * gamma + beta      (biased variance; gamma/beta optional)
// One workgroup per row (linear index wg.y * num_workgroups.x + wg.x); each invocation strides
// over the row's channels. Two passes in f32 (mean, then the sum of squared deviations), each
// finished by a workgroup tree reduction, then the normalised write. The header supplies WG (a
// power of two), HAS_GAMMA, HAS_BETA, VEC4 (c % 4 == 0: every tensor read and written as vec4,
// a quarter of the buffer accesses, each of which is a loop over the SIMD lanes on a CPU
// rasteriser; the lane sums then add 4 values per step, in a different order).

struct Params {
    rows: u32,
    c: u32,
    eps: f32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//!if VEC4
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> gamma: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> beta: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;
alias V = vec4<f32>;
const LANES: u32 = 4u;
fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}
//!else
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
alias V = f32;
const LANES: u32 = 1u;
fn hsum(v: f32) -> f32 {
    return v;
}
//!endif

var<workgroup> red: array<f32, WG>;

fn reduce_sum(v: f32, t: u32) -> f32 {
    red[t] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if t < s {
            red[t] += red[t + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = wg.y * nwg.x + wg.x;
    if row >= p.rows {
        return;
    }
    let t = lid.x;
    // In elements of x (vec4 or f32).
    let cv = p.c / LANES;
    let base = row * cv;
    var s = V(0.0);
    for (var j = t; j < cv; j += WG) {
        s += x[base + j];
    }
    let mean = reduce_sum(hsum(s), t) / f32(p.c);
    var q = V(0.0);
    for (var j = t; j < cv; j += WG) {
        let d = x[base + j] - V(mean);
        q += d * d;
    }
    let var_ = reduce_sum(hsum(q), t) / f32(p.c);
    let rstd = 1.0 / sqrt(var_ + p.eps);
    for (var j = t; j < cv; j += WG) {
        var v = (x[base + j] - V(mean)) * rstd;
        if HAS_GAMMA {
            v *= gamma[j];
        }
        if HAS_BETA {
            v += beta[j];
        }
        y[base + j] = v;
    }
}
