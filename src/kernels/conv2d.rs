//! 2-D convolution as an implicit GEMM with a fused bias / residual / activation epilogue
//! (`shaders/conv2d.wgsl`), plus its CPU reference.
//!
//! Layout choice: feature maps inside the backbone are **NHWC**, stored in the graph as 2-D
//! tensors `[N·H·W, C]` (a [`FeatureMap`] carries N, H, W, C). With C fastest, the GEMM view is
//! direct: M = N·H_out·W_out output pixels, K = KH·KW·C_in (C_in fastest, so the im2col gather of
//! one tap reads contiguous channels), N = C_out, and the output `[M, C_out]` is again NHWC. A 1×1
//! stride-1 conv is then literally a GEMM of the map with the weight. Weights are re-laid out at
//! load from PyTorch's `[C_out, C_in, KH, KW]` to `[C_out, KH, KW, C_in]` = `[C_out, K]`
//! ([`relayout_oihw_to_ohwi`]). The kernel can also read an NCHW input (the camera images as
//! delivered, so the stem needs no permute) and write an NCHW output (the FPN's img_feats).

use crate::device::{AdapterClass, RequiredLimits};
use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::im2col::{im2col, pad_columns, padded_k, Window};
use crate::kernels::matmul::{
    conv1x1_into, quad_loads_fit, register_tile_code, residual_variant, stores_in_row_loop, tile_load_calls,
    Activation, EpilogueSwitches, Tiles,
};
use crate::kernels::pool::subsample;
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::tiles::uniform_rows;
use crate::kernels::winograd;
use crate::kernels::Graph;
use crate::tensor::DType;

/// `struct Params` of shaders/conv2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Conv2dParams {
    m: u32,
    n: u32,
    k: u32,
    cin: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    k_begin: u32,
    k_end: u32,
    /// [`EpilogueSwitches`] (the residual, if any, always joins before the activation).
    epilogue: u32,
    _pad: u32,
}

pub use crate::kernels::conv::{map_index, out_size, Conv2dOptions, FeatureMap, Layout, MAX_K_PER_DISPATCH};

fn validate_tiles(t: &Tiles) -> Result<()> {
    let threads = (t.bm / t.tm.max(1)) * (t.bn / t.tn.max(1));
    let ok = t.tm > 0
        && t.tn > 0
        && t.bm % t.tm == 0
        && t.bn % t.tn == 0
        && t.tn % 4 == 0
        && t.tm % 4 == 0
        && threads > 0
        && threads <= 256
        && threads % t.bk == 0
        && (t.bm * t.bk) % threads == 0
        && (t.bn * t.bk) % threads == 0
        && (t.bn * t.bk) % 4 == 0
        && (t.bm + t.bn) * t.bk * 4 <= 16384;
    if ok {
        Ok(())
    } else {
        Err(Error::Graph(format!("invalid conv2d tiles {t:?}")))
    }
}

