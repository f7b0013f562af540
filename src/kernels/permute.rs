//! Permute / transpose of tensors up to 4-D after collapsing (`shaders/permute.wgsl`).
//!
//! `y = x.permute(perm)`: output axis d is input axis `perm[d]` (torch semantics). Output axes
//! that stay adjacent and in order in the input are merged, so NCHW→NHWC of [6, 3, 384, 640] runs
//! as the batched 2-D transpose [6, 3, 245760] → [6, 245760, 3].

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::elementwise::{collapse_dims, launch_shape, pad4};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/permute.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PermuteParams {
    n: u32,
    rows: u32,
    cols: u32,
    _pad0: u32,
    shape: [u32; 4],
    stride: [u32; 4],
}

const TILE: u32 = 32;

/// Which kernel a permute uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PermuteVariant {
    /// The tiled transpose where the collapsed permute is a batched 2-D transpose with both
    /// sides at least half a tile, else the generic gather.
    Auto,
    /// Generic strided gather (any permute).
    Gather,
    /// Tiled batched 2-D transpose (error if the permute is not one).
    Tiled,
}

/// Output shape of `shape.permute(perm)`, checking that `perm` is a permutation.
pub fn permuted_shape(shape: &[usize], perm: &[usize]) -> Option<Vec<usize>> {
    if perm.len() != shape.len() {
        return None;
    }
    let mut seen = vec![false; perm.len()];
    for &p in perm {
        if p >= perm.len() || seen[p] {
            return None;
        }
        seen[p] = true;
    }
    Some(perm.iter().map(|&p| shape[p]).collect())
}

/// `x.permute(perm)` materialised contiguously.
pub fn permute(g: &mut Graph, label: &str, x: TensorId, perm: &[usize]) -> Result<TensorId> {
    permute_variant(g, label, x, perm, PermuteVariant::Auto)
}

/// Transpose of the last two axes of a 2-D or batched tensor ([.., R, C] → [.., C, R]).
pub fn transpose_last2(g: &mut Graph, label: &str, x: TensorId) -> Result<TensorId> {
    let r = g.shape(x).len();
    if r < 2 {
        return Err(Error::Graph(format!("{label}: transpose of a tensor of shape {:?}", g.shape(x))));
    }
    let mut perm: Vec<usize> = (0..r).collect();
    perm.swap(r - 2, r - 1);
    permute(g, label, x, &perm)
}

/// [`permute`] with an explicit kernel choice (tests and benchmarks).
pub fn permute_variant(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    perm: &[usize],
    variant: PermuteVariant,
) -> Result<TensorId> {
    let shape = g.shape(x).to_vec();
    let out = permuted_shape(&shape, perm)
        .ok_or_else(|| Error::Graph(format!("{label}: {perm:?} is not a permutation of the axes of {shape:?}")))?;
    let y = g.tensor(label, &out, DType::F32);
    permute_into(g, label, x, perm, variant, y)?;
    Ok(y)
}

/// As [`permute_variant`], writing into an existing `y` of the permuted shape.
pub fn permute_into(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    perm: &[usize],
    variant: PermuteVariant,
    y: TensorId,
) -> Result<()> {
    let shape = g.shape(x).to_vec();
    let out = permuted_shape(&shape, perm)
        .ok_or_else(|| Error::Graph(format!("{label}: {perm:?} is not a permutation of the axes of {shape:?}")))?;
    if g.shape(y) != out.as_slice() {
        return Err(Error::Graph(format!("{label}: output shape {:?}, permute gives {out:?}", g.shape(y))));
    }
    if g.dtype(x) != DType::F32 || g.dtype(y) != DType::F32 {
        return Err(Error::Graph(format!("{label}: permute takes f32 tensors")));
    }
    let n = numel(&out);
    let n32 = u32::try_from(n).map_err(|_| Error::Graph(format!("{label}: {n} elements exceed u32")))?;
    let mut in_strides = vec![0usize; shape.len()];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        in_strides[i] = acc;
        acc *= shape[i];
    }
    let strides: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
    let (dims, st) = collapse_dims(&out, &[strides]);
    let st = &st[0];

    // Batched 2-D transpose: y[b, r, c] = x[b, c, r], i.e. strides [R·C, 1, R] (b optional).
    let k = dims.len();
    let transpose = if (2..=3).contains(&k) && st[k - 2] == 1 && st[k - 1] == dims[k - 2] {
        let (r, c) = (dims[k - 2], dims[k - 1]);
        (k == 2 || st[0] == r * c).then_some((if k == 3 { dims[0] } else { 1 }, r, c))
    } else {
        None
    };
    let tiled = match variant {
        PermuteVariant::Auto => transpose.is_some_and(|(_, r, c)| r >= TILE as usize / 2 && c >= TILE as usize / 2),
        PermuteVariant::Gather => false,
        PermuteVariant::Tiled => {
            if transpose.is_none() {
                return Err(Error::Graph(format!(
                    "{label}: permute {perm:?} of {shape:?} is not a batched 2-D transpose"
                )));
            }
            true
        }
    };
    let (wg, per) = launch_shape(g.target().class);
    let shape4 = pad4(&dims, 1, label)?;
    let st4 = pad4(st, 0, label)?;
    let (entry, workgroups, rows, cols) = match (tiled, transpose) {
        (true, Some((b, r, c))) => {
            let wgs = [(r as u32).div_ceil(TILE), (c as u32).div_ceil(TILE), b as u32];
            if wgs.iter().any(|&w| w > g.max_workgroups_per_dim()) {
                return Err(Error::Graph(format!("{label}: transpose grid {wgs:?} too large")));
            }
            ("tile", wgs, r, c)
        }
        _ => ("main", g.grid_1d(n32.div_ceil(wg * per)), 0, 0),
    };
    // The tile entry runs TILE x (WG_T / TILE) invocations.
    let wg_def = if entry == "tile" { 256 } else { wg };
    let key = KernelKey::new(
        "permute",
        entry,
        vec![Define::U32("WG", wg_def), Define::U32("PER", per), Define::U32("TILE", TILE)],
    );
    let params =
        params(&PermuteParams { n: n32, rows: rows as u32, cols: cols as u32, _pad0: 0, shape: shape4, stride: st4 });
    let bindings = vec![
        Binding { slot: 1, tensor: x, access: Access::Read },
        Binding { slot: 2, tensor: y, access: Access::Write },
    ];
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops: 0, bytes: 8 * n as u64 })
}

/// CPU reference of [`permute`]: `x` of `shape`, output axis d = input axis `perm[d]`.
pub fn permute_reference(x: &[f32], shape: &[usize], perm: &[usize]) -> Vec<f32> {
    let out = permuted_shape(shape, perm).expect("not a permutation");
    let mut in_strides = vec![0usize; shape.len()];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        in_strides[i] = acc;
        acc *= shape[i];
    }
    let n = numel(&out);
    let mut y = Vec::with_capacity(n);
    let mut idx = vec![0usize; out.len()];
    for _ in 0..n {
        let o: usize = idx.iter().zip(perm).map(|(i, &p)| i * in_strides[p]).sum();
        y.push(x[o]);
        for d in (0..out.len()).rev() {
            idx[d] += 1;
            if idx[d] < out[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    y
}
