//! Row softmax over the last axis with an optional pre-scale (`shaders/softmax.wgsl`).

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::norm::reduce_wg;
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/softmax.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SoftmaxParams {
    rows: u32,
    len: u32,
    scale: f32,
    _pad0: u32,
}

/// Rows at most this long get one invocation per row; longer rows one workgroup per row.
pub const SHORT_ROW_MAX: usize = 64;

/// How rows are mapped to invocations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SoftmaxVariant {
    /// Pick by row length ([`SHORT_ROW_MAX`]).
    Auto,
    /// One workgroup per row, tree-combined (long rows).
    WorkgroupPerRow,
    /// One invocation per row (short rows).
    ThreadPerRow,
}

/// `y = softmax(scale · x)` over the last axis (max-subtracted). Returns a tensor of x's shape.
pub fn softmax(g: &mut Graph, label: &str, x: TensorId, scale: f32) -> Result<TensorId> {
    softmax_variant(g, label, x, scale, SoftmaxVariant::Auto)
}

/// [`softmax`] with an explicit row mapping (tests and benchmarks).
pub fn softmax_variant(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    scale: f32,
    variant: SoftmaxVariant,
) -> Result<TensorId> {
    let shape = g.shape(x).to_vec();
    let y = g.tensor(label, &shape, DType::F32);
    softmax_into(g, label, x, scale, variant, y)?;
    Ok(y)
}

/// As [`softmax_variant`], writing into an existing `y` of x's shape.
pub fn softmax_into(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    scale: f32,
    variant: SoftmaxVariant,
    y: TensorId,
) -> Result<()> {
    let shape = g.shape(x).to_vec();
    if shape.is_empty() || numel(&shape) == 0 {
        return Err(Error::Graph(format!("{label}: softmax of a tensor of shape {shape:?}")));
    }
    if g.dtype(x) != DType::F32 || g.dtype(y) != DType::F32 {
        return Err(Error::Graph(format!("{label}: softmax takes f32 tensors")));
    }
    if g.shape(y) != shape.as_slice() {
        return Err(Error::Graph(format!("{label}: output shape {:?}, expected {shape:?}", g.shape(y))));
    }
    if u32::try_from(numel(&shape)).is_err() {
        return Err(Error::Graph(format!("{label}: {} elements exceed u32", numel(&shape))));
    }
    let len = *shape.last().unwrap();
    let rows = numel(&shape) / len;
    let per_thread = match variant {
        SoftmaxVariant::Auto => len <= SHORT_ROW_MAX,
        SoftmaxVariant::WorkgroupPerRow => false,
        SoftmaxVariant::ThreadPerRow => true,
    };
    let wg = if per_thread { 64 } else { reduce_wg(g.target().class) };
    let (entry, groups) = if per_thread { ("row_thread", (rows as u32).div_ceil(wg)) } else { ("row_wg", rows as u32) };
    let key = KernelKey::new("softmax", entry, vec![Define::U32("WG", wg)]);
    let params = params(&SoftmaxParams { rows: rows as u32, len: len as u32, scale, _pad0: 0 });
    let bindings = vec![
        Binding { slot: 1, tensor: x, access: Access::Read },
        Binding { slot: 2, tensor: y, access: Access::Write },
    ];
    let workgroups = g.grid_1d(groups);
    let n = numel(&shape) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops: 6 * n, bytes: 8 * n })
}

/// CPU reference of [`softmax`] (f64): rows of length `len`.
pub fn softmax_reference(x: &[f32], len: usize, scale: f32) -> Vec<f32> {
    let mut y = Vec::with_capacity(x.len());
    for row in x.chunks(len) {
        let v: Vec<f64> = row.iter().map(|&a| scale as f64 * a as f64).collect();
        let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = v.iter().map(|&a| (a - m).exp()).sum();
        y.extend(v.iter().map(|&a| ((a - m).exp() / s) as f32));
    }
    y
}
