//! Winograd convolution F(m×m, 3×3) for the stride-1 3×3 convs (Lavin & Gray 2016): three
//! dispatches instead of one implicit GEMM, with m = 2 (4×4 input tiles, 16 transformed
//! positions) or m = 4 (6×6 tiles, 36 positions):
//!
//! 1. **Input transform** (`shaders/winograd_input.wgsl`): every m×m output tile reads its
//!    (m+2)×(m+2) input patch d (zero padding past the image's edges, so any H and W work) and
//!    writes V = Bᵀ·d·B, laid out `V[ξ][tile][C_in]` (ξ = the α² = (m+2)² transformed positions).
//! 2. **Batched GEMM**, the register-tiled matmul with the batch along workgroup z:
//!    `M[ξ] = V[ξ] · U[ξ]ᵀ` (`[tiles, C_in] · [C_out, C_in]ᵀ`), where `U[ξ][C_out][C_in]` = G·g·Gᵀ
//!    is the weight transform, computed once at load in f64 ([`transform_weights`]).
//! 3. **Output transform** (`shaders/winograd_output.wgsl`): Y = Aᵀ·M·A per tile, with the conv
//!    epilogue fused: `act(Y + bias + residual)` (the residual joins before the activation, as in
//!    [`crate::kernels::conv2d`]), NHWC or NCHW output.
//!
//! The GEMM does 2·α²·tiles·C_in·C_out FLOPs against the direct conv's 2·9·m²·tiles·C_in·C_out:
//! 2.25× fewer for m = 2, 4× for m = 4, at the price of the transforms (linear in C) and of a
//! larger fp32 error for m = 4 (its transform coefficients reach 8 and 1/24). The transforms are
//! generated straight-line code (no loops: lavapipe's loop limiter, docs/perf.md) over vec4 channel
//! groups, so C_in and C_out must be multiples of 4; [`ConvAlgo::winograd_tile`] sends other convs
//! to the implicit GEMM.

use std::fmt::Write as _;

use crate::device::AdapterClass;
use crate::error::{Error, Result};
use crate::graph::{self, params, Access, Binding, Dispatch, TensorId};
use crate::kernels::conv::{out_size, Conv2dOptions, FeatureMap, Layout};
pub use crate::kernels::conv::{ConvAlgo, WinogradTile};
use crate::kernels::matmul::{matmul, Activation, BLayout, MatmulOptions};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::DType;

/// `struct Params` of shaders/winograd_input.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct WinogradInputParams {
    h: u32,
    w: u32,
    c4: u32,
    tiles_h: u32,
    tiles_w: u32,
    tiles: u32,
    _pad: [u32; 2],
}

/// `struct Params` of shaders/winograd_output.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct WinogradOutputParams {
    ho: u32,
    wo: u32,
    c4: u32,
    cout: u32,
    tiles_h: u32,
    tiles_w: u32,
    tiles: u32,
    _pad0: u32,
}

/// A small dense matrix of transform coefficients, row-major.
struct Mat {
    rows: usize,
    cols: usize,
    v: &'static [f64],
}

impl Mat {
    fn at(&self, r: usize, c: usize) -> f64 {
        self.v[r * self.cols + c]
    }
}

// F(2, 3), interpolation points 0, 1, -1 (and ∞).
#[rustfmt::skip]
const BT2: [f64; 16] = [
    1.0,  0.0, -1.0,  0.0,
    0.0,  1.0,  1.0,  0.0,
    0.0, -1.0,  1.0,  0.0,
    0.0,  1.0,  0.0, -1.0,
];
#[rustfmt::skip]
const G2: [f64; 12] = [
    1.0,  0.0, 0.0,
    0.5,  0.5, 0.5,
    0.5, -0.5, 0.5,
    0.0,  0.0, 1.0,
];
#[rustfmt::skip]
const AT2: [f64; 8] = [
    1.0, 1.0,  1.0,  0.0,
    0.0, 1.0, -1.0, -1.0,
];

