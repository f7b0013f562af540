//! Image backbone and neck (bev-encoder.md §2–§3): six normalised camera images
//! `[N, 3, H, W]` (NCHW, as the frame bundle delivers them) → ResNet-50 (stem, layer1..layer4,
//! pytorch style: stride on the 3×3 conv) → C5 → 1-level FPN (1×1 lateral 2048→256 and 3×3
//! output conv, both with bias, no activation) → `img_feats` `[N, 256, ⌈H/32⌉', ⌈W/32⌉']` (NCHW,
//! sizes by the spec's ⌊(in + 2p − k)/s⌋ + 1 per conv).
//!
//! Internally every feature map is NHWC (`[N·H·W, C]` in the graph, see
//! [`crate::kernels::conv2d`]): a conv is then an implicit GEMM whose K runs over contiguous
//! channels and whose output is NHWC again, and a 1×1 conv is a plain GEMM. The stem reads the
//! NCHW images directly and the FPN's 3×3 conv writes NCHW directly, so no permute runs.
//!
//! BatchNorm (eps 1e-5) is folded into the preceding conv at load, in f64:
//! s = γ/√(σ² + eps), W' = s·W, b' = β − s·μ. Every backbone conv therefore has a bias, and the
//! residual add + ReLU of each bottleneck run in the epilogue of its conv3.
//!
//! With [`Precision::F16`] the folded weights and the feature maps from the stem's output to the
//! FPN lateral are stored in f16 (the kernels accumulate in f32); the stem still reads the f32
//! images and `img_feats` is written in f32.
//!
//! [`backbone_reference`] is an independent CPU reference (NCHW, original weight layout, BN
//! applied unfolded in f64) for small inputs.

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::graph::TensorId;
use crate::kernels::conv2d::{conv2d, relayout_oihw_to_ohwi, Conv2dOptions, FeatureMap, Layout};
use crate::kernels::matmul::Activation;
use crate::kernels::pool::max_pool2d;
use crate::kernels::winograd::{transform_weights, ConvAlgo, WinogradTile};
use crate::kernels::Graph;
use crate::model::vars::Vars;
use crate::model::{Precision, StageOptions};
use crate::tensor::{DType, GpuTensor};
use crate::weights::Weights;

/// BatchNorm eps of mmcv's `build_norm_layer` default (bev-encoder.md §2).
pub const BN_EPS: f64 = 1e-5;
/// ResNet-50: blocks per stage and planes.
pub const STAGE_BLOCKS: [usize; 4] = [3, 4, 6, 3];
pub const STAGE_PLANES: [usize; 4] = [64, 128, 256, 512];
/// FPN output channels.
pub const FPN_CHANNELS: usize = 256;

/// One conv with its (folded) weight and bias `[C_out]` on the GPU. The weight is
/// `[C_out, KH·KW·C_in]` for the implicit GEMM, or the Winograd transform `[α², C_out, C_in]` when
/// `winograd` is set (chosen at load by [`ConvAlgo`]).
#[derive(Clone, Debug)]
pub struct ConvWeights {
    pub name: String,
    pub w: GpuTensor,
    pub winograd: Option<WinogradTile>,
    pub b: GpuTensor,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

/// One bottleneck block: 1×1 → 3×3 (stride) → 1×1, optional downsample (block 0).
#[derive(Clone, Debug)]
pub struct Bottleneck {
    pub conv1: ConvWeights,
    pub conv2: ConvWeights,
    pub conv3: ConvWeights,
    pub downsample: Option<ConvWeights>,
}

/// The backbone + neck weights, folded and uploaded once.
#[derive(Clone, Debug)]
pub struct BackboneWeights {
    pub stem: ConvWeights,
    /// layer1..layer4, blocks in order.
    pub layers: Vec<Vec<Bottleneck>>,
    pub lateral: ConvWeights,
    pub fpn: ConvWeights,
    /// Weight storage and feature-map element type.
    pub precision: Precision,
}

/// Who needs the keys, for the errors of [`Vars`].
const STAGE: &str = "the image backbone/neck";

/// Read conv `conv` (`conv.weight` [C_out, C_in, k, k]) and BatchNorm `bn` and fold them (f64):
/// returns the weight re-laid out as `[C_out, k, k, C_in]` and the bias `[C_out]`.
pub fn fold_conv_bn(conv: &Vars, bn: &Vars, cout: usize, cin: usize, k: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let wt = conv.get(&[cout, cin, k, k], "weight")?;
    let gamma = bn.get(&[cout], "weight")?;
    let beta = bn.get(&[cout], "bias")?;
    let mean = bn.get(&[cout], "running_mean")?;
    let var = bn.get(&[cout], "running_var")?;
    let per = cin * k * k;
    let mut scaled = vec![0f32; wt.len()];
    let mut bias = vec![0f32; cout];
    for o in 0..cout {
        if !(var[o] as f64 + BN_EPS > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "backbone weights: '{}'[{o}] = {} makes σ² + eps non-positive",
                bn.key("running_var"),
                var[o]
            )));
        }
        let s = gamma[o] as f64 / (var[o] as f64 + BN_EPS).sqrt();
        for i in 0..per {
            scaled[o * per + i] = (s * wt[o * per + i] as f64) as f32;
        }
        bias[o] = (beta[o] as f64 - s * mean[o] as f64) as f32;
    }
    Ok((relayout_oihw_to_ohwi(&scaled, cout, cin, k, k), bias))
}

