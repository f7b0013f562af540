//! Element-wise kernels (`shaders/elementwise.wgsl`): binary ops with NumPy broadcasting up to
//! 4-D (after collapsing), optionally followed by an activation, and unary activation / scale.
//!
//! `y = act(scale · op(a, b))` for binary ops, `y = act(scale · a)` for unary ones. Broadcast
//! dimensions get stride 0; adjacent dimensions that are contiguous in every operand are merged
//! on the host, so `[10000, 256] * [256]` runs as 2-D and same-shape ops as 1-D.

use crate::device::AdapterClass;
use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::activation::Activation;
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/elementwise.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ElementwiseParams {
    n: u32,
    scale: f32,
    _pad: [u32; 2],
    shape: [u32; 4],
    sa: [u32; 4],
    sb: [u32; 4],
}

/// The binary operation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
}

impl BinaryOp {
    fn code(self) -> u32 {
        match self {
            BinaryOp::Add => 0,
            BinaryOp::Sub => 1,
            BinaryOp::Mul => 2,
        }
    }

    /// CPU reference of the operation (f64).
    pub fn apply(self, a: f64, b: f64) -> f64 {
        match self {
            BinaryOp::Add => a + b,
            BinaryOp::Sub => a - b,
            BinaryOp::Mul => a * b,
        }
    }
}

/// Workgroup size and elements per invocation for an adapter class (CPU rasterisers want long
/// per-invocation runs; GPUs want many invocations).
pub(crate) fn launch_shape(class: AdapterClass) -> (u32, u32) {
    match class {
        AdapterClass::Cpu => (64, 16),
        AdapterClass::Gpu => (256, 4),
    }
}

/// NumPy broadcast of two shapes (right-aligned; each pair equal or one of them 1).
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
        let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return None;
        };
    }
    Some(out)
}

/// Element strides of `shape` read as `out` (right-aligned; 0 for broadcast dimensions).
pub fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let r = out.len();
    let mut s = vec![0; r];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        let oi = i + r - shape.len();
        s[oi] = if shape[i] == 1 { 0 } else { acc };
        acc *= shape[i];
    }
    s
}

/// Drop size-1 dimensions and merge adjacent dimensions that are contiguous in every operand.
/// Returns the collapsed shape (at least one dimension) and each operand's collapsed strides.
pub fn collapse_dims(shape: &[usize], strides: &[Vec<usize>]) -> (Vec<usize>, Vec<Vec<usize>>) {
    let mut dims: Vec<usize> = Vec::new();
    let mut st: Vec<Vec<usize>> = vec![Vec::new(); strides.len()];
    for i in 0..shape.len() {
        if shape[i] == 1 {
            continue;
        }
        let mergeable = !dims.is_empty() && strides.iter().zip(&st).all(|(s, c)| *c.last().unwrap() == s[i] * shape[i]);
        if mergeable {
            *dims.last_mut().unwrap() *= shape[i];
            for (s, c) in strides.iter().zip(st.iter_mut()) {
                *c.last_mut().unwrap() = s[i];
            }
        } else {
            dims.push(shape[i]);
            for (s, c) in strides.iter().zip(st.iter_mut()) {
                c.push(s[i]);
            }
        }
    }
    if dims.is_empty() {
        dims.push(1);
        for c in st.iter_mut() {
            c.push(0);
        }
    }
    (dims, st)
}

/// Left-pad a collapsed shape/stride list to exactly 4 entries (error past 4).
pub(crate) fn pad4(v: &[usize], fill: usize, what: &str) -> Result<[u32; 4]> {
    if v.len() > 4 {
        return Err(Error::Graph(format!("{what}: {} dimensions after collapsing, at most 4 supported", v.len())));
    }
    let mut o = [fill as u32; 4];
    for (i, &x) in v.iter().enumerate() {
        o[4 - v.len() + i] = u32::try_from(x).map_err(|_| Error::Graph(format!("{what}: size {x} exceeds u32")))?;
    }
    Ok(o)
}

fn check_f32(g: &Graph, label: &str, ids: &[TensorId]) -> Result<()> {
    for &t in ids {
        if g.dtype(t) != DType::F32 {
            return Err(Error::Graph(format!(
                "{label}: '{}' is {:?}, element-wise kernels take f32",
                g.name(t),
                g.dtype(t)
            )));
        }
    }
    Ok(())
}

