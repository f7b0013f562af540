// Row softmax over the last axis of a row-major [rows, len] tensor, with a pre-scale:
//   y[r, j] = exp(s·x[r, j] − m_r) / Σ_k exp(s·x[r, k] − m_r),   m_r = max_k s·x[r, k].
// The max and the sum come from one online pass (running max, sum rescaled when the max grows),
// then a second pass writes. Two entry points:
//   row_wg:     one workgroup per row (long rows); (max, sum) pairs are tree-combined.
//   row_thread: one invocation per row (short rows, e.g. attention), WG rows per workgroup.
// Linear workgroup index wg.y * num_workgroups.x + wg.x. The header supplies WG (power of two).

struct Params {
    rows: u32,
    len: u32,
    scale: f32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

const NEG_BIG: f32 = -3.0e38;

var<workgroup> sh_m: array<f32, WG>;
var<workgroup> sh_s: array<f32, WG>;

// Merge two (max, sum) pairs. Equal maxima (including both -inf) take factor 1.
fn merge(m1: f32, s1: f32, m2: f32, s2: f32) -> vec2<f32> {
    let m = max(m1, m2);
    let f1 = select(exp(m1 - m), 1.0, m1 == m);
    let f2 = select(exp(m2 - m), 1.0, m2 == m);
    return vec2<f32>(m, s1 * f1 + s2 * f2);
}

@compute @workgroup_size(WG, 1, 1)
fn row_wg(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = wg.y * nwg.x + wg.x;
    if row >= p.rows {
        return;
    }
    let t = lid.x;
    let base = row * p.len;
    var m = NEG_BIG;
    var s = 0.0;
    for (var j = t; j < p.len; j += WG) {
        let v = p.scale * x[base + j];
        if v > m {
            s = s * exp(m - v) + 1.0;
            m = v;
        } else {
            s += exp(v - m);
        }
    }
    sh_m[t] = m;
    sh_s[t] = s;
    workgroupBarrier();
    for (var k = WG / 2u; k > 0u; k = k >> 1u) {
        if t < k {
            let r = merge(sh_m[t], sh_s[t], sh_m[t + k], sh_s[t + k]);
            sh_m[t] = r.x;
            sh_s[t] = r.y;
        }
        workgroupBarrier();
    }
    let mx = sh_m[0];
    let inv = 1.0 / sh_s[0];
    for (var j = t; j < p.len; j += WG) {
        y[base + j] = exp(p.scale * x[base + j] - mx) * inv;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn row_thread(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = (wg.y * nwg.x + wg.x) * WG + lid.x;
    if row >= p.rows {
        return;
    }
    let base = row * p.len;
    var m = NEG_BIG;
    var s = 0.0;
    for (var j = 0u; j < p.len; j++) {
        let v = p.scale * x[base + j];
        if v > m {
            s = s * exp(m - v) + 1.0;
            m = v;
        } else {
            s += exp(v - m);
        }
    }
    let inv = 1.0 / s;
    for (var j = 0u; j < p.len; j++) {
        y[base + j] = exp(p.scale * x[base + j] - m) * inv;
    }
}
