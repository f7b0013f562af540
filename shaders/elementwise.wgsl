// Element-wise ops with broadcasting:
//   BINARY: y = act(scale * op(a[ia], b[ib]))      (OP: 0 = add, 1 = sub, 2 = mul)
//   else:   y = act(scale * a[ia])                  (b is bound but never read)
// The output is row-major over `shape` (4 dims, x outermost .. w innermost, padded with 1s);
// `sa`/`sb` are the operands' element strides per output dimension (0 = broadcast).
//
// Each invocation handles PER consecutive output elements: the multi-index is decomposed once,
// then stepped with carries (divisions only at the start). The header supplies WG, PER, BINARY,
// OP, ACT. Workgroups are spread over x and y (`Graph::grid_1d`).

//!include activation
//!include grid_index

struct Params {
    n: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    shape: vec4<u32>,
    sa: vec4<u32>,
    sb: vec4<u32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

fn combine(u: f32, v: f32) -> f32 {
    switch OP {
        case 1u: { return u - v; }
        case 2u: { return u * v; }
        default: { return u + v; }
    }
}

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
    var oa = dot(i, p.sa);
    var ob = dot(i, p.sb);
    for (var e = start; e < end; e++) {
        var v = a[oa];
        if BINARY {
            v = combine(v, b[ob]);
        }
        y[e] = activate(p.scale * v, ACT);
        i.w += 1u;
        oa += p.sa.w;
        ob += p.sb.w;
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
            oa = dot(i, p.sa);
            ob = dot(i, p.sb);
        }
    }
}
