//! Multi-head attention core for short sequences (`shaders/attention.wgsl`): given the projected
//! q, k, v, computes `softmax(scale · q_h·k_hᵀ)·v_h` per head in one fused dispatch. The input and
//! output projections of `nn.MultiheadAttention` are ordinary matmuls around it (see
//! [`crate::model::planning_head`]).

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::DType;

/// `struct Params` of shaders/attention.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionParams {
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

/// Longest key sequence the fused kernel accepts (its scores live in workgroup memory).
pub const MAX_KEYS: usize = 1024;

/// A column window of a row-major `[L, W]` tensor: columns `col .. col + heads·head_dim` of every
/// row. Lets q and k be read in place from one fused projection `[L, q | k]`.
#[derive(Clone, Copy, Debug)]
pub struct Cols {
    pub tensor: TensorId,
    pub col: usize,
}

impl Cols {
    /// The whole tensor (column offset 0).
    pub fn all(tensor: TensorId) -> Self {
        Cols { tensor, col: 0 }
    }
    pub fn at(tensor: TensorId, col: usize) -> Self {
        Cols { tensor, col }
    }
}

fn rows_cols(g: &Graph, label: &str, what: &str, c: Cols, width: usize) -> Result<(usize, usize)> {
    let s = g.shape(c.tensor);
    if s.len() != 2 || g.dtype(c.tensor) != DType::F32 {
        return Err(Error::Graph(format!("{label}: {what} must be a 2-D f32 tensor [L, W], got {s:?}")));
    }
    if c.col + width > s[1] {
        return Err(Error::Graph(format!(
            "{label}: {what} columns {}..{} exceed its width {} (shape {s:?})",
            c.col,
            c.col + width,
            s[1]
        )));
    }
    Ok((s[0], s[1]))
}

/// `o[i, h·D + d] = Σ_j softmax_j(scale · q[i, h·D..]·k[j, h·D..]) · v[j, h·D + d]`.
/// q is `[Lq, ≥ H·D]`, k and v `[Lk, ≥ H·D]` (column windows); returns o `[Lq, H·D]`.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    g: &mut Graph,
    label: &str,
    q: Cols,
    k: Cols,
    v: Cols,
    heads: usize,
    head_dim: usize,
    scale: f32,
) -> Result<TensorId> {
    let e = heads * head_dim;
    if heads == 0 || head_dim == 0 {
        return Err(Error::Graph(format!("{label}: attention with {heads} heads of dimension {head_dim}")));
    }
    let (lq, qs) = rows_cols(g, label, "q", q, e)?;
    let o = g.tensor(label, &[lq, e], DType::F32);
    let (lk, ks) = rows_cols(g, label, "k", k, e)?;
    let (lv, vs) = rows_cols(g, label, "v", v, e)?;
    if lv != lk {
        return Err(Error::Graph(format!("{label}: k has {lk} rows but v has {lv}")));
    }
    if lq == 0 || lk == 0 || lk > MAX_KEYS {
        return Err(Error::Graph(format!(
            "{label}: attention of {lq} queries over {lk} keys (1..={MAX_KEYS} keys supported)"
        )));
    }
    let wg = 32u32;
    let key = KernelKey::new("attention", "main", vec![Define::U32("LK", lk as u32), Define::U32("WG", wg)]);
    let params = params(&AttentionParams {
        lq: lq as u32,
        heads: heads as u32,
        head_dim: head_dim as u32,
        scale,
        q_stride: qs as u32,
        q_off: q.col as u32,
        k_stride: ks as u32,
        k_off: k.col as u32,
        v_stride: vs as u32,
        v_off: v.col as u32,
        o_stride: e as u32,
        _pad0: 0,
    });
    let bindings = vec![
        Binding { slot: 1, tensor: q.tensor, access: Access::Read },
        Binding { slot: 2, tensor: k.tensor, access: Access::Read },
        Binding { slot: 3, tensor: v.tensor, access: Access::Read },
        Binding { slot: 4, tensor: o, access: Access::Write },
    ];
    if lq as u32 > g.max_workgroups_per_dim() || heads as u32 > g.max_workgroups_per_dim() {
        return Err(Error::Graph(format!("{label}: {lq} queries x {heads} heads exceed the dispatch limit")));
    }
    let workgroups = [lq as u32, heads as u32, 1];
    let flops = (4 * lq * lk * e + 3 * lq * lk * heads) as u64;
    let bytes = 4 * (lq * e * 2 + 2 * lk * e) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops, bytes })?;
    Ok(o)
}

/// CPU reference (f64) on contiguous q `[lq, H·D]`, k and v `[lk, H·D]`.
#[allow(clippy::too_many_arguments)]
pub fn attention_reference(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    lq: usize,
    lk: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
) -> Vec<f32> {
    let e = heads * head_dim;
    let mut o = vec![0f32; lq * e];
    let mut s = vec![0f64; lk];
    for h in 0..heads {
        for i in 0..lq {
            for (j, sj) in s.iter_mut().enumerate() {
                let mut d = 0f64;
                for c in 0..head_dim {
                    d += q[i * e + h * head_dim + c] as f64 * k[j * e + h * head_dim + c] as f64;
                }
                *sj = scale as f64 * d;
            }
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = s.iter().map(|&x| (x - m).exp()).sum();
            for c in 0..head_dim {
                let mut acc = 0f64;
                for (j, &sj) in s.iter().enumerate() {
                    acc += (sj - m).exp() * v[j * e + h * head_dim + c] as f64;
                }
                o[i * e + h * head_dim + c] = (acc / sum) as f32;
            }
        }
    }
    o
}
