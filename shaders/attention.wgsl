// Multi-head scaled dot-product attention for SHORT sequences, as torch nn.MultiheadAttention
// computes it after the input projections (ssr-head.md §2.7):
//   o[i, h·D + d] = Σ_j softmax_j(scale · q_h[i]·k_h[j]) · v_h[j, d]
// One workgroup per (query row i, head h): its WG invocations compute the LK scores into
// workgroup memory, every invocation then derives the row max and sum from them (LK is short),
// and each invocation writes output channels d = t, t + WG, ...
// q, k and v are column windows of row-major buffers (row stride and column offset as params),
// so a fused projection such as [L, q | k] can be read in place. The header supplies LK (number
// of keys, ≥ 1) and WG. Workgroup grid: (Lq, heads, 1).

struct Params {
    lq: u32,
    heads: u32,
    head_dim: u32,
    scale: f32,
    q_stride: u32,
    q_off: u32,
    k_stride: u32,
    k_off: u32,
    v_stride: u32,
    v_off: u32,
    o_stride: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> o: array<f32>;

var<workgroup> scores: array<f32, LK>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let i = wg.x;
    let h = wg.y;
    if i >= p.lq || h >= p.heads {
        return;
    }
    let t = lid.x;
    let dh = p.head_dim;
    let q_base = i * p.q_stride + p.q_off + h * dh;
    for (var j = t; j < LK; j += WG) {
        let k_base = j * p.k_stride + p.k_off + h * dh;
        var s = 0.0;
        for (var d = 0u; d < dh; d++) {
            s = fma(q[q_base + d], k[k_base + d], s);
        }
        scores[j] = p.scale * s;
    }
    workgroupBarrier();

    var m = scores[0];
    for (var j = 1u; j < LK; j++) {
        m = max(m, scores[j]);
    }
    var sum = 0.0;
    for (var j = 0u; j < LK; j++) {
        sum += exp(scores[j] - m);
    }
    let inv = 1.0 / sum;
    for (var d = t; d < dh; d += WG) {
        var acc = 0.0;
        for (var j = 0u; j < LK; j++) {
            acc = fma(exp(scores[j] - m), v[j * p.v_stride + p.v_off + h * dh + d], acc);
        }
        o[i * p.o_stride + h * dh + d] = acc * inv;
    }
}
