//! The BEVFormer encoder on the GPU (bev-encoder.md §4–§10): FPN features `img_feats`
//! [6, 256, 12, 20] (NCHW) + per-frame host data → B_t [10000, 256].
//!
//! Graph, per frame (one graph per history mode):
//! * prologue (stage `encoder.prologue`): camera tokens F = P (NCHW → [6, 12·20, 256]) +
//!   cams_embeds[c] + level_embeds[0] (one broadcast add of a table folded at load); the CAN-bus
//!   MLP Linear → ReLU → Linear → ReLU → LayerNorm on the 18-float input; Q0 = bev_embedding + m.
//! * 3 post-norm layers, stages `encoder.layer{l}.tsa|sca|ffn`:
//!   * TSA: the offsets+logits linear runs on the concat [slot-0 value, x + pos] without
//!     materialising it: `sampling_offsets` and `attention_weights` are stacked into one
//!     [192, 512] weight at load and split into its value half and query half, so it is
//!     `v0·W_vᵀ` then `(x + pos)·W_qᵀ + b + that` (fused residual). value_proj per slot, the fused
//!     deformable kernel (mean over the 2 slots), output_proj + x (fused), LayerNorm.
//!     history = false: both slots are x_l (one value_proj, bound twice); history = true:
//!     (prev_bev, Q0) in every layer.
//!   * SCA: value_proj of the camera tokens, offsets+logits linear (stacked [192, 256]) on y_l, the
//!     fused masked camera-sum kernel (divides by count), output_proj + y_l (fused), LayerNorm.
//!   * FFN: Linear+ReLU, Linear + z (fused), LayerNorm.
//!
//! bev_pos (col-first, §5) is precomputed at load. The per-frame host data come in as graph
//! inputs named by the `INPUT_*` constants; [`EncoderFrameInputs`] computes all of them from
//! lidar2img and the modified can_bus (see [`crate::model::geometry`],
//! [`crate::model::scene_state`]).

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::graph::TensorId;
use crate::kernels::deformable::{deformable_sca, deformable_tsa};
use crate::kernels::elementwise::add;
use crate::kernels::matmul::{linear, linear_residual, Activation};
use crate::kernels::norm::layer_norm;
use crate::kernels::permute::permute;
use crate::kernels::Graph;
use crate::model::geometry::{self, CameraGeometry, BEV_H, BEV_W, NUM_ANCHORS, NUM_CAMS, NUM_QUERIES};
use crate::model::vars::Vars;
use crate::model::StageOptions;
use crate::tensor::{DType, GpuTensor};
use crate::weights::Weights;

/// Channels.
pub const EMBED: usize = 256;
pub const HEADS: usize = 8;
pub const NUM_LAYERS: usize = 3;
pub const FFN_DIM: usize = 512;
/// FPN feature map (stride 32 of the 384 × 640 padded image).
pub const FEAT_H: usize = 12;
pub const FEAT_W: usize = 20;
const LN_EPS: f32 = 1e-5;
/// Stacked offsets (128) + logits (64).
const OFFLOG: usize = 192;

/// Graph input: the f32 copy of the modified can_bus, [1, 18].
pub const INPUT_CAN_BUS: &str = "encoder.can_bus";
/// Graph input: hybird_ref_2d [2, 10000, 2] (both slots = ref_2d + shift).
pub const INPUT_REF_2D: &str = "encoder.hybrid_ref_2d";
/// Graph input: reference_points_cam [6, 10000, 4, 2].
pub const INPUT_REF_CAM: &str = "encoder.reference_points_cam";
/// Graph input: hit [6, 10000] (1.0 / 0.0).
pub const INPUT_HIT: &str = "encoder.hit";
/// Graph input: count [10000] = max(1, Σ_c hit) as f32.
pub const INPUT_COUNT: &str = "encoder.count";
/// All per-frame host inputs of the encoder graph.
pub const INPUT_NAMES: [&str; 5] = [INPUT_CAN_BUS, INPUT_REF_2D, INPUT_REF_CAM, INPUT_HIT, INPUT_COUNT];