/// `y = act(conv(x, w) + bias + residual)`: the residual joins before the activation.
/// `w` is `[C_out, KH·KW·C_in]` (the [`relayout_oihw_to_ohwi`] layout), `bias` `[C_out]`, the
/// residual a tensor of the output's graph shape. Zero padding. Returns the output map.
/// Input, weight and residual may each be f32 or f16 (`opts.out_dtype` sets the output's); the
/// bias is f32 and the sums are f32. With `opts.winograd` the conv runs as a Winograd F(m×m, 3×3)
/// ([`winograd::conv3x3`]) and `w` is the transformed weight.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    w: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    opts: Conv2dOptions,
) -> Result<FeatureMap> {
    if let Some(tile) = opts.winograd {
        return winograd::conv3x3(g, label, x, w, bias, residual, &opts, tile);
    }
    let ho = out_size(x.h, opts.kh, opts.stride, opts.pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let wo = out_size(x.w, opts.kw, opts.stride, opts.pad).map_err(|e| Error::Graph(format!("{label}: {e}")))?;
    let k = opts.kh * opts.kw * x.c;
    let ws = g.shape(w).to_vec();
    if ws.len() != 2 || ws[1] != k {
        return Err(Error::Graph(format!(
            "{label}: weight shape {ws:?}, expected [C_out, {k}] (KH {} x KW {} x C_in {})",
            opts.kh, opts.kw, x.c
        )));
    }
    let cout = ws[0];
    x.check_shape(g, label)?;
    if let Some(b) = bias {
        if g.shape(b) != [cout] || g.dtype(b) != DType::F32 {
            let (shape, dtype) = (g.shape(b), g.dtype(b));
            return Err(Error::Graph(format!("{label}: bias shape {shape:?} ({dtype:?}), expected [{cout}] f32")));
        }
    }
    let out_shape = FeatureMap::graph_shape(opts.output, x.n, ho, wo, cout);
    if let Some(r) = residual {
        if g.shape(r) != out_shape.as_slice() {
            return Err(Error::Graph(format!("{label}: residual shape {:?}, expected {out_shape:?}", g.shape(r))));
        }
    }
    let m = x.n * ho * wo;
    for (what, v) in [("M", m), ("K", k), ("input", x.numel()), ("output", m * cout), ("weight", cout * k)] {
        if v >= u32::MAX as usize / 2 {
            return Err(Error::Graph(format!("{label}: {what} = {v} exceeds the u32 indexing of the kernel")));
        }
    }
    let tiles = opts.tiles.unwrap_or_else(|| g.target().tiles.conv(cout, opts.kh, opts.kw));
    validate_tiles(&tiles).map_err(|e| Error::Graph(format!("{label}: {e}")))?;

    // A 1×1 stride-1 conv from and to NHWC is a plain GEMM of the map [M, C_in] with the weight
    // [C_out, C_in]: the matmul kernel runs it without the im2col address arithmetic (~20 % less
    // CPU on lavapipe at layer1's 256→64, docs/perf.md), with the conv epilogue. On CPU adapters a
    // strided 1×1 conv (ResNet's downsample shortcuts) is that GEMM of the subsampled map: the
    // GEMM's 32×32 variant is compiled anyway, and a conv variant of its own would cost lavapipe
    // as many seconds of JIT again at a cold start, for a copy of a quarter of the map
    // (docs/perf.md, session 18).
    let one_by_one = opts.kh == 1 && opts.kw == 1 && opts.pad == 0;
    let cpu = g.target().class == AdapterClass::Cpu;
    let strided_gemm = one_by_one && opts.stride > 1 && cpu;
    let gemm = (one_by_one && opts.stride == 1) || strided_gemm;
    if gemm && x.layout == Layout::Nhwc && opts.output == Layout::Nhwc && k <= opts.max_k_per_dispatch {
        let a = if strided_gemm { subsample(g, &format!("{label} (subsample)"), x, opts.stride)?.id } else { x.id };
        let y = g.tensor(label, &out_shape, opts.out_dtype);
        conv1x1_into(g, label, a, w, bias, residual, y, opts.act, tiles)?;
        return Ok(FeatureMap { id: y, n: x.n, h: ho, w: wo, c: cout, layout: opts.output });
    }
    // On CPU adapters a strided k×k conv (the stem, the 3×3/2 convs of layers 2–4) is the GEMM of
    // its patch matrix, on the tiles of its conv class: the GEMM variant is one the frame compiles
    // anyway (for the 1×1 convs or the Winograd GEMMs), where a conv variant would cost lavapipe
    // seconds of JIT at a cold start (docs/perf.md, session 20). The same products in the same k
    // order with the same epilogue: bit-identical to the conv kernel with these tiles where that
    // sums K in one dispatch (the GEMM does not split K: its one loop is over K). A patch matrix
    // over a storage binding (the stem's, 218 MB for six cameras) is made and multiplied a few
    // images at a time, each part's output copied into place; without a residual only, which
    // would need the same parts.
    if cpu && !one_by_one && opts.stride > 1 && opts.output == Layout::Nhwc {
        let per_image = ho * wo * padded_k(k) * g.dtype(x.id).size();
        let per_part = (RequiredLimits::STORAGE_BINDING as usize / per_image).min(x.n);
        if per_part == x.n || (per_part > 0 && residual.is_none()) {
            return strided_conv_as_gemm(g, label, x, w, bias, residual, &opts, tiles, (ho, wo, per_part));
        }
    }

    // K split (see MAX_K_PER_DISPATCH): chunk boundaries on multiples of BK.
    let bk = tiles.bk as usize;
    let chunks = k.div_ceil(opts.max_k_per_dispatch.max(bk));
    let chunk = k.div_ceil(chunks).div_ceil(bk) * bk;
    let ranges: Vec<(usize, usize)> = (0..k).step_by(chunk).map(|b| (b, (b + chunk).min(k))).collect();
    let y = g.tensor(label, &out_shape, opts.out_dtype);
    let mut prev = residual;
    // vec4 tile loads along k (see shaders/conv2d.wgsl); the K-split bounds are multiples of BK,
    // so of 4. (A_ROW_STEP = THREADS / (BK / 4) is whole: validate_tiles makes THREADS a multiple
    // of BK.)
    let vec4_a = x.layout == Layout::Nhwc && x.c.is_multiple_of(4) && quad_loads_fit(&tiles, tiles.bm);
    let vec4_b = k.is_multiple_of(4) && quad_loads_fit(&tiles, tiles.bn);
    for (i, &(kb, ke)) in ranges.iter().enumerate() {
        let last = i + 1 == ranges.len();
        // Partial sums of a K split stay f32 whatever the output type.
        let out = if last { y } else { g.tensor(&format!("{label} (K {kb}..{ke})"), &out_shape, DType::F32) };
        let (residual_code, res_dtype) = residual_variant(g.target().class, prev.map(|r| g.dtype(r)), g.dtype(out));
        let (row_decl, a_load) = im2col_code(&tiles, vec4_a);
        let (acc_decl, acc_step, acc_store) = register_tile_code(
            &tiles,
            uniform_rows(g.target().cpu_subgroup_size, &tiles),
            "",
            stores_in_row_loop(g.target().class, residual_code),
        );
        let switches = EpilogueSwitches::new(
            if last { opts.act } else { Activation::None },
            last && bias.is_some(),
            prev.is_some(),
            true,
        );
        let mut defines = tiles.defines();
        defines.extend([
            Define::U32("KH", opts.kh as u32),
            Define::U32("KW", opts.kw as u32),
            Define::U32("STRIDE", opts.stride as u32),
            Define::I32("PAD", opts.pad as i32),
            Define::Bool("INPUT_NCHW", x.layout == Layout::Nchw),
            Define::Bool("OUTPUT_NCHW", opts.output == Layout::Nchw),
            Define::Bool("VEC4_OUT", opts.output == Layout::Nhwc && cout % 4 == 0),
            Define::Bool("VEC4_A", vec4_a),
            Define::Bool("VEC4_B", vec4_b),
            Define::Bool("HAS_RESIDUAL", residual_code),
            Define::Type("X_T", g.dtype(x.id)),
            Define::Type("W_T", g.dtype(w)),
            Define::Type("R_T", res_dtype),
            Define::Type("Y_T", g.dtype(out)),
        ]);
        defines.push(switches.define());
        let key = KernelKey::new("conv2d", "main", defines)
            .with_generated("row_decl", row_decl)
            .with_generated("acc_decl", acc_decl)
            .with_generated("a_load", a_load)
            .with_generated("b_load", tile_load_calls(&tiles, tiles.bn, vec4_b, "load_b_elem", "col0, k0"))
            .with_generated("acc_step", acc_step)
            .with_generated("acc_store", acc_store);
        let params = params(&Conv2dParams {
            m: m as u32,
            n: cout as u32,
            k: k as u32,
            cin: x.c as u32,
            h: x.h as u32,
            w: x.w as u32,
            ho: ho as u32,
            wo: wo as u32,
            k_begin: kb as u32,
            k_end: ke as u32,
            epilogue: switches.bits,
            _pad: 0,
        });
        let ph = g.placeholder();
        let bindings = vec![
            Binding { slot: 1, tensor: x.id, access: Access::Read },
            Binding { slot: 2, tensor: w, access: Access::Read },
            Binding { slot: 3, tensor: if last { bias.unwrap_or(ph) } else { ph }, access: Access::Read },
            Binding { slot: 4, tensor: prev.unwrap_or(ph), access: Access::Read },
            Binding { slot: 5, tensor: out, access: Access::Write },
        ];
        let workgroups = [(cout as u32).div_ceil(tiles.bn), (m as u32).div_ceil(tiles.bm), 1];
        let flops = conv_flops(m, cout, ke - kb);
        let size = |t: TensorId| g.dtype(t).size();
        let res_bytes = prev.map_or(0, |r| m * cout * size(r));
        let bytes = (x.numel() * size(x.id) + cout * (ke - kb) * size(w) + m * cout * size(out) + res_bytes) as u64;
        let op_label = if ranges.len() == 1 { label.to_string() } else { format!("{label} (K {kb}..{ke})") };
        g.dispatch(&op_label, Dispatch { key, params, bindings, workgroups, flops, bytes })?;
        prev = Some(out);
    }
    Ok(FeatureMap { id: y, n: x.n, h: ho, w: wo, c: cout, layout: opts.output })
}

/// [`conv2d`]'s strided k×k conv on CPU adapters: the patch matrix of `per_part` images at a time
/// ([`im2col`]), times the weight (zero-padded to the patches' columns where K % 4 != 0). The
/// output map is `ho`×`wo`.
#[allow(clippy::too_many_arguments)]
fn strided_conv_as_gemm(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    w: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    opts: &Conv2dOptions,
    tiles: Tiles,
    (ho, wo, per_part): (usize, usize, usize),
) -> Result<FeatureMap> {
    let k = opts.kh * opts.kw * x.c;
    let kp = padded_k(k);
    let win = Window { kh: opts.kh, kw: opts.kw, stride: opts.stride, pad: opts.pad };
    let cout = g.shape(w)[0];
    let wp = if kp == k { w } else { pad_columns(g, &format!("{label} (weight to {kp} columns)"), w, kp)? };
    let y = g.tensor(label, &FeatureMap::graph_shape(Layout::Nhwc, x.n, ho, wo, cout), opts.out_dtype);
    if per_part >= x.n {
        let patches = im2col(g, &format!("{label} (im2col)"), x, win, kp, 0..x.n)?;
        conv1x1_into(g, label, patches, wp, bias, residual, y, opts.act, tiles)?;
    } else {
        let row_bytes = cout * opts.out_dtype.size();
        for first in (0..x.n).step_by(per_part) {
            let images = first..(first + per_part).min(x.n);
            let part = format!("{label} (images {}..{})", images.start, images.end);
            let rows = images.len() * ho * wo;
            let patches = im2col(g, &format!("{part} (im2col)"), x, win, kp, images)?;
            let yp = g.tensor(&part, &[rows, cout], opts.out_dtype);
            conv1x1_into(g, &part, patches, wp, bias, None, yp, opts.act, tiles)?;
            g.copy_into(&format!("{part} (into place)"), yp, y, first * ho * wo * row_bytes)?;
        }
    }
    Ok(FeatureMap { id: y, n: x.n, h: ho, w: wo, c: cout, layout: Layout::Nhwc })
}

/// The im2col part of the `//!gen` markers of `shaders/conv2d.wgsl`: per-row state (`row_decl`)
/// and the A-tile loads of one K step (`a_load`), as named variables and straight-line code:
/// lavapipe lowers loop-indexed private arrays to per-lane gathers/scatters, and ends a shader
/// invocation's loops after 65 535 iterations in all. The register tile, the weight-tile loads and
/// the stores come from the matmul's generators ([`register_tile_code`], [`tile_load_calls`]).
/// With `vec4_a` each load is a quad of k (A_COLS = BK / 4 per tile row).
fn im2col_code(t: &Tiles, vec4_a: bool) -> (String, String) {
    use std::fmt::Write as _;
    let threads = t.threads();
    let a_cols = if vec4_a { t.bk / 4 } else { t.bk };
    let row_step = threads / a_cols;
    let (mut rows, mut load) = (String::new(), String::new());
    for l in 0..t.bm * a_cols / threads {
        let off = l * row_step;
        let _ = writeln!(rows, "    let gr_{l} = row0 + r_a + {off}u;");
        let _ = writeln!(rows, "    let rb_{l} = (gr_{l} / howo) * hw * p.cin;");
        let _ = writeln!(rows, "    let pix_{l} = gr_{l} % howo;");
        let _ =
            writeln!(rows, "    let iy_{l} = select(i32((pix_{l} / p.wo) * STRIDE) - PAD, -1000000, gr_{l} >= p.m);");
        let _ = writeln!(rows, "    let ix_{l} = i32((pix_{l} % p.wo) * STRIDE) - PAD;");
        let _ = writeln!(load, "        set_a(a_col + {off}u, load_a(rb_{l}, iy_{l} + ky, ix_{l} + kx, ci));");
    }
    (rows, load)
}

/// FLOPs of a convolution as a GEMM: 2·M·N·K (M = output pixels, N = C_out, K = KH·KW·C_in).
pub fn conv_flops(m: usize, cout: usize, k: usize) -> u64 {
    2 * m as u64 * cout as u64 * k as u64
}

/// PyTorch conv weight `[C_out, C_in, KH, KW]` → `[C_out, KH, KW, C_in]` (the kernel's K order).
pub fn relayout_oihw_to_ohwi(w: &[f32], cout: usize, cin: usize, kh: usize, kw: usize) -> Vec<f32> {
    assert_eq!(w.len(), cout * cin * kh * kw, "weight length");
    let mut out = vec![0f32; w.len()];
    for o in 0..cout {
        for i in 0..cin {
            for y in 0..kh {
                for x in 0..kw {
                    out[((o * kh + y) * kw + x) * cin + i] = w[((o * cin + i) * kh + y) * kw + x];
                }
            }
        }
    }
    out
}

/// Geometry of [`conv2d_reference`].
#[derive(Clone, Copy, Debug)]
pub struct RefConv {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub input: Layout,
    pub output: Layout,
    pub act: Activation,
}

impl RefConv {
    /// One NHWC image in and out, square k×k kernel, stride 1.
    pub fn nhwc(h: usize, w: usize, cin: usize, cout: usize, k: usize, pad: usize, act: Activation) -> Self {
        let nhwc = Layout::Nhwc;
        RefConv { n: 1, h, w, cin, cout, kh: k, kw: k, stride: 1, pad, input: nhwc, output: nhwc, act }
    }
}

/// CPU reference of [`conv2d`] (f64 accumulation): `x` in `geo.input` layout, `w` as
/// `[C_out, KH, KW, C_in]`, residual in the output layout. Returns the output in `geo.output`.
pub fn conv2d_reference(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    geo: RefConv,
) -> Vec<f32> {
    let ho = (geo.h + 2 * geo.pad - geo.kh) / geo.stride + 1;
    let wo = (geo.w + 2 * geo.pad - geo.kw) / geo.stride + 1;
    let k = geo.kh * geo.kw * geo.cin;
    assert_eq!(x.len(), geo.n * geo.h * geo.w * geo.cin, "input length");
    assert_eq!(w.len(), geo.cout * k, "weight length");
    let mut out = vec![0f32; geo.n * ho * wo * geo.cout];
    let mut patch = vec![0f64; k];
    for n in 0..geo.n {
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..geo.kh {
                    for kx in 0..geo.kw {
                        let iy = (oy * geo.stride + ky) as isize - geo.pad as isize;
                        let ix = (ox * geo.stride + kx) as isize - geo.pad as isize;
                        let inside = iy >= 0 && ix >= 0 && (iy as usize) < geo.h && (ix as usize) < geo.w;
                        for ci in 0..geo.cin {
                            patch[(ky * geo.kw + kx) * geo.cin + ci] = if inside {
                                x[map_index(geo.input, (geo.h, geo.w, geo.cin), n, iy as usize, ix as usize, ci)] as f64
                            } else {
                                0.0
                            };
                        }
                    }
                }
                for co in 0..geo.cout {
                    let wr = &w[co * k..(co + 1) * k];
                    let mut s: f64 = patch.iter().zip(wr).map(|(&a, &b)| a * b as f64).sum();
                    if let Some(b) = bias {
                        s += b[co] as f64;
                    }
                    let o = map_index(geo.output, (ho, wo, geo.cout), n, oy, ox, co);
                    if let Some(r) = residual {
                        s += r[o] as f64;
                    }
                    out[o] = geo.act.apply(s) as f32;
                }
            }
        }
    }
    out
}
