// LayerNorm over the last axis of a row-major [rows, c] tensor:
//   y = (x - mean) / sqrt(var + eps) * gamma + beta      (biased variance; gamma/beta optional)
// One workgroup per row (linear index wg.y * num_workgroups.x + wg.x); each invocation strides
// over the row's channels. Two passes in f32 (mean, then the sum of squared deviations), each
// finished by a workgroup tree reduction, then the normalised write. The header supplies WG (a
// power of two), HAS_GAMMA, HAS_BETA.

struct Params {
    rows: u32,
    c: u32,
    eps: f32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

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
    let base = row * p.c;
    var s = 0.0;
    for (var j = t; j < p.c; j += WG) {
        s += x[base + j];
    }
    let mean = reduce_sum(s, t) / f32(p.c);
    var q = 0.0;
    for (var j = t; j < p.c; j += WG) {
        let d = x[base + j] - mean;
        q += d * d;
    }
    let var_ = reduce_sum(q, t) / f32(p.c);
    let rstd = 1.0 / sqrt(var_ + p.eps);
    for (var j = t; j < p.c; j += WG) {
        var v = (x[base + j] - mean) * rstd;
        if HAS_GAMMA {
            v *= gamma[j];
        }
        if HAS_BETA {
            v += beta[j];
        }
        y[base + j] = v;
    }
}