// F(4, 3), interpolation points 0, ±1, ±2 (and ∞).
#[rustfmt::skip]
const BT4: [f64; 36] = [
    4.0,  0.0, -5.0,  0.0, 1.0, 0.0,
    0.0, -4.0, -4.0,  1.0, 1.0, 0.0,
    0.0,  4.0, -4.0, -1.0, 1.0, 0.0,
    0.0, -2.0, -1.0,  2.0, 1.0, 0.0,
    0.0,  2.0, -1.0, -2.0, 1.0, 0.0,
    0.0,  4.0,  0.0, -5.0, 0.0, 1.0,
];
#[rustfmt::skip]
const G4: [f64; 18] = [
    1.0 / 4.0,   0.0,         0.0,
    -1.0 / 6.0, -1.0 / 6.0,  -1.0 / 6.0,
    -1.0 / 6.0,  1.0 / 6.0,  -1.0 / 6.0,
    1.0 / 24.0,  1.0 / 12.0,  1.0 / 6.0,
    1.0 / 24.0, -1.0 / 12.0,  1.0 / 6.0,
    0.0,         0.0,         1.0,
];
#[rustfmt::skip]
const AT4: [f64; 24] = [
    1.0, 1.0,  1.0, 1.0,  1.0, 0.0,
    0.0, 1.0, -1.0, 2.0, -2.0, 0.0,
    0.0, 1.0,  1.0, 4.0,  4.0, 0.0,
    0.0, 1.0, -1.0, 8.0, -8.0, 1.0,
];

impl WinogradTile {
    /// Bᵀ (α × α).
    fn bt(self) -> Mat {
        match self {
            WinogradTile::F2 => Mat { rows: 4, cols: 4, v: &BT2 },
            WinogradTile::F4 => Mat { rows: 6, cols: 6, v: &BT4 },
        }
    }

    /// G (α × 3).
    fn g(self) -> Mat {
        match self {
            WinogradTile::F2 => Mat { rows: 4, cols: 3, v: &G2 },
            WinogradTile::F4 => Mat { rows: 6, cols: 3, v: &G4 },
        }
    }

    /// Aᵀ (m × α).
    fn at(self) -> Mat {
        match self {
            WinogradTile::F2 => Mat { rows: 2, cols: 4, v: &AT2 },
            WinogradTile::F4 => Mat { rows: 4, cols: 6, v: &AT4 },
        }
    }
}

/// The weight transform U[ξ][o][i] = (G·g[o][i]·Gᵀ)[ξ] of a 3×3 conv weight in the implicit
/// GEMM's layout `[C_out, 3, 3, C_in]` (after the BatchNorm fold), in f64, rounded once to f32.
/// Returns `[α², C_out, C_in]`: the batched NK operand of the Winograd GEMM.
pub fn transform_weights(w_ohwi: &[f32], cout: usize, cin: usize, tile: WinogradTile) -> Vec<f32> {
    assert_eq!(w_ohwi.len(), cout * 9 * cin, "3x3 weight length");
    let (g, a) = (tile.g(), tile.alpha());
    let mut u = vec![0f32; a * a * cout * cin];
    for o in 0..cout {
        for i in 0..cin {
            let k = |ky: usize, kx: usize| w_ohwi[((o * 3 + ky) * 3 + kx) * cin + i] as f64;
            // t = G·g (α × 3), then U = t·Gᵀ (α × α).
            let mut t = [[0f64; 3]; 6];
            for (r, row) in t.iter_mut().enumerate().take(a) {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|j| g.at(r, j) * k(j, c)).sum();
                }
            }
            for r in 0..a {
                for c in 0..a {
                    let v: f64 = (0..3).map(|j| t[r][j] * g.at(c, j)).sum();
                    u[((r * a + c) * cout + o) * cin + i] = v as f32;
                }
            }
        }
    }
    u
}

