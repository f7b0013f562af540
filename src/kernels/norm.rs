//! Normalisations: LayerNorm over the last axis (`shaders/layer_norm.wgsl`) and the whole-tensor
//! GroupNorm(1, C) of ssr-head.md §0 "GN1" (`shaders/group_norm.wgsl`), with CPU references.

use crate::device::AdapterClass;
use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::elementwise::launch_shape;
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/layer_norm.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayerNormParams {
    rows: u32,
    c: u32,
    eps: f32,
    _pad0: u32,
}

/// `struct Params` of shaders/group_norm.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GroupNormParams {
    n_a: u32,
    n: u32,
    c_a: u32,
    c: u32,
    n_partials: u32,
    eps: f32,
    _pad: [u32; 2],
}

/// Workgroup size of the row reductions (power of two). A CPU rasteriser runs a workgroup as
/// loops over SIMD lanes with barriers between segments, so small workgroups with long
/// per-invocation runs are cheaper there.
pub(crate) fn reduce_wg(class: AdapterClass) -> u32 {
    match class {
        AdapterClass::Cpu => 16,
        AdapterClass::Gpu => 128,
    }
}

fn check_vec(g: &Graph, label: &str, what: &str, t: Option<TensorId>, c: usize) -> Result<()> {
    if let Some(t) = t {
        if g.shape(t) != [c] {
            return Err(Error::Graph(format!("{label}: {what} shape {:?}, expected [{c}]", g.shape(t))));
        }
        if g.dtype(t) != DType::F32 {
            return Err(Error::Graph(format!("{label}: {what} must be f32")));
        }
    }
    Ok(())
}

fn check_x(g: &Graph, label: &str, x: TensorId) -> Result<(usize, usize)> {
    let s = g.shape(x);
    if s.is_empty() || numel(s) == 0 {
        return Err(Error::Graph(format!("{label}: cannot normalise a tensor of shape {s:?}")));
    }
    if g.dtype(x) != DType::F32 {
        return Err(Error::Graph(format!("{label}: input must be f32")));
    }
    let c = *s.last().unwrap();
    let rows = numel(s) / c;
    if u32::try_from(numel(s)).is_err() {
        return Err(Error::Graph(format!("{label}: {} elements exceed u32", numel(s))));
    }
    Ok((rows, c))
}

/// LayerNorm over the last axis of `x` ([..., C]): `(x − μ)/sqrt(σ² + eps)·γ + β` with biased σ²;
/// `gamma`/`beta` ([C]) optional. Returns a tensor of x's shape.
pub fn layer_norm(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    gamma: Option<TensorId>,
    beta: Option<TensorId>,
    eps: f32,
) -> Result<TensorId> {
    let (rows, c) = check_x(g, label, x)?;
    let y = g.tensor(label, &g.shape(x).to_vec(), DType::F32);
    check_vec(g, label, "gamma", gamma, c)?;
    check_vec(g, label, "beta", beta, c)?;
    let wg = if g.target().class == AdapterClass::Cpu { 8 } else { reduce_wg(g.target().class) };
    let key = KernelKey::new(
        "layer_norm",
        "main",
        vec![
            Define::U32("WG", wg),
            Define::Bool("HAS_GAMMA", gamma.is_some()),
            Define::Bool("HAS_BETA", beta.is_some()),
            Define::Bool("VEC4", c.is_multiple_of(4)),
        ],
    );
    let params = params(&LayerNormParams { rows: rows as u32, c: c as u32, eps, _pad0: 0 });
    let ph = g.placeholder();
    let bindings = vec![
        Binding { slot: 1, tensor: x, access: Access::Read },
        Binding { slot: 2, tensor: gamma.unwrap_or(ph), access: Access::Read },
        Binding { slot: 3, tensor: beta.unwrap_or(ph), access: Access::Read },
        Binding { slot: 4, tensor: y, access: Access::Write },
    ];
    let workgroups = g.grid_1d(rows as u32);
    let n = (rows * c) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops: 8 * n, bytes: 8 * n })?;
    Ok(y)
}