/// One encoder layer's weights (original keys, some stacked/split at load).
#[derive(Clone, Debug)]
pub struct EncoderLayerWeights {
    /// TSA sampling_offsets ‖ attention_weights, columns 0..256 (slot-0 value half): [192, 256].
    pub tsa_offlog_w_value: GpuTensor,
    /// Same, columns 256..512 (query + pos half): [192, 256].
    pub tsa_offlog_w_query: GpuTensor,
    pub tsa_offlog_b: GpuTensor,
    pub tsa_value_w: GpuTensor,
    pub tsa_value_b: GpuTensor,
    pub tsa_out_w: GpuTensor,
    pub tsa_out_b: GpuTensor,
    /// SCA sampling_offsets ‖ attention_weights: [192, 256].
    pub sca_offlog_w: GpuTensor,
    pub sca_offlog_b: GpuTensor,
    pub sca_value_w: GpuTensor,
    pub sca_value_b: GpuTensor,
    pub sca_out_w: GpuTensor,
    pub sca_out_b: GpuTensor,
    pub ffn0_w: GpuTensor,
    pub ffn0_b: GpuTensor,
    pub ffn1_w: GpuTensor,
    pub ffn1_b: GpuTensor,
    /// norms.0 / 1 / 2 (γ, β).
    pub norms: [(GpuTensor, GpuTensor); 3],
}

/// Everything the encoder reads from the checkpoint, uploaded once.
#[derive(Clone, Debug)]
pub struct EncoderWeights {
    /// `pts_bbox_head.bev_embedding.weight` [10000, 256].
    pub bev_embedding: GpuTensor,
    /// Positional encoding [10000, 256]: col_embed[j] ‖ row_embed[i] (§5). Also what the head
    /// uses as `pos_embd`.
    pub bev_pos: GpuTensor,
    /// cams_embeds[c] + level_embeds[0] as [6, 1, 1, 256].
    pub cam_level: GpuTensor,
    pub can_w0: GpuTensor,
    pub can_b0: GpuTensor,
    pub can_w2: GpuTensor,
    pub can_b2: GpuTensor,
    pub can_ln_g: GpuTensor,
    pub can_ln_b: GpuTensor,
    pub layers: Vec<EncoderLayerWeights>,
}

/// Who needs the keys, for the errors of [`Vars`].
const STAGE: &str = "the BEV encoder";

/// The columns [c0, c0 + n) of a row-major [rows, cols] matrix.
fn columns(m: &[f32], rows: usize, cols: usize, c0: usize, n: usize) -> Vec<f32> {
    (0..rows).flat_map(|r| m[r * cols + c0..r * cols + c0 + n].iter().copied()).collect()
}