/// Where the weights go, in which element type, and which algorithm the 3×3 convs use.
#[derive(Clone, Copy)]
struct Dest<'a> {
    ctx: &'a GpuContext,
    dtype: DType,
    algo: ConvAlgo,
}

#[allow(clippy::too_many_arguments)]
fn upload(
    dest: Dest,
    name: &str,
    wt: Vec<f32>,
    b: Vec<f32>,
    cout: usize,
    cin: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> Result<ConvWeights> {
    let ctx = dest.ctx;
    let winograd = dest.algo.winograd_tile(k, stride, cin, cout);
    let (wt, shape) = match winograd {
        Some(t) => (transform_weights(&wt, cout, cin, t), vec![t.positions(), cout, cin]),
        None => (wt, vec![cout, k * k * cin]),
    };
    let w = GpuTensor::from_f32(ctx, &format!("{name} (folded)"), &shape, &wt, dest.dtype)?;
    let b = GpuTensor::from_f32(ctx, &format!("{name} (folded bias)"), &[cout], &b, DType::F32)?;
    Ok(ConvWeights { name: name.to_string(), w, winograd, b, cin, cout, k, stride, pad })
}

#[allow(clippy::too_many_arguments)]
fn conv_bn(
    dest: Dest,
    conv: &Vars,
    bn: &Vars,
    cout: usize,
    cin: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> Result<ConvWeights> {
    let (wt, b) = fold_conv_bn(conv, bn, cout, cin, k)?;
    upload(dest, conv.prefix(), wt, b, cout, cin, k, stride, pad)
}

fn conv_bias(dest: Dest, v: &Vars, cout: usize, cin: usize, k: usize, pad: usize) -> Result<ConvWeights> {
    let wt = v.get(&[cout, cin, k, k], "weight")?;
    let b = v.get_vec(&[cout], "bias")?;
    upload(dest, v.prefix(), relayout_oihw_to_ohwi(&wt, cout, cin, k, k), b, cout, cin, k, 1, pad)
}

impl BackboneWeights {
    /// Fold and upload `img_backbone.*` and `img_neck.*` (original key names, bev-encoder.md §11.1–2),
    /// the folded weights stored in `opts.precision`'s weight type (the BN fold itself is f64
    /// either way; biases stay f32), the 3×3 stride-1 convs' weights Winograd-transformed (after
    /// the fold, in f64) where `opts.conv_algo` picks Winograd.
    pub fn load(ctx: &GpuContext, w: &Weights, opts: &StageOptions) -> Result<Self> {
        let dest = Dest { ctx, dtype: opts.precision.weight_dtype(), algo: opts.conv_algo };
        let root = Vars::root(w, STAGE);
        let bb = root.pp("img_backbone");
        let stem = conv_bn(dest, &bb.pp("conv1"), &bb.pp("bn1"), 64, 3, 7, 2, 3)?;
        let mut layers = Vec::with_capacity(4);
        let mut cin = 64;
        for s in 0..4 {
            let planes = STAGE_PLANES[s];
            let stride = if s == 0 { 1 } else { 2 };
            let mut blocks = Vec::with_capacity(STAGE_BLOCKS[s]);
            for b in 0..STAGE_BLOCKS[s] {
                let p = bb.pp(format!("layer{}.{b}", s + 1));
                let st = if b == 0 { stride } else { 1 };
                let conv1 = conv_bn(dest, &p.pp("conv1"), &p.pp("bn1"), planes, cin, 1, 1, 0)?;
                let conv2 = conv_bn(dest, &p.pp("conv2"), &p.pp("bn2"), planes, planes, 3, st, 1)?;
                let conv3 = conv_bn(dest, &p.pp("conv3"), &p.pp("bn3"), planes * 4, planes, 1, 1, 0)?;
                let downsample = if b == 0 {
                    Some(conv_bn(dest, &p.pp("downsample.0"), &p.pp("downsample.1"), planes * 4, cin, 1, st, 0)?)
                } else {
                    None
                };
                blocks.push(Bottleneck { conv1, conv2, conv3, downsample });
                cin = planes * 4;
            }
            layers.push(blocks);
        }
        let neck = root.pp("img_neck");
        let lateral = conv_bias(dest, &neck.pp("lateral_convs.0.conv"), FPN_CHANNELS, 2048, 1, 0)?;
        let fpn = conv_bias(dest, &neck.pp("fpn_convs.0.conv"), FPN_CHANNELS, FPN_CHANNELS, 3, 1)?;
        Ok(Self { stem, layers, lateral, fpn, precision: opts.precision })
    }

    /// Add the backbone + FPN to `g`. `img_nchw` is `[N, 3, H, W]` f32 (any N, H, W with
    /// H, W ≥ 1). Returns `img_feats`, NCHW `[N, 256, H5, W5]` f32 (the tensor is named
    /// "img_feats"). Stages: "backbone.stem", "backbone.layer1".."backbone.layer4", "fpn".
    pub fn build(&self, g: &mut Graph, img_nchw: TensorId) -> Result<BackboneOutputs> {
        let c5 = build_resnet(g, self, img_nchw, 4)?;
        g.set_stage("fpn");
        let fd = self.precision.feature_dtype();
        let lat = add_conv(g, "fpn.lateral", c5, &self.lateral, None, Activation::None, Layout::Nhwc, fd)?;
        // img_feats stays f32: it is small (6×256×12×20) and feeds the f32 encoder (SCA values).
        let out = add_conv(g, "img_feats", lat, &self.fpn, None, Activation::None, Layout::Nchw, DType::F32)?;
        Ok(BackboneOutputs { img_feats: out.id })
    }
}

/// What [`BackboneWeights::build`] adds to the graph.
#[derive(Clone, Copy, Debug)]
pub struct BackboneOutputs {
    /// The FPN output P, NCHW `[N, 256, H5, W5]` f32.
    pub img_feats: TensorId,
}

#[allow(clippy::too_many_arguments)]
fn add_conv(
    g: &mut Graph,
    label: &str,
    x: FeatureMap,
    c: &ConvWeights,
    residual: Option<TensorId>,
    act: Activation,
    output: Layout,
    out_dtype: DType,
) -> Result<FeatureMap> {
    if x.c != c.cin {
        return Err(Error::Graph(format!("{label}: input has {} channels, {} expects {}", x.c, c.name, c.cin)));
    }
    let w = g.external(&format!("{} (folded)", c.name), &c.w);
    let b = g.external(&format!("{} (folded bias)", c.name), &c.b);
    let opts =
        Conv2dOptions::square(c.k, c.stride, c.pad).act(act).output(output).out_dtype(out_dtype).winograd(c.winograd);
    conv2d(g, label, x, w, Some(b), residual, opts)
}

/// The ResNet part only, up to and including stage `stages` (0: stem + max-pool, 4: C5).
/// Returns the NHWC map (for per-stage tests and debugging), in `w.precision`'s feature type.
pub fn build_resnet(g: &mut Graph, w: &BackboneWeights, img_nchw: TensorId, stages: usize) -> Result<FeatureMap> {
    let x = FeatureMap::from_nchw(g, img_nchw)?;
    if x.c != 3 {
        return Err(Error::Graph(format!(
            "backbone: the images must have 3 channels, got shape {:?}",
            g.shape(img_nchw)
        )));
    }
    g.set_stage("backbone.stem");
    let fd = w.precision.feature_dtype();
    let stem = add_conv(g, "backbone.stem.conv1", x, &w.stem, None, Activation::Relu, Layout::Nhwc, fd)?;
    let mut x = max_pool2d(g, "backbone.stem.maxpool", stem, 3, 2, 1)?;
    for (s, blocks) in w.layers.iter().enumerate().take(stages) {
        g.set_stage(&format!("backbone.layer{}", s + 1));
        for (b, blk) in blocks.iter().enumerate() {
            let p = format!("backbone.layer{}.{b}", s + 1);
            let shortcut = match &blk.downsample {
                Some(d) => add_conv(g, &format!("{p}.downsample"), x, d, None, Activation::None, Layout::Nhwc, fd)?.id,
                None => x.id,
            };
            let y1 = add_conv(g, &format!("{p}.conv1"), x, &blk.conv1, None, Activation::Relu, Layout::Nhwc, fd)?;
            let y2 = add_conv(g, &format!("{p}.conv2"), y1, &blk.conv2, None, Activation::Relu, Layout::Nhwc, fd)?;
            x = add_conv(g, &format!("{p}.conv3"), y2, &blk.conv3, Some(shortcut), Activation::Relu, Layout::Nhwc, fd)?;
        }
    }
    Ok(x)
}

// ---------------------------------------------------------------------------------------------
// CPU reference
// ---------------------------------------------------------------------------------------------

/// An NCHW map of the reference.
struct RefMap {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f32>,
}

/// Direct NCHW convolution with the PyTorch weight layout, f64 accumulation; returns f64 values.
fn ref_conv(x: &RefMap, wt: &[f32], cout: usize, k: usize, stride: usize, pad: usize) -> (Vec<f64>, usize, usize) {
    let ho = (x.h + 2 * pad - k) / stride + 1;
    let wo = (x.w + 2 * pad - k) / stride + 1;
    let mut out = vec![0f64; x.n * cout * ho * wo];
    for b in 0..x.n {
        for co in 0..cout {
            let acc = &mut out[(b * cout + co) * ho * wo..(b * cout + co + 1) * ho * wo];
            for ci in 0..x.c {
                let plane = &x.v[(b * x.c + ci) * x.h * x.w..(b * x.c + ci + 1) * x.h * x.w];
                for ky in 0..k {
                    for kx in 0..k {
                        let wv = wt[((co * x.c + ci) * k + ky) * k + kx] as f64;
                        // ox range with 0 <= ox*stride + kx - pad < w.
                        let lo = if kx >= pad { 0 } else { (pad - kx).div_ceil(stride) };
                        let hi_excl = if x.w + pad > kx { ((x.w + pad - kx - 1) / stride + 1).min(wo) } else { 0 };
                        for oy in 0..ho {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            if iy < 0 || iy as usize >= x.h {
                                continue;
                            }
                            let row = &plane[iy as usize * x.w..(iy as usize + 1) * x.w];
                            let arow = &mut acc[oy * wo..(oy + 1) * wo];
                            for ox in lo..hi_excl {
                                arow[ox] += wv * row[ox * stride + kx - pad] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    (out, ho, wo)
}

/// Conv + BN (unfolded, f64) + optional residual + optional ReLU.
#[allow(clippy::too_many_arguments)]
fn ref_conv_bn(
    w: &Weights,
    x: &RefMap,
    conv: &str,
    bn: &str,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    residual: Option<&RefMap>,
    relu: bool,
) -> Result<RefMap> {
    let (conv, bn) = (Vars::root(w, STAGE).pp(conv), Vars::root(w, STAGE).pp(bn));
    let wt = conv.get(&[cout, x.c, k, k], "weight")?;
    let gamma = bn.get(&[cout], "weight")?;
    let beta = bn.get(&[cout], "bias")?;
    let mean = bn.get(&[cout], "running_mean")?;
    let var = bn.get(&[cout], "running_var")?;
    let (acc, ho, wo) = ref_conv(x, &wt, cout, k, stride, pad);
    let hw = ho * wo;
    let mut v = vec![0f32; acc.len()];
    for (i, &a) in acc.iter().enumerate() {
        let co = (i / hw) % cout;
        let mut y = (a - mean[co] as f64) / (var[co] as f64 + BN_EPS).sqrt() * gamma[co] as f64 + beta[co] as f64;
        if let Some(r) = residual {
            y += r.v[i] as f64;
        }
        if relu {
            y = y.max(0.0);
        }
        v[i] = y as f32;
    }
    Ok(RefMap { n: x.n, c: cout, h: ho, w: wo, v })
}

fn ref_conv_bias(w: &Weights, x: &RefMap, prefix: &str, cout: usize, k: usize, pad: usize) -> Result<RefMap> {
    let v = Vars::root(w, STAGE).pp(prefix);
    let wt = v.get(&[cout, x.c, k, k], "weight")?;
    let bias = v.get(&[cout], "bias")?;
    let (acc, ho, wo) = ref_conv(x, &wt, cout, k, 1, pad);
    let hw = ho * wo;
    let v = acc.iter().enumerate().map(|(i, &a)| (a + bias[(i / hw) % cout] as f64) as f32).collect();
    Ok(RefMap { n: x.n, c: cout, h: ho, w: wo, v })
}

fn ref_max_pool(x: &RefMap) -> RefMap {
    let (k, s, p) = (3usize, 2usize, 1isize);
    let ho = (x.h + 2 - k) / s + 1;
    let wo = (x.w + 2 - k) / s + 1;
    let mut v = vec![f32::NEG_INFINITY; x.n * x.c * ho * wo];
    for pl in 0..x.n * x.c {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..k as isize {
                    for kx in 0..k as isize {
                        let iy = (oy * s) as isize + ky - p;
                        let ix = (ox * s) as isize + kx - p;
                        if iy >= 0 && ix >= 0 && (iy as usize) < x.h && (ix as usize) < x.w {
                            m = m.max(x.v[(pl * x.h + iy as usize) * x.w + ix as usize]);
                        }
                    }
                }
                v[(pl * ho + oy) * wo + ox] = m;
            }
        }
    }
    RefMap { n: x.n, c: x.c, h: ho, w: wo, v }
}

/// CPU reference of the whole stage for SMALL inputs: `img` NCHW `[n, 3, h, w]` → img_feats NCHW
/// `[n, 256, h5, w5]` (returned with its shape). Reads the original (unfolded) weights by their
/// checkpoint names and applies BatchNorm in f64; plain loops, so keep the input small.
pub fn backbone_reference(w: &Weights, img: &[f32], n: usize, h: usize, wd: usize) -> Result<(Vec<f32>, [usize; 4])> {
    let x = resnet_reference_map(w, img, n, h, wd, 4)?;
    let lat = ref_conv_bias(w, &x, "img_neck.lateral_convs.0.conv", FPN_CHANNELS, 1, 0)?;
    let out = ref_conv_bias(w, &lat, "img_neck.fpn_convs.0.conv", FPN_CHANNELS, 3, 1)?;
    let shape = [out.n, out.c, out.h, out.w];
    Ok((out.v, shape))
}

/// CPU reference of [`build_resnet`]: the map after stage `stages` (0: stem + max-pool, 4: C5),
/// NCHW, with its shape [n, c, h, w].
pub fn resnet_reference(
    w: &Weights,
    img: &[f32],
    n: usize,
    h: usize,
    wd: usize,
    stages: usize,
) -> Result<(Vec<f32>, [usize; 4])> {
    let x = resnet_reference_map(w, img, n, h, wd, stages)?;
    Ok((x.v, [x.n, x.c, x.h, x.w]))
}

fn resnet_reference_map(w: &Weights, img: &[f32], n: usize, h: usize, wd: usize, stages: usize) -> Result<RefMap> {
    if img.len() != n * 3 * h * wd {
        return Err(Error::InvalidArgument(format!(
            "backbone_reference: {} values for [{n}, 3, {h}, {wd}]",
            img.len()
        )));
    }
    let x = RefMap { n, c: 3, h, w: wd, v: img.to_vec() };
    let x = ref_conv_bn(w, &x, "img_backbone.conv1", "img_backbone.bn1", 64, 7, 2, 3, None, true)?;
    let mut x = ref_max_pool(&x);
    for s in 0..stages.min(4) {
        let planes = STAGE_PLANES[s];
        for b in 0..STAGE_BLOCKS[s] {
            let p = format!("img_backbone.layer{}.{b}", s + 1);
            let st = if b == 0 && s > 0 { 2 } else { 1 };
            let shortcut = if b == 0 {
                Some(ref_conv_bn(
                    w,
                    &x,
                    &format!("{p}.downsample.0"),
                    &format!("{p}.downsample.1"),
                    planes * 4,
                    1,
                    st,
                    0,
                    None,
                    false,
                )?)
            } else {
                None
            };
            let y1 = ref_conv_bn(w, &x, &format!("{p}.conv1"), &format!("{p}.bn1"), planes, 1, 1, 0, None, true)?;
            let y2 = ref_conv_bn(w, &y1, &format!("{p}.conv2"), &format!("{p}.bn2"), planes, 3, st, 1, None, true)?;
            let res = shortcut.as_ref().unwrap_or(&x);
            let y3 =
                ref_conv_bn(w, &y2, &format!("{p}.conv3"), &format!("{p}.bn3"), planes * 4, 1, 1, 0, Some(res), true)?;
            x = y3;
        }
    }
    Ok(x)
}