/// CPU reference of [`layer_norm`] (f64): `x` is [rows, c] row-major.
pub fn layer_norm_reference(x: &[f32], c: usize, gamma: Option<&[f32]>, beta: Option<&[f32]>, eps: f32) -> Vec<f32> {
    let mut y = Vec::with_capacity(x.len());
    for row in x.chunks(c) {
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / c as f64;
        let rstd = 1.0 / (var + eps as f64).sqrt();
        for (j, &v) in row.iter().enumerate() {
            let mut o = (v as f64 - mean) * rstd;
            if let Some(gm) = gamma {
                o *= gm[j] as f64;
            }
            if let Some(b) = beta {
                o += b[j] as f64;
            }
            y.push(o as f32);
        }
    }
    y
}

/// GroupNorm(1, C) over all values of `x` ([..., C], channels last): one mean, one biased
/// variance over every element, then the per-channel affine with `gamma`/`beta` ([C], optional).
/// Three dispatches (partial statistics → combine → normalise). Returns a tensor of x's shape.
pub fn group_norm1(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    gamma: Option<TensorId>,
    beta: Option<TensorId>,
    eps: f32,
) -> Result<TensorId> {
    let (rows, c) = check_x(g, label, x)?;
    let shape = g.shape(x).to_vec();
    check_vec(g, label, "gamma", gamma, c)?;
    check_vec(g, label, "beta", beta, c)?;
    let y = g.tensor(label, &shape, DType::F32);
    group_norm_dispatches(g, label, x, None, rows, c, c, gamma, beta, eps, y)?;
    Ok(y)
}

/// GroupNorm(1, CA + CB) of the channel concatenation `concat(a, b)` of a [L, CA] and b [L, CB]
/// (leading dimensions equal), without materialising the concatenation. Returns [..., CA + CB].
pub fn group_norm1_concat(
    g: &mut Graph,
    label: &str,
    a: TensorId,
    b: TensorId,
    gamma: Option<TensorId>,
    beta: Option<TensorId>,
    eps: f32,
) -> Result<TensorId> {
    let (rows, ca) = check_x(g, label, a)?;
    let (rows_b, cb) = check_x(g, label, b)?;
    let (sa, sb) = (g.shape(a).to_vec(), g.shape(b).to_vec());
    if sa.len() != sb.len() || sa[..sa.len() - 1] != sb[..sb.len() - 1] || rows != rows_b {
        return Err(Error::Graph(format!("{label}: cannot concatenate {sa:?} and {sb:?} along the last axis")));
    }
    let c = ca + cb;
    check_vec(g, label, "gamma", gamma, c)?;
    check_vec(g, label, "beta", beta, c)?;
    let mut shape = sa.clone();
    *shape.last_mut().unwrap() = c;
    if u32::try_from(rows * c).is_err() {
        return Err(Error::Graph(format!("{label}: {} elements exceed u32", rows * c)));
    }
    let y = g.tensor(label, &shape, DType::F32);
    group_norm_dispatches(g, label, a, Some(b), rows, ca, c, gamma, beta, eps, y)?;
    Ok(y)
}