impl EncoderWeights {
    /// Read and upload `pts_bbox_head.bev_embedding`, `positional_encoding.*`,
    /// `transformer.{level_embeds, cams_embeds, can_bus_mlp.*}` and the 78
    /// `transformer.encoder.layers.{l}.*` keys (bev-encoder.md §11.3–§11.5). The linear weight
    /// matrices are stored in `opts.precision`'s weight type; biases, norms, embeddings and
    /// positional tables stay f32 (they join the f32 activations directly).
    pub fn load(ctx: &GpuContext, w: &Weights, opts: &StageOptions) -> Result<Self> {
        let (wd, f32) = (opts.precision.weight_dtype(), DType::F32);
        let head = Vars::root(w, STAGE).pp("pts_bbox_head");
        let bev_embedding = head.upload(ctx, &[NUM_QUERIES, EMBED], "bev_embedding.weight", f32)?;
        let pe = head.pp("positional_encoding");
        let row = pe.get(&[BEV_H, EMBED / 2], "row_embed.weight")?;
        let col = pe.get(&[BEV_W, EMBED / 2], "col_embed.weight")?;
        let bev_pos = GpuTensor::from_f32(ctx, "bev_pos", &[NUM_QUERIES, EMBED], &bev_pos_table(&row, &col), f32)?;
        let t = head.pp("transformer");
        let level = t.get(&[4, EMBED], "level_embeds")?;
        let cams = t.get(&[NUM_CAMS, EMBED], "cams_embeds")?;
        let cl: Vec<f32> = (0..NUM_CAMS)
            .flat_map(|c| (0..EMBED).map(move |k| (c, k)))
            .map(|(c, k)| cams[c * EMBED + k] + level[k])
            .collect();
        let cam_level = GpuTensor::from_f32(ctx, "cams_embeds + level_embeds[0]", &[NUM_CAMS, 1, 1, EMBED], &cl, f32)?;
        let m = t.pp("can_bus_mlp");
        let can_w0 = m.upload(ctx, &[128, 18], "0.weight", wd)?;
        let can_b0 = m.upload(ctx, &[128], "0.bias", f32)?;
        let can_w2 = m.upload(ctx, &[EMBED, 128], "2.weight", wd)?;
        let can_b2 = m.upload(ctx, &[EMBED], "2.bias", f32)?;
        let can_ln_g = m.upload(ctx, &[EMBED], "norm.weight", f32)?;
        let can_ln_b = m.upload(ctx, &[EMBED], "norm.bias", f32)?;
        let mut layers = Vec::with_capacity(NUM_LAYERS);
        for l in 0..NUM_LAYERS {
            let p = t.pp(format!("encoder.layers.{l}"));
            let label = |s: &str| p.key(s);
            // TSA: stack offsets (128) and logits (64) → [192, 512], split into halves.
            let tsa = p.pp("attentions.0");
            let mut stacked = tsa.get_vec(&[128, 2 * EMBED], "sampling_offsets.weight")?;
            stacked.extend_from_slice(&tsa.get(&[64, 2 * EMBED], "attention_weights.weight")?);
            let wv = columns(&stacked, OFFLOG, 2 * EMBED, 0, EMBED);
            let wq = columns(&stacked, OFFLOG, 2 * EMBED, EMBED, EMBED);
            let mut b = tsa.get_vec(&[128], "sampling_offsets.bias")?;
            b.extend_from_slice(&tsa.get(&[64], "attention_weights.bias")?);
            let tsa_offlog_w_value =
                GpuTensor::from_f32(ctx, &label("tsa offlog (value half)"), &[OFFLOG, EMBED], &wv, wd)?;
            let tsa_offlog_w_query =
                GpuTensor::from_f32(ctx, &label("tsa offlog (query half)"), &[OFFLOG, EMBED], &wq, wd)?;
            let tsa_offlog_b = GpuTensor::from_f32(ctx, &label("tsa offlog bias"), &[OFFLOG], &b, f32)?;
            // SCA: stack → [192, 256].
            let sca = p.pp("attentions.1");
            let d = sca.pp("deformable_attention");
            let mut s = d.get_vec(&[128, EMBED], "sampling_offsets.weight")?;
            s.extend_from_slice(&d.get(&[64, EMBED], "attention_weights.weight")?);
            let mut sb = d.get_vec(&[128], "sampling_offsets.bias")?;
            sb.extend_from_slice(&d.get(&[64], "attention_weights.bias")?);
            let norm = |i: usize| -> Result<(GpuTensor, GpuTensor)> {
                let n = p.pp(format!("norms.{i}"));
                Ok((n.upload(ctx, &[EMBED], "weight", f32)?, n.upload(ctx, &[EMBED], "bias", f32)?))
            };
            let ffn = p.pp("ffns.0.layers");
            layers.push(EncoderLayerWeights {
                tsa_offlog_w_value,
                tsa_offlog_w_query,
                tsa_offlog_b,
                tsa_value_w: tsa.upload(ctx, &[EMBED, EMBED], "value_proj.weight", wd)?,
                tsa_value_b: tsa.upload(ctx, &[EMBED], "value_proj.bias", f32)?,
                tsa_out_w: tsa.upload(ctx, &[EMBED, EMBED], "output_proj.weight", wd)?,
                tsa_out_b: tsa.upload(ctx, &[EMBED], "output_proj.bias", f32)?,
                sca_offlog_w: GpuTensor::from_f32(ctx, &label("sca offlog"), &[OFFLOG, EMBED], &s, wd)?,
                sca_offlog_b: GpuTensor::from_f32(ctx, &label("sca offlog bias"), &[OFFLOG], &sb, f32)?,
                sca_value_w: d.upload(ctx, &[EMBED, EMBED], "value_proj.weight", wd)?,
                sca_value_b: d.upload(ctx, &[EMBED], "value_proj.bias", f32)?,
                sca_out_w: sca.upload(ctx, &[EMBED, EMBED], "output_proj.weight", wd)?,
                sca_out_b: sca.upload(ctx, &[EMBED], "output_proj.bias", f32)?,
                ffn0_w: ffn.upload(ctx, &[FFN_DIM, EMBED], "0.0.weight", wd)?,
                ffn0_b: ffn.upload(ctx, &[FFN_DIM], "0.0.bias", f32)?,
                ffn1_w: ffn.upload(ctx, &[EMBED, FFN_DIM], "1.weight", wd)?,
                ffn1_b: ffn.upload(ctx, &[EMBED], "1.bias", f32)?,
                norms: [norm(0)?, norm(1)?, norm(2)?],
            });
        }
        Ok(Self { bev_embedding, bev_pos, cam_level, can_w0, can_b0, can_w2, can_b2, can_ln_g, can_ln_b, layers })
    }
}