/// A linear combination `Σ coef·name` as WGSL over vec4 values, skipping zero coefficients, and
/// its arithmetic per vec4 lane (one add per extra term, one multiply per coefficient ≠ ±1).
fn lin_comb(terms: impl Iterator<Item = (f64, String)>) -> (String, u64) {
    let (mut s, mut ops) = (String::new(), 0u64);
    for (coef, name) in terms.filter(|(c, _)| *c != 0.0) {
        let mag = coef.abs();
        let term = if mag == 1.0 {
            name
        } else {
            ops += 1;
            format!("{mag:?} * {name}")
        };
        match (s.is_empty(), coef < 0.0) {
            (true, false) => s = term,
            (true, true) => s = format!("-{term}"),
            (false, neg) => {
                ops += 1;
                let _ = write!(s, " {} {term}", if neg { '-' } else { '+' });
            }
        }
    }
    if s.is_empty() {
        s = "vec4<f32>(0.0)".into();
    }
    (s, ops)
}

/// The input transform of one tile and channel group as straight-line WGSL (`//!gen transform`
/// of `shaders/winograd_input.wgsl`), and its FLOPs per channel.
fn input_transform_code(tile: WinogradTile) -> (String, u64) {
    let (bt, a) = (tile.bt(), tile.alpha());
    let (mut s, mut ops) = (String::new(), 0);
    for r in 0..a {
        for c in 0..a {
            let _ = writeln!(s, "    let d_{r}_{c} = load_x(img_base, iy0 + {r}, ix0 + {c}, cg);");
        }
    }
    // t = Bᵀ·d
    for r in 0..a {
        for c in 0..a {
            let (e, n) = lin_comb((0..a).map(|k| (bt.at(r, k), format!("d_{k}_{c}"))));
            ops += n;
            let _ = writeln!(s, "    let t_{r}_{c} = {e};");
        }
    }
    // V = t·B, stored per position ξ = r·α + c.
    for r in 0..a {
        for c in 0..a {
            let (e, n) = lin_comb((0..a).map(|k| (bt.at(c, k), format!("t_{r}_{k}"))));
            ops += n;
            let _ = writeln!(s, "    store_v({}u, tile, cg, {e});", r * a + c);
        }
    }
    debug_assert_eq!(bt.rows, a);
    (s, 4 * ops)
}

/// The output transform and fused epilogue of one tile and channel group (`//!gen transform` of
/// `shaders/winograd_output.wgsl`), and its FLOPs per channel (transform only).
fn output_transform_code(tile: WinogradTile) -> (String, u64) {
    let (at, a, m) = (tile.at(), tile.alpha(), tile.m());
    let (mut s, mut ops) = (String::new(), 0);
    for r in 0..a {
        for c in 0..a {
            let _ = writeln!(s, "    let m_{r}_{c} = load_m({}u, tile, cg);", r * a + c);
        }
    }
    // s = Aᵀ·M (m × α)
    for r in 0..m {
        for c in 0..a {
            let (e, n) = lin_comb((0..a).map(|k| (at.at(r, k), format!("m_{k}_{c}"))));
            ops += n;
            let _ = writeln!(s, "    let s_{r}_{c} = {e};");
        }
    }
    // Y = s·A, each output pixel through the epilogue.
    for r in 0..m {
        for c in 0..m {
            let (e, n) = lin_comb((0..a).map(|k| (at.at(c, k), format!("s_{r}_{k}"))));
            ops += n;
            let _ = writeln!(s, "    store_out(img, oy0 + {r}u, ox0 + {c}u, cg, {e} + b);");
        }
    }
    debug_assert_eq!(at.rows, m);
    (s, 4 * ops)
}

/// Invocations per workgroup of the transforms (one per tile and channel group).
fn transform_wg(class: AdapterClass) -> u32 {
    match class {
        AdapterClass::Cpu => 64,
        AdapterClass::Gpu => 128,
    }
}

