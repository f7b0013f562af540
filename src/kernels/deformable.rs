//! Fused deformable sampling of the BEVFormer encoder (`shaders/deformable_sampling.wgsl`,
//! bev-encoder.md §8.2, §8.3, §9): sampling locations from reference points + offsets, softmax of
//! the attention logits, bilinear sampling (align_corners=False, zero padding, float bounds test
//! before the integer conversion) and the per-head accumulation, in one dispatch.
//!
//! Both flavours read one `offlog` row of `heads·24` floats per query: the 16 sampling offsets of
//! each head (index `16h + 2k + xy`) followed by the 8 attention logits of each head (index
//! `16·heads + 8h + k`). That is exactly the output of one linear layer whose weight stacks
//! `sampling_offsets` (rows 0..16·heads) on top of `attention_weights`: the original index layouts
//! (TSA `16h + 8t + 2p + xy` / `8h + 4t + p` with k = 4t + p, SCA `16h + 2p + xy` / `8h + p`) are
//! kept as they are.
//!
//! * [`deformable_tsa`]: 2 queue slots × 4 points; the slot maps are `value0` / `value1`
//!   ([H·W, C], may be the same tensor); refs `[2, n, 2]`; output the **mean** over the slots.
//! * [`deformable_sca`]: 8 points, anchor `p mod 4`; `value` holds every camera's map
//!   `[cams, H·W, C]`; refs `[cams, n, 4, 2]`; only cameras with `hit[c, q] > 0.5` contribute;
//!   the sum is divided by `count[q]`. A query without any hit gets zeros.
//!
//! C = heads · head_dim, head_dim a multiple of 4. The offset normaliser is the map size (W, H),
//! which is what both attentions use (TSA 100 × 100, SCA 20 × 12).

use crate::device::AdapterClass;
use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/deformable_sampling.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DeformableParams {
    n: u32,
    h: u32,
    w: u32,
    cams: u32,
    map4: u32,
    _pad: [u32; 3],
}

/// Offsets + logits per head in an `offlog` row.
pub const ROW_PER_HEAD: usize = 24;

fn wg_size(class: AdapterClass) -> u32 {
    match class {
        AdapterClass::Cpu => 64,
        AdapterClass::Gpu => 128,
    }
}

/// Geometry of one deformable sampling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeformShape {
    /// Number of queries.
    pub n: usize,
    pub heads: usize,
    /// Channels per head (multiple of 4).
    pub head_dim: usize,
    /// Value map rows and columns.
    pub h: usize,
    pub w: usize,
}

impl DeformShape {
    pub fn channels(&self) -> usize {
        self.heads * self.head_dim
    }
}

fn check(g: &Graph, label: &str, what: &str, t: TensorId, n: usize) -> Result<()> {
    if numel(g.shape(t)) != n {
        return Err(Error::Graph(format!(
            "{label}: {what} '{}' has shape {:?} ({} values), expected {n} values",
            g.name(t),
            g.shape(t),
            numel(g.shape(t))
        )));
    }
    if g.dtype(t) != DType::F32 {
        return Err(Error::Graph(format!("{label}: {what} must be f32")));
    }
    Ok(())
}

fn infer(
    g: &Graph,
    label: &str,
    offlog: TensorId,
    value_numel: usize,
    heads: usize,
    hw: (usize, usize),
    maps: usize,
) -> Result<DeformShape> {
    let so = g.shape(offlog);
    if so.len() != 2 || so[1] != heads * ROW_PER_HEAD {
        return Err(Error::Graph(format!("{label}: offlog shape {so:?}, expected [n, {}]", heads * ROW_PER_HEAD)));
    }
    let (h, w) = hw;
    if h == 0 || w == 0 || heads == 0 || !value_numel.is_multiple_of(maps * h * w * heads) {
        return Err(Error::Graph(format!(
            "{label}: value of {value_numel} values is not {maps} maps of {h}x{w}x({heads} heads)"
        )));
    }
    let head_dim = value_numel / (maps * h * w * heads);
    if head_dim == 0 || !head_dim.is_multiple_of(4) {
        return Err(Error::Graph(format!("{label}: head dim {head_dim} must be a positive multiple of 4")));
    }
    Ok(DeformShape { n: so[0], heads, head_dim, h, w })
}