#[allow(clippy::too_many_arguments)]
fn group_norm_dispatches(
    g: &mut Graph,
    label: &str,
    a: TensorId,
    b: Option<TensorId>,
    rows: usize,
    ca: usize,
    c: usize,
    gamma: Option<TensorId>,
    beta: Option<TensorId>,
    eps: f32,
    y: TensorId,
) -> Result<()> {
    let (wg, per) = launch_shape(g.target().class);
    let n = rows * c;
    let n_a = rows * ca;
    let chunk = (wg * per) as usize;
    let n_partials = n.div_ceil(chunk);
    // Quads where every channel run is whole quads (the concatenation boundary included).
    let lanes = if ca.is_multiple_of(4) && c.is_multiple_of(4) && per.is_multiple_of(4) { 4 } else { 1 };
    let defines = |entry_wg: u32| {
        vec![
            Define::U32("WG", entry_wg),
            Define::U32("PER", per),
            Define::Bool("VEC4", lanes == 4),
            Define::Bool("TWO", b.is_some()),
            Define::Bool("HAS_GAMMA", gamma.is_some()),
            Define::Bool("HAS_BETA", beta.is_some()),
        ]
    };
    let params = params(&GroupNormParams {
        n_a: (n_a / lanes) as u32,
        n: (n / lanes) as u32,
        c_a: (ca / lanes) as u32,
        c: (c / lanes) as u32,
        n_partials: n_partials as u32,
        eps,
        _pad: [0; 2],
    });
    let ph = g.placeholder();
    let xb = b.unwrap_or(ph);
    let partials = g.tensor(&format!("{label} partial stats"), &[n_partials * 4], DType::F32);
    let stats = g.tensor(&format!("{label} stats"), &[4], DType::F32);

    let workgroups = g.grid_1d(n_partials as u32);
    g.dispatch(
        &format!("{label} (partial)"),
        Dispatch {
            key: KernelKey::new("group_norm", "partial", defines(wg)),
            params: params.clone(),
            bindings: vec![
                Binding { slot: 1, tensor: a, access: Access::Read },
                Binding { slot: 2, tensor: xb, access: Access::Read },
                Binding { slot: 5, tensor: partials, access: Access::Write },
            ],
            workgroups,
            flops: 4 * n as u64,
            bytes: 4 * n as u64,
        },
    )?;
    g.dispatch(
        &format!("{label} (combine)"),
        Dispatch {
            key: KernelKey::new("group_norm", "combine", defines(wg)),
            params: params.clone(),
            bindings: vec![
                Binding { slot: 5, tensor: partials, access: Access::Read },
                Binding { slot: 6, tensor: stats, access: Access::Write },
            ],
            workgroups: [1, 1, 1],
            flops: 10 * n_partials as u64,
            bytes: 16 * n_partials as u64,
        },
    )?;
    let workgroups = g.grid_1d(n_partials as u32);
    g.dispatch(
        label,
        Dispatch {
            key: KernelKey::new("group_norm", "normalize", defines(wg)),
            params,
            bindings: vec![
                Binding { slot: 1, tensor: a, access: Access::Read },
                Binding { slot: 2, tensor: xb, access: Access::Read },
                Binding { slot: 3, tensor: gamma.unwrap_or(ph), access: Access::Read },
                Binding { slot: 4, tensor: beta.unwrap_or(ph), access: Access::Read },
                Binding { slot: 6, tensor: stats, access: Access::Read },
                Binding { slot: 7, tensor: y, access: Access::Write },
            ],
            workgroups,
            flops: 4 * n as u64,
            bytes: 8 * n as u64,
        },
    )
}

/// CPU reference of [`group_norm1`] (f64, two-pass): `x` is [L, c] row-major.
pub fn group_norm1_reference(x: &[f32], c: usize, gamma: Option<&[f32]>, beta: Option<&[f32]>, eps: f32) -> Vec<f32> {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let rstd = 1.0 / (var + eps as f64).sqrt();
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let j = i % c;
            let mut o = (v as f64 - mean) * rstd;
            if let Some(gm) = gamma {
                o *= gm[j] as f64;
            }
            if let Some(b) = beta {
                o += b[j] as f64;
            }
            o as f32
        })
        .collect()
}

/// Channel concatenation of a [L, ca] and b [L, cb] (for the reference of
/// [`group_norm1_concat`]).
pub fn concat_last_reference(a: &[f32], ca: usize, b: &[f32], cb: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    for (ra, rb) in a.chunks(ca).zip(b.chunks(cb)) {
        out.extend_from_slice(ra);
        out.extend_from_slice(rb);
    }
    out
}
