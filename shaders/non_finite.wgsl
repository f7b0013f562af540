// Count the non-finite elements (NaN, +Inf, -Inf) of one tensor, in two passes and without
// atomics, so the count is produced in the same order on every run:
//   count_partial: workgroup g counts elements [g·chunk, min((g+1)·chunk, n)) and writes
//                  partials[g] (linear workgroup index wg.y * num_workgroups.x + wg.x);
//   count_total:   one workgroup sums partials[0 .. n_partials) into counts[slot].
// The test is on the bits (exponent all ones), not `x != x`: WGSL lets a compiler assume that
// floats are finite, so float comparisons could be folded away on exactly the values we look for.
// The header supplies WG (power of two) and F16 (x holds f16 pairs, element 2k in the low half of
// word k, element 2k+1 in the high half; otherwise one f32 per word).

struct Params {
    n: u32,
    chunk: u32,
    n_partials: u32,
    slot: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<u32>;
@group(0) @binding(2) var<storage, read_write> partials: array<u32>;
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;

var<workgroup> sh: array<u32, WG>;

fn is_non_finite(i: u32) -> bool {
    if F16 {
        let h = (x[i >> 1u] >> ((i & 1u) * 16u)) & 0xffffu;
        return (h & 0x7c00u) == 0x7c00u;
    }
    return (x[i] & 0x7f800000u) == 0x7f800000u;
}

// Sum sh[0 .. WG) into sh[0].
fn reduce(t: u32) {
    workgroupBarrier();
    for (var k = WG / 2u; k > 0u; k = k >> 1u) {
        if t < k {
            sh[t] += sh[t + k];
        }
        workgroupBarrier();
    }
}

@compute @workgroup_size(WG, 1, 1)
fn count_partial(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = wg.y * nwg.x + wg.x;
    let t = lid.x;
    let start = g * p.chunk;
    let end = min(start + p.chunk, p.n);
    var c = 0u;
    if g < p.n_partials {
        for (var i = start + t; i < end; i += WG) {
            c += select(0u, 1u, is_non_finite(i));
        }
    }
    sh[t] = c;
    reduce(t);
    if t == 0u && g < p.n_partials {
        partials[g] = sh[0];
    }
}

@compute @workgroup_size(WG, 1, 1)
fn count_total(@builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.x;
    var c = 0u;
    for (var i = t; i < p.n_partials; i += WG) {
        c += partials[i];
    }
    sh[t] = c;
    reduce(t);
    if t == 0u {
        counts[p.slot] = sh[0];
    }
}