#[allow(clippy::too_many_arguments)]
fn dispatch(
    g: &mut Graph,
    label: &str,
    sca: bool,
    s: DeformShape,
    cams: usize,
    bind: [TensorId; 6],
    flops: u64,
    bytes: u64,
) -> Result<TensorId> {
    let c = s.channels();
    if u32::try_from(cams.max(1) * s.h * s.w * c).is_err() || u32::try_from(s.n * c * 6).is_err() {
        return Err(Error::Graph(format!("{label}: sizes exceed u32 indexing")));
    }
    let out = g.tensor(label, &[s.n, c], DType::F32);
    let wg = wg_size(g.target().class);
    let key = KernelKey::new(
        "deformable_sampling",
        "main",
        vec![
            Define::Bool("SCA", sca),
            Define::U32("NH", s.heads as u32),
            Define::U32("DH4", (s.head_dim / 4) as u32),
            Define::U32("WG", wg),
        ],
    );
    let params = params(&DeformableParams {
        n: s.n as u32,
        h: s.h as u32,
        w: s.w as u32,
        cams: cams as u32,
        map4: (s.h * s.w * c / 4) as u32,
        _pad: [0; 3],
    });
    let [offlog, refs, v0, v1, hit, count] = bind;
    let bindings = vec![
        Binding { slot: 1, tensor: offlog, access: Access::Read },
        Binding { slot: 2, tensor: refs, access: Access::Read },
        Binding { slot: 3, tensor: v0, access: Access::Read },
        Binding { slot: 4, tensor: v1, access: Access::Read },
        Binding { slot: 5, tensor: hit, access: Access::Read },
        Binding { slot: 6, tensor: count, access: Access::Read },
        Binding { slot: 7, tensor: out, access: Access::Write },
    ];
    let invocations = (s.n * c / 4) as u32;
    let workgroups = g.grid_1d(invocations.div_ceil(wg).max(1));
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops, bytes })?;
    Ok(out)
}

/// FLOPs of one sampled point per channel: 4 corner weights × (mul + add) + the attention
/// weight multiply and accumulation, counted as 10.
const FLOPS_PER_POINT_CHANNEL: u64 = 10;

/// TSA sampling (§8.2 steps 4–8): `offlog` [n, heads·24], `ref_2d` [2, n, 2] (hybird_ref_2d),
/// `value0` / `value1` the projected slot maps (each h·w·C values, row-major y·w + x).
/// Returns `(S_0 + S_1)/2` as [n, C].
#[allow(clippy::too_many_arguments)]
pub fn deformable_tsa(
    g: &mut Graph,
    label: &str,
    offlog: TensorId,
    ref_2d: TensorId,
    value0: TensorId,
    value1: TensorId,
    heads: usize,
    hw: (usize, usize),
) -> Result<TensorId> {
    let s = infer(g, label, offlog, numel(g.shape(value0)), heads, hw, 1)?;
    check(g, label, "offlog", offlog, s.n * heads * ROW_PER_HEAD)?;
    check(g, label, "ref_2d", ref_2d, 2 * s.n * 2)?;
    check(g, label, "value1", value1, s.h * s.w * s.channels())?;
    let ph = g.placeholder();
    let c = s.channels() as u64;
    let flops = s.n as u64 * c * 8 * FLOPS_PER_POINT_CHANNEL;
    // Compulsory traffic: offlog + refs read, output written, both slot maps read once.
    let bytes = 4 * (s.n as u64 * (heads * ROW_PER_HEAD + 4) as u64 + s.n as u64 * c + 2 * (s.h * s.w) as u64 * c);
    dispatch(g, label, false, s, 0, [offlog, ref_2d, value0, value1, ph, ph], flops, bytes)
}

/// SCA sampling (§8.3 steps 1–4 and the masked camera sum / count): `offlog` [n, heads·24],
/// `ref_cam` [cams, n, 4, 2], `hit` [cams, n] (1.0 where the camera hits the query, else 0.0),
/// `count` [n] (max(1, Σ_c hit)), `value` [cams, h·w, C]. Returns the divided slots [n, C].
#[allow(clippy::too_many_arguments)]
pub fn deformable_sca(
    g: &mut Graph,
    label: &str,
    offlog: TensorId,
    ref_cam: TensorId,
    hit: TensorId,
    count: TensorId,
    value: TensorId,
    cams: usize,
    heads: usize,
    hw: (usize, usize),
) -> Result<TensorId> {
    if cams == 0 {
        return Err(Error::Graph(format!("{label}: SCA needs at least one camera")));
    }
    let s = infer(g, label, offlog, numel(g.shape(value)), heads, hw, cams)?;
    check(g, label, "ref_cam", ref_cam, cams * s.n * 4 * 2)?;
    check(g, label, "hit", hit, cams * s.n)?;
    check(g, label, "count", count, s.n)?;
    let ph = g.placeholder();
    let c = s.channels() as u64;
    // Work depends on the hit mask; count the typical ~1.1 cameras per query as 1.
    let flops = s.n as u64 * c * 8 * FLOPS_PER_POINT_CHANNEL;
    // Compulsory traffic: offlog, refs, hit, count read, output written, every camera map read once.
    let bytes = 4
        * (s.n as u64 * (heads * ROW_PER_HEAD + 1 + cams * 9) as u64 + s.n as u64 * c + (cams * s.h * s.w) as u64 * c);
    dispatch(g, label, true, s, cams, [offlog, ref_cam, value, ph, hit, count], flops, bytes)
}