/// `y = act(op(a, b))` with NumPy broadcasting. Returns y of the broadcast shape.
pub fn binary(g: &mut Graph, label: &str, op: BinaryOp, a: TensorId, b: TensorId, act: Activation) -> Result<TensorId> {
    let (sa, sb) = (g.shape(a).to_vec(), g.shape(b).to_vec());
    let out = broadcast_shape(&sa, &sb)
        .ok_or_else(|| Error::Graph(format!("{label}: shapes {sa:?} and {sb:?} do not broadcast")))?;
    let y = g.tensor(label, &out, DType::F32);
    binary_into(g, label, op, a, b, act, y)?;
    Ok(y)
}

/// As [`binary`], writing into an existing tensor `y` of the broadcast shape.
pub fn binary_into(
    g: &mut Graph,
    label: &str,
    op: BinaryOp,
    a: TensorId,
    b: TensorId,
    act: Activation,
    y: TensorId,
) -> Result<()> {
    check_f32(g, label, &[a, b, y])?;
    let (sa, sb) = (g.shape(a).to_vec(), g.shape(b).to_vec());
    let out = broadcast_shape(&sa, &sb)
        .ok_or_else(|| Error::Graph(format!("{label}: shapes {sa:?} and {sb:?} do not broadcast")))?;
    if g.shape(y) != out.as_slice() {
        return Err(Error::Graph(format!(
            "{label}: output shape {:?}, broadcast of {sa:?} and {sb:?} is {out:?}",
            g.shape(y)
        )));
    }
    let strides = [broadcast_strides(&sa, &out), broadcast_strides(&sb, &out)];
    let (dims, st) = collapse_dims(&out, &strides);
    ew_dispatch(g, label, Some(op), a, Some(b), y, &dims, &st[0], &st[1], act, 1.0)
}

pub fn add(g: &mut Graph, label: &str, a: TensorId, b: TensorId) -> Result<TensorId> {
    binary(g, label, BinaryOp::Add, a, b, Activation::None)
}

pub fn sub(g: &mut Graph, label: &str, a: TensorId, b: TensorId) -> Result<TensorId> {
    binary(g, label, BinaryOp::Sub, a, b, Activation::None)
}

pub fn mul(g: &mut Graph, label: &str, a: TensorId, b: TensorId) -> Result<TensorId> {
    binary(g, label, BinaryOp::Mul, a, b, Activation::None)
}

/// `y = act(a + b)` (e.g. residual add + ReLU).
pub fn add_act(g: &mut Graph, label: &str, a: TensorId, b: TensorId, act: Activation) -> Result<TensorId> {
    binary(g, label, BinaryOp::Add, a, b, act)
}

/// `y = act(scale · x)`, same shape as x.
pub fn unary(g: &mut Graph, label: &str, x: TensorId, act: Activation, scale: f32) -> Result<TensorId> {
    let shape = g.shape(x).to_vec();
    let y = g.tensor(label, &shape, DType::F32);
    unary_into(g, label, x, act, scale, y)?;
    Ok(y)
}

/// As [`unary`], writing into an existing tensor `y` with x's element count.
pub fn unary_into(g: &mut Graph, label: &str, x: TensorId, act: Activation, scale: f32, y: TensorId) -> Result<()> {
    check_f32(g, label, &[x, y])?;
    let n = numel(g.shape(x));
    if numel(g.shape(y)) != n {
        return Err(Error::Graph(format!("{label}: output shape {:?} for input {:?}", g.shape(y), g.shape(x))));
    }
    ew_dispatch(g, label, None, x, None, y, &[n], &[1], &[0], act, scale)
}

/// `y = act(x)`.
pub fn activation(g: &mut Graph, label: &str, x: TensorId, act: Activation) -> Result<TensorId> {
    unary(g, label, x, act, 1.0)
}

/// `y = s · x`.
pub fn scale(g: &mut Graph, label: &str, x: TensorId, s: f32) -> Result<TensorId> {
    unary(g, label, x, Activation::None, s)
}

