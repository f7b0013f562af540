// Whole-tensor GroupNorm(1, C) of a row-major [L, C] tensor (ssr-head.md §0 "GN1"): one mean and
// one biased variance over all L·C values, then a per-channel affine
//   y[l, c] = (x[l, c] - mean) / sqrt(var + eps) * gamma[c] + beta[c].
// With TWO, the input is the channel concatenation of xa [L, CA] and xb [L, C - CA], read in
// place (the statistics do not depend on the order, so `partial` reads xa then xb as one flat run).
//
// Three entry points, dispatched in order:
//   partial:   each workgroup reduces WG·PER consecutive values to (count, mean, M2): two passes
//              over each invocation's PER values in registers, then Chan's parallel combination in
//              a tree. Written to partials[4·w ..].
//   combine:   one workgroup combines all partials (Chan again), writes stats = (mean, rstd).
//   normalize: PER consecutive outputs per invocation.
// The header supplies WG (a power of two), PER, TWO, HAS_GAMMA, HAS_BETA, VEC4.
// VEC4 (C_A, C and PER multiples of 4): every tensor is read and written as vec4 and the
// parameters n_a, n, c_a, c count quads ("units" below); each buffer access is a loop over the
// SIMD lanes on a CPU rasteriser, so a quarter of them. `partial` reads its values twice instead
// of keeping them in a private array (which such a rasteriser turns into per-lane scatters).

struct Params {
    n_a: u32,        // units in xa
    n: u32,          // all units
    c_a: u32,        // channel units of xa
    c: u32,          // channel units of the output
    n_partials: u32,
    eps: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//!if VEC4
alias V = vec4<f32>;
const LANES: u32 = 4u;
fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}
//!else
alias V = f32;
const LANES: u32 = 1u;
fn hsum(v: f32) -> f32 {
    return v;
}
//!endif
// Values per invocation in units.
const PER_U: u32 = PER / LANES;

@group(0) @binding(1) var<storage, read> xa: array<V>;
@group(0) @binding(2) var<storage, read> xb: array<V>;
@group(0) @binding(3) var<storage, read> gamma: array<V>;
@group(0) @binding(4) var<storage, read> beta: array<V>;
@group(0) @binding(5) var<storage, read_write> partials: array<f32>;
@group(0) @binding(6) var<storage, read_write> stats: array<f32>;
@group(0) @binding(7) var<storage, read_write> y: array<V>;

var<workgroup> sh_n: array<f32, WG>;
var<workgroup> sh_mean: array<f32, WG>;
var<workgroup> sh_m2: array<f32, WG>;

fn load_flat(e: u32) -> V {
    if TWO && e >= p.n_a {
        return xb[e - p.n_a];
    }
    return xa[e];
}

// Chan et al.: merge (nb, mb, qb) into (na, ma, qa).
fn chan(na: f32, ma: f32, qa: f32, nb: f32, mb: f32, qb: f32) -> vec3<f32> {
    let n = na + nb;
    if nb == 0.0 {
        return vec3<f32>(na, ma, qa);
    }
    if na == 0.0 {
        return vec3<f32>(nb, mb, qb);
    }
    let d = mb - ma;
    let f = nb / n;
    return vec3<f32>(n, ma + d * f, qa + qb + d * d * na * f);
}

// Tree-combine the workgroup's (n, mean, M2) triples; the result is valid in every invocation.
fn reduce_stats(v: vec3<f32>, t: u32) -> vec3<f32> {
    sh_n[t] = v.x;
    sh_mean[t] = v.y;
    sh_m2[t] = v.z;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if t < s {
            let r = chan(sh_n[t], sh_mean[t], sh_m2[t], sh_n[t + s], sh_mean[t + s], sh_m2[t + s]);
            sh_n[t] = r.x;
            sh_mean[t] = r.y;
            sh_m2[t] = r.z;
        }
        workgroupBarrier();
    }
    let out = vec3<f32>(sh_n[0], sh_mean[0], sh_m2[0]);
    workgroupBarrier();
    return out;
}

@compute @workgroup_size(WG, 1, 1)
fn partial(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let wgi = wg.y * nwg.x + wg.x;
    let t = lid.x;
    let start = (wgi * WG + t) * PER_U;
    var cnt = 0u;
    var s = V(0.0);
    for (var j = 0u; j < PER_U; j++) {
        let e = start + j;
        if e < p.n {
            s += load_flat(e);
            cnt += 1u;
        }
    }
    var mean = 0.0;
    var q = V(0.0);
    if cnt > 0u {
        mean = hsum(s) / f32(cnt * LANES);
        for (var j = 0u; j < cnt; j++) {
            let d = load_flat(start + j) - V(mean);
            q += d * d;
        }
    }
    let r = reduce_stats(vec3<f32>(f32(cnt * LANES), mean, hsum(q)), t);
    if t == 0u && wgi < p.n_partials {
        partials[4u * wgi] = r.x;
        partials[4u * wgi + 1u] = r.y;
        partials[4u * wgi + 2u] = r.z;
        partials[4u * wgi + 3u] = 0.0;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn combine(@builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.x;
    var acc = vec3<f32>(0.0);
    for (var i = t; i < p.n_partials; i += WG) {
        acc = chan(acc.x, acc.y, acc.z, partials[4u * i], partials[4u * i + 1u], partials[4u * i + 2u]);
    }
    let r = reduce_stats(acc, t);
    if t == 0u {
        let var_ = r.z / r.x;
        stats[0] = r.y;
        stats[1] = 1.0 / sqrt(var_ + p.eps);
        stats[2] = var_;
        stats[3] = r.x;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn normalize(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let wgi = wg.y * nwg.x + wg.x;
    let start = (wgi * WG + lid.x) * PER_U;
    if start >= p.n {
        return;
    }
    let end = min(start + PER_U, p.n);
    let mean = stats[0];
    let rstd = stats[1];
    let c_b = p.c - p.c_a;
    var l = start / p.c;
    var c = start % p.c;
    for (var e = start; e < end; e++) {
        var v: V;
        if TWO && c >= p.c_a {
            v = xb[l * c_b + (c - p.c_a)];
        } else {
            v = xa[l * p.c_a + c];
        }
        v = (v - V(mean)) * rstd;
        if HAS_GAMMA {
            v *= gamma[c];
        }
        if HAS_BETA {
            v += beta[c];
        }
        y[e] = v;
        c += 1u;
        if c == p.c {
            c = 0u;
            l += 1u;
        }
    }
}