/// CPU reference of `sample()` (§9) for one location, accumulating `weight · bilinear` into
/// `acc` (f64) for channels `[ch0, ch0 + acc.len())` of a map `[h·w, c]`.
#[allow(clippy::too_many_arguments)]
pub fn sample_reference(
    map: &[f32],
    h: usize,
    w: usize,
    c: usize,
    ch0: usize,
    lx: f64,
    ly: f64,
    weight: f64,
    acc: &mut [f64],
) {
    let px = lx * w as f64 - 0.5;
    let py = ly * h as f64 - 0.5;
    if !(py > -1.0 && px > -1.0 && py < h as f64 && px < w as f64) {
        return;
    }
    let x0 = px.floor();
    let y0 = py.floor();
    let fx = px - x0;
    let fy = py - y0;
    let (x0, y0) = (x0 as i64, y0 as i64);
    for (dy, dx, cw) in
        [(0, 0, (1.0 - fy) * (1.0 - fx)), (0, 1, (1.0 - fy) * fx), (1, 0, fy * (1.0 - fx)), (1, 1, fy * fx)]
    {
        let (x, y) = (x0 + dx, y0 + dy);
        if x < 0 || y < 0 || x > w as i64 - 1 || y > h as i64 - 1 {
            continue;
        }
        let base = (y as usize * w + x as usize) * c + ch0;
        for (e, a) in acc.iter_mut().enumerate() {
            *a += weight * cw * map[base + e] as f64;
        }
    }
}

fn softmax64(l: &[f32]) -> Vec<f64> {
    let mx = l.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
    let e: Vec<f64> = l.iter().map(|&v| (v as f64 - mx).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// CPU reference of [`deformable_tsa`] (f64 accumulation). Locations are formed in f32 as on the
/// GPU (`ref + off / W`), then sampled in f64.
#[allow(clippy::needless_range_loop)]
pub fn deformable_tsa_reference(
    offlog: &[f32],
    ref_2d: &[f32],
    value0: &[f32],
    value1: &[f32],
    s: DeformShape,
) -> Vec<f32> {
    let (n, nh, dh) = (s.n, s.heads, s.head_dim);
    let c = s.channels();
    let row = nh * ROW_PER_HEAD;
    let mut out = vec![0f32; n * c];
    for q in 0..n {
        let r = &offlog[q * row..(q + 1) * row];
        for h in 0..nh {
            let mut acc = vec![0f64; dh];
            for t in 0..2 {
                let a = softmax64(&r[nh * 16 + 8 * h + 4 * t..nh * 16 + 8 * h + 4 * t + 4]);
                let map = if t == 0 { value0 } else { value1 };
                let (rx, ry) = (ref_2d[(t * n + q) * 2], ref_2d[(t * n + q) * 2 + 1]);
                for p in 0..4 {
                    let k = 4 * t + p;
                    let lx = rx + r[16 * h + 2 * k] / s.w as f32;
                    let ly = ry + r[16 * h + 2 * k + 1] / s.h as f32;
                    sample_reference(map, s.h, s.w, c, h * dh, lx as f64, ly as f64, a[p], &mut acc);
                }
            }
            for e in 0..dh {
                out[q * c + h * dh + e] = (acc[e] / 2.0) as f32;
            }
        }
    }
    out
}

/// CPU reference of [`deformable_sca`] (f64 accumulation).
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub fn deformable_sca_reference(
    offlog: &[f32],
    ref_cam: &[f32],
    hit: &[f32],
    count: &[f32],
    value: &[f32],
    cams: usize,
    s: DeformShape,
) -> Vec<f32> {
    let (n, nh, dh) = (s.n, s.heads, s.head_dim);
    let c = s.channels();
    let row = nh * ROW_PER_HEAD;
    let map_len = s.h * s.w * c;
    let mut out = vec![0f32; n * c];
    for q in 0..n {
        let r = &offlog[q * row..(q + 1) * row];
        for h in 0..nh {
            let a = softmax64(&r[nh * 16 + 8 * h..nh * 16 + 8 * h + 8]);
            let mut acc = vec![0f64; dh];
            for cam in 0..cams {
                if hit[cam * n + q] <= 0.5 {
                    continue;
                }
                let map = &value[cam * map_len..(cam + 1) * map_len];
                for p in 0..8 {
                    let rb = ((cam * n + q) * 4 + p % 4) * 2;
                    let lx = ref_cam[rb] + r[16 * h + 2 * p] / s.w as f32;
                    let ly = ref_cam[rb + 1] + r[16 * h + 2 * p + 1] / s.h as f32;
                    sample_reference(map, s.h, s.w, c, h * dh, lx as f64, ly as f64, a[p], &mut acc);
                }
            }
            for e in 0..dh {
                out[q * c + h * dh + e] = (acc[e] / count[q] as f64) as f32;
            }
        }
    }
    out
}
