//! Max-pooling over NHWC feature maps (`shaders/max_pool.wgsl`) and its CPU reference.

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch};
use crate::kernels::conv::{out_size, FeatureMap, Layout};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;

/// `struct Params` of shaders/max_pool.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MaxPoolParams {
    total: u32,
    c: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    _pad: [u32; 2],
}

const WG: u32 = 64;

/// `win`×`win` max-pool with `stride` and `pad` (padding acts as −∞, as in PyTorch) of an NHWC
/// map. ResNet's stem uses 3×3 / 2 / pad 1. The output has the input's element type (f32 or f16).
pub fn max_pool2d(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    win: usize,
    stride: usize,
    pad: usize,
) -> Result<FeatureMap> {
    if x.layout != Layout::Nhwc {
        return Err(Error::Graph(format!("{label}: max_pool2d takes an NHWC map")));
    }
    if pad >= win {
        return Err(Error::Graph(format!("{label}: pad {pad} must be smaller than the window {win}")));
    }
    x.check_shape(g, label)?;
    let ho = out_size(x.h, win, stride, pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let wo = out_size(x.w, win, stride, pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let total = x.n * ho * wo * x.c;
    let dtype = g.dtype(x.id);
    // In the kernel's elements: channel quads where C % 4 == 0.
    let lanes = if x.c.is_multiple_of(4) { 4 } else { 1 };
    let (units, c_units) = (total / lanes, x.c / lanes);
    let y = g.tensor(label, &FeatureMap::graph_shape(Layout::Nhwc, x.n, ho, wo, x.c), dtype);
    let key = KernelKey::new(
        "max_pool",
        "main",
        vec![
            Define::U32("WIN", win as u32),
            Define::U32("STRIDE", stride as u32),
            Define::I32("PAD", pad as i32),
            Define::Type("X_T", dtype),
            Define::Bool("VEC4", lanes == 4),
        ],
    );
    let params = params(&MaxPoolParams {
        total: units as u32,
        c: c_units as u32,
        h: x.h as u32,
        w: x.w as u32,
        ho: ho as u32,
        wo: wo as u32,
        _pad: [0; 2],
    });
    let bindings = vec![
        Binding { slot: 1, tensor: x.id, access: Access::Read },
        Binding { slot: 2, tensor: y, access: Access::Write },
    ];
    let workgroups = g.grid_1d((units as u32).div_ceil(WG));
    let flops = (total * win * win) as u64;
    let bytes = (dtype.size() * (x.numel() + total)) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops, bytes })?;
    Ok(FeatureMap { id: y, n: x.n, h: ho, w: wo, c: x.c, layout: Layout::Nhwc })
}

/// The strided subsample `y[n, oy, ox, c] = x[n, oy·stride, ox·stride, c]` of an NHWC map, copied
/// bit for bit (NaN and −0.0 included): the max-pool kernel with a 1×1 window. On CPU adapters a
/// 1×1 convolution of stride > 1 runs as this and a GEMM (`conv2d::conv2d`).
pub fn subsample(g: &mut Graph, label: &str, x: FeatureMap, stride: usize) -> Result<FeatureMap> {
    max_pool2d(g, label, x, 1, stride, 0)
}

/// CPU reference of [`max_pool2d`] on an NHWC map `[n, h, w, c]`.
pub fn max_pool_reference(
    x: &[f32],
    (n, h, w, c): (usize, usize, usize, usize),
    win: usize,
    stride: usize,
    pad: usize,
) -> Vec<f32> {
    let ho = (h + 2 * pad - win) / stride + 1;
    let wo = (w + 2 * pad - win) / stride + 1;
    let mut out = vec![f32::NEG_INFINITY; n * ho * wo * c];
    for b in 0..n {
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..win {
                    for kx in 0..win {
                        let iy = (oy * stride + ky) as isize - pad as isize;
                        let ix = (ox * stride + kx) as isize - pad as isize;
                        if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                            continue;
                        }
                        for ch in 0..c {
                            let v = x[((b * h + iy as usize) * w + ix as usize) * c + ch];
                            let o = &mut out[((b * ho + oy) * wo + ox) * c + ch];
                            if v > *o {
                                *o = v;
                            }
                        }
                    }
                }
            }
        }
    }
    out
}
