// Fused multi-scale deformable sampling of the BEVFormer encoder (bev-encoder.md §8.2, §8.3, §9),
// one feature level, for the two attention flavours selected by the header constant SCA:
//
//   TSA (SCA = false): 2 queue slots x 4 points per head. value0 / value1 are the projected slot
//     maps [H*W, NH*DH] (may be the same buffer). refs = hybird_ref_2d [2, n, 2] (x, y).
//       out[q, h] = ( sum_t sum_p softmax_p(logit[h, t, :])[p] * sample(value_t, loc[h, t, p]) ) / 2
//   SCA (SCA = true): 8 points per head, anchor d(p) = p mod 4. value0 holds every camera's map
//     [cams, H*W, NH*DH]; refs = reference_points_cam [cams, n, 4, 2]; hit [cams, n] (0/1);
//     count [n] (>= 1).
//       out[q, h] = ( sum_{c: hit[c, q]} sum_p softmax_p(logit[h, :])[p] * sample(value_c, loc) ) / count[q]
//
// offlog is one row of NH*24 floats per query: the sampling offsets (16 per head: index
// 16h + 2k + xy, k = 4t + p for TSA, k = p for SCA) followed by the attention logits (8 per head:
// index NH*16 + 8h + k). loc = ref + offset / (W, H) (normalised, x first).
//
// sample() is grid_sample(bilinear, zeros, align_corners=False): px = lx*W - 0.5, py = ly*H - 0.5;
// the bounds test runs in float *before* any integer conversion (|loc| reaches ~1e7 for anchors
// behind a camera), then every out-of-range corner counts as 0.
//
// One invocation per (query, head, channel quad): index ((q*NH + h)*DH4 + j), so the DH4 lanes of
// one (query, head) follow the same control flow. Header: SCA, NH, DH4, WG.

struct Params {
    n: u32,
    h: u32,
    w: u32,
    cams: u32,
    // vec4 elements per camera map (SCA): h * w * NH * DH4
    map4: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> offlog: array<f32>;
@group(0) @binding(2) var<storage, read> refs: array<f32>;
@group(0) @binding(3) var<storage, read> value0: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> value1: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> hit: array<f32>;
@group(0) @binding(6) var<storage, read> count: array<f32>;
@group(0) @binding(7) var<storage, read_write> out: array<vec4<f32>>;

const C4: u32 = NH * DH4;
const ROW: u32 = NH * 24u;

fn load(slot: u32, i: u32) -> vec4<f32> {
    if slot == 0u {
        return value0[i];
    }
    return value1[i];
}

// Bilinear sample of channel quad `col` of the map starting at vec4 element `base` of slot `slot`.
fn bilinear(slot: u32, base: u32, col: u32, lx: f32, ly: f32) -> vec4<f32> {
    let wf = f32(p.w);
    let hf = f32(p.h);
    let px = lx * wf - 0.5;
    let py = ly * hf - 0.5;
    // Float bounds test first (NaN fails it too).
    if !(py > -1.0 && px > -1.0 && py < hf && px < wf) {
        return vec4<f32>(0.0);
    }
    let x0f = floor(px);
    let y0f = floor(py);
    let fx = px - x0f;
    let fy = py - y0f;
    let x0 = i32(x0f);
    let y0 = i32(y0f);
    let wi = i32(p.w);
    let hi = i32(p.h);
    let x_lo = x0 >= 0;
    let x_hi = x0 + 1 <= wi - 1;
    let y_lo = y0 >= 0;
    let y_hi = y0 + 1 <= hi - 1;
    var acc = vec4<f32>(0.0);
    if y_lo && x_lo {
        acc += ((1.0 - fy) * (1.0 - fx)) * load(slot, base + (u32(y0) * p.w + u32(x0)) * C4 + col);
    }
    if y_lo && x_hi {
        acc += ((1.0 - fy) * fx) * load(slot, base + (u32(y0) * p.w + u32(x0 + 1)) * C4 + col);
    }
    if y_hi && x_lo {
        acc += (fy * (1.0 - fx)) * load(slot, base + (u32(y0 + 1) * p.w + u32(x0)) * C4 + col);
    }
    if y_hi && x_hi {
        acc += (fy * fx) * load(slot, base + (u32(y0 + 1) * p.w + u32(x0 + 1)) * C4 + col);
    }
    return acc;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let idx = (wg.y * nwg.x + wg.x) * WG + lid.x;
    if idx >= p.n * C4 {
        return;
    }
    let j = idx % DH4;
    let qh = idx / DH4;
    let head = qh % NH;
    let q = qh / NH;
    let col = head * DH4 + j;
    let off_base = q * ROW + head * 16u;
    let lg_base = q * ROW + NH * 16u + head * 8u;
    let wf = f32(p.w);
    let hf = f32(p.h);

    if SCA {
        // One softmax over the 8 points of the head.
        var mx = offlog[lg_base];
        for (var k = 1u; k < 8u; k++) {
            mx = max(mx, offlog[lg_base + k]);
        }
        var sum = 0.0;
        for (var k = 0u; k < 8u; k++) {
            sum += exp(offlog[lg_base + k] - mx);
        }
        var slots = vec4<f32>(0.0);
        for (var c = 0u; c < p.cams; c++) {
            if hit[c * p.n + q] > 0.5 {
                var r = vec4<f32>(0.0);
                for (var k = 0u; k < 8u; k++) {
                    let a = exp(offlog[lg_base + k] - mx) / sum;
                    let rb = ((c * p.n + q) * 4u + (k % 4u)) * 2u;
                    let lx = refs[rb] + offlog[off_base + 2u * k] / wf;
                    let ly = refs[rb + 1u] + offlog[off_base + 2u * k + 1u] / hf;
                    r += a * bilinear(0u, c * p.map4, col, lx, ly);
                }
                slots += r;
            }
        }
        out[idx] = slots / count[q];
    } else {
        var res = vec4<f32>(0.0);
        for (var t = 0u; t < 2u; t++) {
            // Softmax over the 4 points of (head, slot).
            let lb = lg_base + 4u * t;
            let mx = max(max(offlog[lb], offlog[lb + 1u]), max(offlog[lb + 2u], offlog[lb + 3u]));
            var sum = 0.0;
            for (var k = 0u; k < 4u; k++) {
                sum += exp(offlog[lb + k] - mx);
            }
            let rb = (t * p.n + q) * 2u;
            let rx = refs[rb];
            let ry = refs[rb + 1u];
            var s = vec4<f32>(0.0);
            for (var pt = 0u; pt < 4u; pt++) {
                let k = 4u * t + pt;
                let a = exp(offlog[lb + pt] - mx) / sum;
                let lx = rx + offlog[off_base + 2u * k] / wf;
                let ly = ry + offlog[off_base + 2u * k + 1u] / hf;
                s += a * bilinear(t, 0u, col, lx, ly);
            }
            res += s;
        }
        out[idx] = res * 0.5;
    }
}
