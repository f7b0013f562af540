//! The patch matrix of a convolution (`shaders/im2col.wgsl`) and its CPU reference. On CPU
//! adapters a strided k×k conv runs as this and a GEMM (`conv2d::conv2d`): the GEMM's variants are
//! compiled for the frame anyway, and a conv variant of their size costs lavapipe seconds of JIT at
//! a cold start (docs/perf.md, session 20).

use std::ops::Range;

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::conv::{map_index, out_size, FeatureMap, Layout};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;

/// `struct Params` of shaders/im2col.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Im2colParams {
    total: u32,
    kq: u32,
    k: u32,
    cin: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    kw: u32,
    stride: u32,
    pad: i32,
    img0: u32,
    nchw: u32,
    _pad: [u32; 3],
}

const WG: u32 = 64;

/// A conv window: `kh`×`kw` taps, `stride`, zero padding `pad`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
}

/// The columns of the patch matrix of a conv with K = `k`: K rounded up to a multiple of 4 (the
/// GEMM's quad loads), the extra columns zero.
pub fn padded_k(k: usize) -> usize {
    k.div_ceil(4) * 4
}

/// The patch matrix `[images.len()·H_out·W_out, kp]` of map `x` (NHWC or NCHW) under window `win`,
/// for the images `images` of `x`: row m holds output pixel m's taps in the conv kernel's K order
/// (`(ky·KW + kx)·C_in + ci`), zeros outside the map and in the columns past K = KH·KW·C_in; `kp`
/// is a multiple of 4 and at least K. Values are copied bit for bit, in `x`'s element type.
pub fn im2col(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    win: Window,
    kp: usize,
    images: Range<usize>,
) -> Result<TensorId> {
    let k = win.kh * win.kw * x.c;
    if kp < k || !kp.is_multiple_of(4) {
        return Err(Error::Graph(format!("{label}: {kp} patch columns for K = {k}: need a multiple of 4, at least K")));
    }
    if images.is_empty() || images.end > x.n {
        return Err(Error::Graph(format!("{label}: images {images:?} of a map of {} images", x.n)));
    }
    x.check_shape(g, label)?;
    let ho = out_size(x.h, win.kh, win.stride, win.pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let wo = out_size(x.w, win.kw, win.stride, win.pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let m = images.len() * ho * wo;
    let total = m * kp / 4;
    for (what, v) in [("patch matrix", m * kp), ("input", x.numel())] {
        if v >= u32::MAX as usize / 2 {
            return Err(Error::Graph(format!("{label}: {what} of {v} elements exceeds the kernel's u32 indexing")));
        }
    }
    let dtype = g.dtype(x.id);
    let vec4_x = x.layout == Layout::Nhwc && x.c.is_multiple_of(4);
    let y = g.tensor(label, &[m, kp], dtype);
    let key = KernelKey::new("im2col", "main", vec![Define::Bool("VEC4_X", vec4_x), Define::Type("X_T", dtype)]);
    let params = params(&Im2colParams {
        total: total as u32,
        kq: (kp / 4) as u32,
        k: k as u32,
        cin: x.c as u32,
        h: x.h as u32,
        w: x.w as u32,
        ho: ho as u32,
        wo: wo as u32,
        kw: win.kw as u32,
        stride: win.stride as u32,
        pad: win.pad as i32,
        img0: images.start as u32,
        nchw: (x.layout == Layout::Nchw) as u32,
        _pad: [0; 3],
    });
    let bindings = vec![
        Binding { slot: 1, tensor: x.id, access: Access::Read },
        Binding { slot: 2, tensor: y, access: Access::Write },
    ];
    let workgroups = g.grid_1d((total as u32).div_ceil(WG));
    let bytes = (dtype.size() * (x.numel() / x.n * images.len() + m * kp)) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops: 0, bytes })?;
    Ok(y)
}

/// A row-major matrix `[rows, cols]` with zero columns appended up to `kp` (a multiple of 4, at
/// least `cols`): [`im2col`] of the matrix as `rows` 1×1 images of `cols` channels.
pub fn pad_columns(g: &mut Graph, label: &str, a: TensorId, kp: usize) -> Result<TensorId> {
    let s = g.shape(a).to_vec();
    if s.len() != 2 {
        return Err(Error::Graph(format!("{label}: expected a matrix [rows, cols], got {s:?}")));
    }
    let fm = FeatureMap { id: a, n: s[0], h: 1, w: 1, c: s[1], layout: Layout::Nhwc };
    im2col(g, label, fm, Window { kh: 1, kw: 1, stride: 1, pad: 0 }, kp, 0..s[0])
}

/// CPU reference of [`im2col`] over all images: `x` in `layout`, of dimensions `(n, h, w, c)`.
pub fn im2col_reference(
    x: &[f32],
    layout: Layout,
    (n, h, w, c): (usize, usize, usize, usize),
    win: Window,
    kp: usize,
) -> Vec<f32> {
    let ho = (h + 2 * win.pad - win.kh) / win.stride + 1;
    let wo = (w + 2 * win.pad - win.kw) / win.stride + 1;
    assert_eq!(x.len(), n * h * w * c, "input length");
    let mut out = vec![0f32; n * ho * wo * kp];
    for b in 0..n {
        for oy in 0..ho {
            for ox in 0..wo {
                let row = &mut out[((b * ho + oy) * wo + ox) * kp..][..kp];
                for ky in 0..win.kh {
                    for kx in 0..win.kw {
                        let iy = (oy * win.stride + ky) as isize - win.pad as isize;
                        let ix = (ox * win.stride + kx) as isize - win.pad as isize;
                        if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                            continue;
                        }
                        for ci in 0..c {
                            row[(ky * win.kw + kx) * c + ci] =
                                x[map_index(layout, (h, w, c), b, iy as usize, ix as usize, ci)];
                        }
                    }
                }
            }
        }
    }
    out
}