/// FLOPs of the three dispatches of a Winograd conv: (input transform, GEMM, output transform).
pub fn winograd_flops(tile: WinogradTile, tiles: usize, cin: usize, cout: usize) -> (u64, u64, u64) {
    let (t, ci, co) = (tiles as u64, cin as u64, cout as u64);
    let gemm = 2 * tile.positions() as u64 * t * ci * co;
    let input = input_transform_code(tile).1 / 4 * t * ci;
    let output = output_transform_code(tile).1 / 4 * t * co;
    (input, gemm, output)
}

/// `y = act(conv3x3(x, w) + bias + residual)` with stride 1 and padding `opts.pad`, by Winograd
/// F(m×m, 3×3): `u` is the transformed weight `[α², C_out, C_in]` ([`transform_weights`]). The
/// epilogue, layouts and element types are those of [`crate::kernels::conv2d::conv2d`] (which
/// calls this when `opts.winograd` is set). The transformed input and the GEMM's output are
/// intermediates in the input's element type for F(2×2), f32 for F(4×4).
#[allow(clippy::too_many_arguments)]
pub fn conv3x3(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    u: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    opts: &Conv2dOptions,
    tile: WinogradTile,
) -> Result<FeatureMap> {
    let bad = |what: String| Error::Graph(format!("{label}: Winograd {}: {what}", tile.name()));
    if opts.kh != 3 || opts.kw != 3 || opts.stride != 1 {
        return Err(bad(format!("needs a 3x3 stride-1 conv, got {}x{} stride {}", opts.kh, opts.kw, opts.stride)));
    }
    if x.layout != Layout::Nhwc {
        return Err(bad("needs an NHWC input".into()));
    }
    let ho = out_size(x.h, 3, 1, opts.pad).map_err(|e| bad(e.to_string()))?;
    let wo = out_size(x.w, 3, 1, opts.pad).map_err(|e| bad(e.to_string()))?;
    let a2 = tile.positions();
    let us = g.shape(u).to_vec();
    if us.len() != 3 || us[0] != a2 || us[2] != x.c {
        return Err(bad(format!("transformed weight shape {us:?}, expected [{a2}, C_out, {}]", x.c)));
    }
    let cout = us[1];
    if x.c % 4 != 0 || cout % 4 != 0 {
        return Err(bad(format!("C_in ({}) and C_out ({cout}) must be multiples of 4", x.c)));
    }
    if g.shape(x.id) != FeatureMap::graph_shape(x.layout, x.n, x.h, x.w, x.c).as_slice() {
        return Err(bad(format!("input shape {:?} does not match {x:?}", g.shape(x.id))));
    }
    if let Some(b) = bias {
        if g.shape(b) != [cout] || g.dtype(b) != DType::F32 {
            let (shape, dtype) = (g.shape(b), g.dtype(b));
            return Err(bad(format!("bias shape {shape:?} ({dtype:?}), expected [{cout}] f32")));
        }
    }
    let out_shape = FeatureMap::graph_shape(opts.output, x.n, ho, wo, cout);
    if let Some(r) = residual {
        if g.shape(r) != out_shape.as_slice() {
            return Err(bad(format!("residual shape {:?}, expected {out_shape:?}", g.shape(r))));
        }
    }
    let m = tile.m();
    let (th, tw) = (ho.div_ceil(m), wo.div_ceil(m));
    let tiles = x.n * th * tw;
    for (what, v) in [("input", x.numel()), ("transformed input", a2 * tiles * x.c), ("GEMM output", a2 * tiles * cout)]
    {
        if v >= u32::MAX as usize / 2 {
            return Err(bad(format!("{what} = {v} elements exceeds the u32 indexing of the kernels")));
        }
    }
    // F(4×4)'s transforms amplify rounding (coefficients up to 8, 1/24): its intermediates stay
    // f32 (an f16 V and M measured 9e-3 against 5e-3 relative on the model's classes).
    let inter = match tile {
        WinogradTile::F2 => g.dtype(x.id),
        WinogradTile::F4 => DType::F32,
    };
    let (flops_in, _, flops_out) = winograd_flops(tile, tiles, x.c, cout);
    let wg = transform_wg(g.target().class);
    let size = |g: &Graph, t: TensorId| g.dtype(t).size();

    // 1. V = Bᵀ·d·B
    let v = g.tensor(&format!("{label} (winograd V)"), &[a2, tiles, x.c], inter);
    let (code, _) = input_transform_code(tile);
    let defines = vec![
        Define::U32("M", m as u32),
        Define::I32("PAD", opts.pad as i32),
        Define::U32("WG", wg),
        Define::Type("X_T", g.dtype(x.id)),
        Define::Type("V_T", inter),
    ];
    let key = KernelKey::new("winograd_input", "main", defines).with_generated("transform", code);
    let params = params(&WinogradInputParams {
        h: x.h as u32,
        w: x.w as u32,
        c4: (x.c / 4) as u32,
        tiles_h: th as u32,
        tiles_w: tw as u32,
        tiles: tiles as u32,
        _pad: [0; 2],
    });
    let bytes = (x.numel() * size(g, x.id) + a2 * tiles * x.c * inter.size()) as u64;
    let bindings = vec![
        Binding { slot: 1, tensor: x.id, access: Access::Read },
        Binding { slot: 2, tensor: v, access: Access::Write },
    ];
    let workgroups = g.grid_1d(((tiles * x.c / 4) as u32).div_ceil(wg));
    g.dispatch(
        &format!("{label} (winograd input)"),
        Dispatch { key, params, bindings, workgroups, flops: flops_in, bytes },
    )?;

    // 2. M[ξ] = V[ξ]·U[ξ]ᵀ, batched over ξ; the conv k×k class's tiles.
    let gemm_tiles = opts.tiles.unwrap_or_else(|| g.target().tiles.conv(cout, 3, 3));
    let mm_opts =
        MatmulOptions { b_layout: BLayout::NK, act: Activation::None, tiles: Some(gemm_tiles), out_dtype: inter };
    let mm = matmul(g, &format!("{label} (winograd gemm)"), v, u, None, None, mm_opts)?;

    // 3. Y = act(Aᵀ·M·A + bias + residual)
    let y = g.tensor(label, &out_shape, opts.out_dtype);
    let (code, _) = output_transform_code(tile);
    let res_dtype = residual.map_or(DType::F32, |r| g.dtype(r));
    let defines = vec![
        Define::U32("M", m as u32),
        Define::U32("WG", wg),
        Define::Bool("HAS_BIAS", bias.is_some()),
        Define::Bool("HAS_RESIDUAL", residual.is_some()),
        Define::U32("ACT", opts.act.code()),
        Define::Bool("OUTPUT_NCHW", opts.output == Layout::Nchw),
        Define::Type("M_T", inter),
        Define::Type("R_T", res_dtype),
        Define::Type("Y_T", opts.out_dtype),
    ];
    let key = KernelKey::new("winograd_output", "main", defines).with_generated("transform", code);
    let params = graph::params(&WinogradOutputParams {
        ho: ho as u32,
        wo: wo as u32,
        c4: (cout / 4) as u32,
        cout: cout as u32,
        tiles_h: th as u32,
        tiles_w: tw as u32,
        tiles: tiles as u32,
        _pad0: 0,
    });
    let ph = g.placeholder();
    let bindings = vec![
        Binding { slot: 1, tensor: mm, access: Access::Read },
        Binding { slot: 2, tensor: bias.unwrap_or(ph), access: Access::Read },
        Binding { slot: 3, tensor: residual.unwrap_or(ph), access: Access::Read },
        Binding { slot: 4, tensor: y, access: Access::Write },
    ];
    let out_elems = x.n * ho * wo * cout;
    let res_bytes = residual.map_or(0, |r| out_elems * size(g, r));
    let bytes = (a2 * tiles * cout * inter.size() + out_elems * opts.out_dtype.size() + res_bytes) as u64;
    let workgroups = g.grid_1d(((tiles * cout / 4) as u32).div_ceil(wg));
    g.dispatch(
        &format!("{label} (winograd output)"),
        Dispatch { key, params, bindings, workgroups, flops: flops_out, bytes },
    )?;
    Ok(FeatureMap { id: y, n: x.n, h: ho, w: wo, c: cout, layout: opts.output })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A equals the direct 3×3 correlation of d with g (f64 but for
    /// U's f32 storage).
    #[test]
    fn transforms_compute_the_correlation() {
        for tile in [WinogradTile::F2, WinogradTile::F4] {
            let (a, m) = (tile.alpha(), tile.m());
            let d: Vec<f64> = (0..a * a).map(|i| ((i * 7 + 3) % 11) as f64 - 5.0).collect();
            let gk: Vec<f32> = (0..9).map(|i| ((i * 5 + 1) % 7) as f32 - 3.0).collect();
            let u = transform_weights(&gk, 1, 1, tile);
            let (bt, at) = (tile.bt(), tile.at());
            let mut v = vec![0f64; a * a];
            for r in 0..a {
                for c in 0..a {
                    v[r * a + c] = (0..a)
                        .flat_map(|i| (0..a).map(move |j| (i, j)))
                        .map(|(i, j)| bt.at(r, i) * d[i * a + j] * bt.at(c, j))
                        .sum();
                }
            }
            for oy in 0..m {
                for ox in 0..m {
                    let terms: Vec<f64> = (0..a)
                        .flat_map(|i| (0..a).map(move |j| (i, j)))
                        .map(|(i, j)| at.at(oy, i) * (u[i * a + j] as f64 * v[i * a + j]) * at.at(ox, j))
                        .collect();
                    let got: f64 = terms.iter().sum();
                    // U is stored as f32 (F(4×4)'s G has 1/6, 1/12, 1/24): each term carries up to
                    // half an f32 ulp of relative error, the rest is exact in f64.
                    let tol = f32::EPSILON as f64 * terms.iter().map(|t| t.abs()).sum::<f64>() + 1e-12;
                    let want: f64 = (0..3)
                        .flat_map(|ky| (0..3).map(move |kx| (ky, kx)))
                        .map(|(ky, kx)| d[(oy + ky) * a + ox + kx] * gk[ky * 3 + kx] as f64)
                        .sum();
                    assert!((got - want).abs() <= tol, "{tile:?} ({oy},{ox}): {got} vs {want} (tolerance {tol:e})");
                }
            }
        }
    }

    #[test]
    fn lin_comb_skips_zeros_and_counts_ops() {
        let (s, ops) =
            lin_comb([(1.0, "a".into()), (0.0, "b".into()), (-4.0, "c".into()), (-1.0, "d".into())].into_iter());
        assert_eq!(s, "a - 4.0 * c - d");
        assert_eq!(ops, 3);
        let (s, _) = lin_comb([(-1.0, "a".into()), (2.0, "b".into())].into_iter());
        assert_eq!(s, "-a + 2.0 * b");
    }

    #[test]
    fn conv_algo_parses_and_chooses() {
        assert_eq!("winograd-f2".parse::<ConvAlgo>().unwrap(), ConvAlgo::Winograd(WinogradTile::F2));
        assert_eq!("Implicit-GEMM".parse::<ConvAlgo>().unwrap(), ConvAlgo::ImplicitGemm);
        assert!("fft".parse::<ConvAlgo>().is_err());
        let w = ConvAlgo::Winograd(WinogradTile::F2);
        assert_eq!(w.winograd_tile(3, 1, 64, 64), Some(WinogradTile::F2));
        assert_eq!(w.winograd_tile(3, 2, 64, 64), None);
        assert_eq!(w.winograd_tile(1, 1, 64, 64), None);
        assert_eq!(w.winograd_tile(3, 1, 63, 64), None);
        assert_eq!(ConvAlgo::ImplicitGemm.winograd_tile(3, 1, 64, 64), None);
    }
}