/// §5 positional encoding [10000, 256]: pos[q = i·100 + j] = col_embed[j] ‖ row_embed[i].
pub fn bev_pos_table(row_embed: &[f32], col_embed: &[f32]) -> Vec<f32> {
    let half = EMBED / 2;
    let mut pos = Vec::with_capacity(NUM_QUERIES * EMBED);
    for i in 0..BEV_H {
        for j in 0..BEV_W {
            pos.extend_from_slice(&col_embed[j * half..(j + 1) * half]);
            pos.extend_from_slice(&row_embed[i * half..(i + 1) * half]);
        }
    }
    pos
}

/// Tensor ids of what [`EncoderWeights::build`] produced. All are intermediates: mark the ones to
/// read back with `Graph::mark_output` (their names are `g.name(id)`).
#[derive(Clone, Debug)]
pub struct EncoderOutputs {
    /// B_t = x_3 [10000, 256] (name `encoder.bev`).
    pub bev: TensorId,
    /// x_1, x_2 (after norms.2 of layers 0 and 1; names `encoder.bev_layer0`, `encoder.bev_layer1`).
    pub bev_layer0: TensorId,
    pub bev_layer1: TensorId,
    /// CAN-bus MLP output m [1, 256] (`encoder.can_bus_mlp`).
    pub can_bus_mlp: TensorId,
    /// Q0 [10000, 256] (`encoder.q0`).
    pub q0: TensorId,
    /// Layer 0: a_0 = TSA_0(x_0) incl. residual, b_0 = SCA_0(y_0) incl. residual
    /// (`encoder.layer0.tsa_out`, `encoder.layer0.sca_out`).
    pub layer0_tsa_out: TensorId,
    pub layer0_sca_out: TensorId,
    /// Camera tokens F [6, 12, 20, 256] (`encoder.camera_tokens`).
    pub camera_tokens: TensorId,
    /// The graph inputs the caller must write every run (= [`INPUT_NAMES`]).
    pub input_names: [&'static str; 5],
}

/// Add the encoder to `g`. `img_feats`: [6, 256, 12, 20] NCHW (the FPN output). `prev_bev`:
/// [10000, 256], read only when `history` is true (TSA value = (prev_bev, Q0)); with
/// `history = false` it is not bound and may be any tensor. Creates the 5 graph inputs of
/// [`INPUT_NAMES`] (write them from [`EncoderFrameInputs::as_inputs`]).
impl EncoderWeights {
    pub fn build(
        &self,
        g: &mut Graph,
        img_feats: TensorId,
        prev_bev: TensorId,
        history: bool,
    ) -> Result<EncoderOutputs> {
        let w = self;
        if g.shape(img_feats) != [NUM_CAMS, EMBED, FEAT_H, FEAT_W] {
            return Err(Error::Graph(format!(
                "encoder: img_feats shape {:?}, expected [6, 256, 12, 20]",
                g.shape(img_feats)
            )));
        }
        if history && g.shape(prev_bev) != [NUM_QUERIES, EMBED] {
            return Err(Error::Graph(format!(
                "encoder: prev_bev shape {:?}, expected [10000, 256]",
                g.shape(prev_bev)
            )));
        }
        if w.layers.len() != NUM_LAYERS {
            return Err(Error::Graph(format!("encoder: {} layers loaded, expected {NUM_LAYERS}", w.layers.len())));
        }
        let prev_stage = g.stage().to_string();
        g.set_stage("encoder.prologue");
        let can = g.input(INPUT_CAN_BUS, &[1, 18], DType::F32);
        let ref2d = g.input(INPUT_REF_2D, &[2, NUM_QUERIES, 2], DType::F32);
        let ref_cam = g.input(INPUT_REF_CAM, &[NUM_CAMS, NUM_QUERIES, NUM_ANCHORS, 2], DType::F32);
        let hit = g.input(INPUT_HIT, &[NUM_CAMS, NUM_QUERIES], DType::F32);
        let count = g.input(INPUT_COUNT, &[NUM_QUERIES], DType::F32);

        let ext = |g: &mut Graph, name: &str, t: &GpuTensor| g.external(name, t);
        // §4 camera tokens.
        let p_nhwc = permute(g, "encoder.img_feats_nhwc", img_feats, &[0, 2, 3, 1])?;
        let cl = ext(g, "cams_embeds + level_embeds[0]", &w.cam_level);
        let feats = add(g, "encoder.camera_tokens", p_nhwc, cl)?;
        // §5 CAN-bus MLP and Q0.
        let (w0, b0, w2, b2) = (
            ext(g, "can_bus_mlp.0.weight", &w.can_w0),
            ext(g, "can_bus_mlp.0.bias", &w.can_b0),
            ext(g, "can_bus_mlp.2.weight", &w.can_w2),
            ext(g, "can_bus_mlp.2.bias", &w.can_b2),
        );
        let h1 = linear(g, "encoder.can_bus_mlp.h1", can, w0, Some(b0), Activation::Relu)?;
        let h2 = linear(g, "encoder.can_bus_mlp.h2", h1, w2, Some(b2), Activation::Relu)?;
        let (lg, lb) = (ext(g, "can_bus_mlp.norm.weight", &w.can_ln_g), ext(g, "can_bus_mlp.norm.bias", &w.can_ln_b));
        let m = layer_norm(g, "encoder.can_bus_mlp", h2, Some(lg), Some(lb), LN_EPS)?;
        let emb = ext(g, "bev_embedding", &w.bev_embedding);
        let q0 = add(g, "encoder.q0", emb, m)?;
        let pos = ext(g, "bev_pos", &w.bev_pos);

        let mut x = q0;
        let mut layer_outs = Vec::with_capacity(NUM_LAYERS);
        let mut l0 = (q0, q0);
        for (l, lw) in w.layers.iter().enumerate() {
            let n = |s: &str| format!("encoder.layer{l}.{s}");
            let e = |g: &mut Graph, s: &str, t: &GpuTensor| g.external(&format!("encoder.layers.{l}.{s}"), t);
            // --- TSA (§8.2) ---
            g.set_stage(&n("tsa"));
            let (v0, v1) = if history { (prev_bev, q0) } else { (x, x) };
            let qp = add(g, &n("tsa.query_pos"), x, pos)?;
            let (wv, wq, bo) = (
                e(g, "tsa offlog value half", &lw.tsa_offlog_w_value),
                e(g, "tsa offlog query half", &lw.tsa_offlog_w_query),
                e(g, "tsa offlog bias", &lw.tsa_offlog_b),
            );
            let part = linear(g, &n("tsa.offlog_value"), v0, wv, None, Activation::None)?;
            let offlog = linear_residual(g, &n("tsa.offlog"), qp, wq, Some(bo), Some(part), Activation::None)?;
            let (vw, vb) = (
                e(g, "attentions.0.value_proj.weight", &lw.tsa_value_w),
                e(g, "attentions.0.value_proj.bias", &lw.tsa_value_b),
            );
            let vp0 = linear(g, &n("tsa.value0"), v0, vw, Some(vb), Activation::None)?;
            let vp1 = if history { linear(g, &n("tsa.value1"), v1, vw, Some(vb), Activation::None)? } else { vp0 };
            let samp = deformable_tsa(g, &n("tsa.sampling"), offlog, ref2d, vp0, vp1, HEADS, (BEV_H, BEV_W))?;
            let (ow, ob) = (
                e(g, "attentions.0.output_proj.weight", &lw.tsa_out_w),
                e(g, "attentions.0.output_proj.bias", &lw.tsa_out_b),
            );
            let a = linear_residual(g, &n("tsa_out"), samp, ow, Some(ob), Some(x), Activation::None)?;
            let (g0, b0) = (e(g, "norms.0.weight", &lw.norms[0].0), e(g, "norms.0.bias", &lw.norms[0].1));
            let y = layer_norm(g, &n("norm0"), a, Some(g0), Some(b0), LN_EPS)?;
            // --- SCA (§8.3) ---
            g.set_stage(&n("sca"));
            let (vw, vb) =
                (e(g, "sca value_proj.weight", &lw.sca_value_w), e(g, "sca value_proj.bias", &lw.sca_value_b));
            let vc = linear(g, &n("sca.value"), feats, vw, Some(vb), Activation::None)?;
            let (sw, sb) = (e(g, "sca offlog", &lw.sca_offlog_w), e(g, "sca offlog bias", &lw.sca_offlog_b));
            let offlog = linear(g, &n("sca.offlog"), y, sw, Some(sb), Activation::None)?;
            let slots = deformable_sca(
                g,
                &n("sca.sampling"),
                offlog,
                ref_cam,
                hit,
                count,
                vc,
                NUM_CAMS,
                HEADS,
                (FEAT_H, FEAT_W),
            )?;
            let (ow, ob) = (
                e(g, "attentions.1.output_proj.weight", &lw.sca_out_w),
                e(g, "attentions.1.output_proj.bias", &lw.sca_out_b),
            );
            let b = linear_residual(g, &n("sca_out"), slots, ow, Some(ob), Some(y), Activation::None)?;
            let (g1, b1) = (e(g, "norms.1.weight", &lw.norms[1].0), e(g, "norms.1.bias", &lw.norms[1].1));
            let z = layer_norm(g, &n("norm1"), b, Some(g1), Some(b1), LN_EPS)?;
            // --- FFN (§8.4) ---
            g.set_stage(&n("ffn"));
            let (f0w, f0b) = (e(g, "ffns.0.layers.0.0.weight", &lw.ffn0_w), e(g, "ffns.0.layers.0.0.bias", &lw.ffn0_b));
            let hdn = linear(g, &n("ffn.hidden"), z, f0w, Some(f0b), Activation::Relu)?;
            let (f1w, f1b) = (e(g, "ffns.0.layers.1.weight", &lw.ffn1_w), e(g, "ffns.0.layers.1.bias", &lw.ffn1_b));
            let c = linear_residual(g, &n("ffn_out"), hdn, f1w, Some(f1b), Some(z), Activation::None)?;
            let (g2, b2) = (e(g, "norms.2.weight", &lw.norms[2].0), e(g, "norms.2.bias", &lw.norms[2].1));
            let name = if l + 1 == NUM_LAYERS { "encoder.bev".to_string() } else { format!("encoder.bev_layer{l}") };
            x = layer_norm(g, &name, c, Some(g2), Some(b2), LN_EPS)?;
            if l == 0 {
                l0 = (a, b);
            }
            layer_outs.push(x);
        }
        g.set_stage(&prev_stage);
        Ok(EncoderOutputs {
            bev: x,
            bev_layer0: layer_outs[0],
            bev_layer1: layer_outs[1],
            can_bus_mlp: m,
            q0,
            layer0_tsa_out: l0.0,
            layer0_sca_out: l0.1,
            camera_tokens: feats,
            input_names: INPUT_NAMES,
        })
    }
}

/// FLOPs of one encoder frame as counted per op (matmuls 2·M·N·K, sampling 10 per point and
/// channel, the small element-wise ops and LayerNorms ignored). SCA sampling is counted for
/// Σ_c hit query–camera pairs (`pairs`, ~10 000–20 000; pass 10 000 if unknown).
pub fn encoder_flops(history: bool, pairs: usize) -> u64 {
    let q = NUM_QUERIES as u64;
    let c = EMBED as u64;
    let mm = |m: u64, n: u64, k: u64| 2 * m * n * k;
    let tokens = (NUM_CAMS * FEAT_H * FEAT_W) as u64;
    let per_layer = mm(q, OFFLOG as u64, 2 * c)      // TSA offsets + logits (both halves)
        + mm(q, c, c) * if history { 2 } else { 1 }  // TSA value_proj
        + q * c * 8 * 10                             // TSA sampling (2 slots × 4 points)
        + mm(q, c, c)                                // TSA output_proj
        + mm(tokens, c, c)                           // SCA value_proj
        + mm(q, OFFLOG as u64, c)                    // SCA offsets + logits
        + pairs as u64 * c * 8 * 10                  // SCA sampling (8 points per hit camera)
        + mm(q, c, c)                                // SCA output_proj
        + mm(q, FFN_DIM as u64, c) * 2; // FFN
    NUM_LAYERS as u64 * per_layer + mm(1, 128, 18) + mm(1, c, 128)
}

/// The per-frame host inputs of the encoder graph, computed from the frame's lidar2img and the
/// **modified** can_bus (after [`crate::model::scene_state::SceneState::begin_frame`]).
#[derive(Clone, Debug)]
pub struct EncoderFrameInputs {
    /// f32 copy of the modified can_bus.
    pub can_bus: [f32; 18],
    /// §6 shift [x, y].
    pub shift: [f32; 2],
    /// [2, 10000, 2].
    pub hybrid_ref_2d: Vec<f32>,
    /// reference_points_cam, bev_mask, hit, count (§7.3–7.4).
    pub geometry: CameraGeometry,
}

impl EncoderFrameInputs {
    /// Geometry in f32 (padded image 384 × 640), shift in f64.
    pub fn new(lidar2img: &[[f64; 16]; NUM_CAMS], can_bus_modified: &[f64; 18]) -> Self {
        let geometry = geometry::point_sampling(lidar2img, geometry::IMG_PAD_H, geometry::IMG_PAD_W);
        Self::with_geometry(geometry, can_bus_modified)
    }

    /// Reuse a computed [`CameraGeometry`] (it depends only on lidar2img).
    pub fn with_geometry(geometry: CameraGeometry, can_bus_modified: &[f64; 18]) -> Self {
        let shift = geometry::compute_shift(can_bus_modified);
        Self {
            can_bus: geometry::can_bus_f32(can_bus_modified),
            shift,
            hybrid_ref_2d: geometry::hybrid_ref_2d(shift),
            geometry,
        }
    }

    /// (name, values) pairs for `Plan::run`, one per [`INPUT_NAMES`] entry.
    pub fn as_inputs(&self) -> Vec<(&'static str, &[f32])> {
        vec![
            (INPUT_CAN_BUS, &self.can_bus[..]),
            (INPUT_REF_2D, &self.hybrid_ref_2d),
            (INPUT_REF_CAM, &self.geometry.reference_points_cam),
            (INPUT_HIT, &self.geometry.hit),
            (INPUT_COUNT, &self.geometry.count),
        ]
    }
}