#[allow(clippy::too_many_arguments)]
fn ew_dispatch(
    g: &mut Graph,
    label: &str,
    op: Option<BinaryOp>,
    a: TensorId,
    b: Option<TensorId>,
    y: TensorId,
    dims: &[usize],
    sa: &[usize],
    sb: &[usize],
    act: Activation,
    scale: f32,
) -> Result<()> {
    let n = numel(dims);
    let n32 = u32::try_from(n).map_err(|_| Error::Graph(format!("{label}: {n} elements exceed u32")))?;
    let (wg, per) = launch_shape(g.target().class);
    let shape = pad4(dims, 1, label)?;
    let sa4 = pad4(sa, 0, label)?;
    let sb4 = pad4(sb, 0, label)?;
    let key = KernelKey::new(
        "elementwise",
        "main",
        vec![
            Define::U32("WG", wg),
            Define::U32("PER", per),
            Define::Bool("BINARY", op.is_some()),
            Define::U32("OP", op.map_or(0, |o| o.code())),
            Define::U32("ACT", act.code()),
        ],
    );
    let params = params(&ElementwiseParams { n: n32, scale, _pad: [0; 2], shape, sa: sa4, sb: sb4 });
    let ph = g.placeholder();
    let bindings = vec![
        Binding { slot: 1, tensor: a, access: Access::Read },
        Binding { slot: 2, tensor: b.unwrap_or(ph), access: Access::Read },
        Binding { slot: 3, tensor: y, access: Access::Write },
    ];
    let groups = n32.div_ceil(wg * per);
    let workgroups = g.grid_1d(groups);
    let reads = numel(g.shape(a)) + b.map_or(0, |b| numel(g.shape(b)));
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops: n as u64, bytes: 4 * (reads + n) as u64 })
}

/// CPU reference of [`binary`]: `act(op(a, b))` with broadcasting (f64 arithmetic).
pub fn binary_reference(
    a: &[f32],
    a_shape: &[usize],
    b: &[f32],
    b_shape: &[usize],
    op: BinaryOp,
    act: Activation,
) -> Vec<f32> {
    let out = broadcast_shape(a_shape, b_shape).expect("shapes do not broadcast");
    let sa = broadcast_strides(a_shape, &out);
    let sb = broadcast_strides(b_shape, &out);
    let n = numel(&out);
    let mut y = Vec::with_capacity(n);
    let mut idx = vec![0usize; out.len()];
    for _ in 0..n {
        let oa: usize = idx.iter().zip(&sa).map(|(i, s)| i * s).sum();
        let ob: usize = idx.iter().zip(&sb).map(|(i, s)| i * s).sum();
        y.push(act.apply(op.apply(a[oa] as f64, b[ob] as f64)) as f32);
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

/// CPU reference of [`unary`]: `act(scale · x)`.
pub fn unary_reference(x: &[f32], act: Activation, scale: f32) -> Vec<f32> {
    x.iter().map(|&v| act.apply(scale as f64 * v as f64) as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_and_collapse() {
        assert_eq!(broadcast_shape(&[10000, 256], &[256]), Some(vec![10000, 256]));
        assert_eq!(broadcast_shape(&[6, 240, 256], &[6, 1, 256]), Some(vec![6, 240, 256]));
        assert_eq!(broadcast_shape(&[3, 1], &[1, 4]), Some(vec![3, 4]));
        assert_eq!(broadcast_shape(&[3], &[4]), None);
        let out = vec![10000, 256];
        let s = [broadcast_strides(&[10000, 256], &out), broadcast_strides(&[256], &out)];
        assert_eq!(collapse_dims(&out, &s), (vec![10000, 256], vec![vec![256, 1], vec![0, 1]]));
        let out = vec![2, 3, 4, 5, 6];
        let s = [broadcast_strides(&out, &out), broadcast_strides(&out, &out)];
        assert_eq!(collapse_dims(&out, &s), (vec![720], vec![vec![1], vec![1]]));
        let out = vec![6, 240, 256];
        let s = [broadcast_strides(&out, &out), broadcast_strides(&[6, 1, 256], &out)];
        assert_eq!(collapse_dims(&out, &s), (vec![6, 240, 256], vec![vec![61440, 256, 1], vec![256, 0, 1]]));
        assert_eq!(collapse_dims(&[1, 1], &[vec![0, 0]]), (vec![1], vec![vec![0]]));
    }
}
