//! The planning head (`pts_bbox_head`, `SSRHead`) at inference, ssr-head.md §2: navigation SE gate,
//! scenes TokenLearner, latent decoder (3 post-norm self-attention layers), way decoder (one
//! cross-attention layer) and the `ego_fut_decoder` MLP.
//!
//! Everything that depends only on weights is computed on the host at load: the BEV positional
//! encoding `P` (§2.2), the navigation gate table `g(k)` for the three commands (§2.4), the
//! way-point split `Wpos | W0` and `W0 + Wpos` (§2.9). The per-frame command enters the graph as
//! the input [`NAVI_GATE_INPUT`] (the gate row of the command, written by the host each run).
//!
//! Graph stages: `head.navi`, `head.tokenlearner`, `head.latent_decoder`, `head.way_decoder`,
//! `head.ego_fut_decoder`.
//!
//! Beside the graph builder lives a plain CPU reference of the same head ([`head_reference`]),
//! built from the kernels' CPU references, for the tests.

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::graph::TensorId;
use crate::kernels::attention::{attention, attention_reference, Cols};
use crate::kernels::elementwise::{add, mul};
use crate::kernels::matmul::{linear, linear_residual, matmul, matmul_reference, Activation, BLayout, MatmulOptions};
use crate::kernels::norm::{
    concat_last_reference, group_norm1_concat, group_norm1_reference, layer_norm, layer_norm_reference,
};
use crate::kernels::softmax::{softmax, softmax_reference};
use crate::kernels::Graph;
use crate::model::vars::Vars;
use crate::model::StageOptions;
use crate::tensor::{DType, GpuTensor};
use crate::weights::Weights;

/// Embed dims.
pub const C: usize = 256;
/// BEV cells (100 × 100).
pub const N_BEV: usize = 10_000;
/// Scene tokens.
pub const N_TOKENS: usize = 16;
/// Future steps per mode.
pub const FUT_TS: usize = 6;
/// Modes (= commands).
pub const MODES: usize = 3;
/// Way-point queries (modes × steps).
pub const N_WAY: usize = MODES * FUT_TS;
/// Attention heads and head dimension of every MultiheadAttention of the head.
pub const HEADS: usize = 8;
pub const HEAD_DIM: usize = C / HEADS;
/// TokenLearner bottleneck.
pub const TL_HIDDEN: usize = 64;
/// FFN hidden width.
pub const FFN_HIDDEN: usize = 512;

/// Per-frame graph input: the navigation gate `g(k_cmd)` ([256]), from [`HeadWeights::navi_gate`].
pub const NAVI_GATE_INPUT: &str = "head.navi_gate";

const LN_EPS: f32 = 1e-5;
const GN_EPS: f32 = 1e-6;

/// Who needs the keys, for the errors of [`Vars`].
const STAGE: &str = "the planning head";

/// `k_cmd` of ssr-head.md §2.3: the index of the first nonzero entry of the one-hot command.
/// Errors on non-finite entries and on an all-zero command (io.md §2).
pub fn command_index(command: &[f32; 3]) -> Result<usize> {
    if let Some(i) = command.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(format!("command[{i}] is {} (must be finite)", command[i])));
    }
    command
        .iter()
        .position(|&v| v != 0.0)
        .ok_or_else(|| Error::InvalidInput("command is all zeros: expected a one-hot [right, left, straight]".into()))
}

// ---------------------------------------------------------------------------------------------
// One post-norm transformer layer (mmcv BaseTransformerLayer, ssr-head.md §2.7)
// ---------------------------------------------------------------------------------------------

/// Host copy of one layer's 12 tensors.
#[derive(Clone, Debug)]
pub struct LayerHost {
    pub in_w: Vec<f32>,
    pub in_b: Vec<f32>,
    pub out_w: Vec<f32>,
    pub out_b: Vec<f32>,
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
    pub ln0_w: Vec<f32>,
    pub ln0_b: Vec<f32>,
    pub ln1_w: Vec<f32>,
    pub ln1_b: Vec<f32>,
}

impl LayerHost {
    /// Read the layer under scope `v` (e.g. `pts_bbox_head.latent_decoder.layers.0`).
    pub fn load(v: &Vars) -> Result<Self> {
        let g = |s: &str, shape: &[usize]| v.get_vec(shape, s);
        Ok(Self {
            in_w: g("attentions.0.attn.in_proj_weight", &[3 * C, C])?,
            in_b: g("attentions.0.attn.in_proj_bias", &[3 * C])?,
            out_w: g("attentions.0.attn.out_proj.weight", &[C, C])?,
            out_b: g("attentions.0.attn.out_proj.bias", &[C])?,
            w1: g("ffns.0.layers.0.0.weight", &[FFN_HIDDEN, C])?,
            b1: g("ffns.0.layers.0.0.bias", &[FFN_HIDDEN])?,
            w2: g("ffns.0.layers.1.weight", &[C, FFN_HIDDEN])?,
            b2: g("ffns.0.layers.1.bias", &[C])?,
            ln0_w: g("norms.0.weight", &[C])?,
            ln0_b: g("norms.0.bias", &[C])?,
            ln1_w: g("norms.1.weight", &[C])?,
            ln1_b: g("norms.1.bias", &[C])?,
        })
    }
}

/// One layer on the device. The q and k rows of `in_proj` are kept together ([512, 256]) so that
/// one matmul projects q and k of a self-attention layer (their input is the same `x + pos`).
#[derive(Clone, Debug)]
pub struct LayerGpu {
    name: String,
    qk_w: GpuTensor,
    qk_b: GpuTensor,
    v_w: GpuTensor,
    v_b: GpuTensor,
    out_w: GpuTensor,
    out_b: GpuTensor,
    w1: GpuTensor,
    b1: GpuTensor,
    w2: GpuTensor,
    b2: GpuTensor,
    ln0_w: GpuTensor,
    ln0_b: GpuTensor,
    ln1_w: GpuTensor,
    ln1_b: GpuTensor,
}

impl LayerGpu {
    pub fn upload(ctx: &GpuContext, name: &str, h: &LayerHost) -> Result<Self> {
        let u = |s: &str, shape: &[usize], d: &[f32]| {
            GpuTensor::from_f32(ctx, &format!("{name}.{s}"), shape, d, DType::F32)
        };
        Ok(Self {
            name: name.to_string(),
            qk_w: u("in_proj_weight[q|k]", &[2 * C, C], &h.in_w[..2 * C * C])?,
            qk_b: u("in_proj_bias[q|k]", &[2 * C], &h.in_b[..2 * C])?,
            v_w: u("in_proj_weight[v]", &[C, C], &h.in_w[2 * C * C..])?,
            v_b: u("in_proj_bias[v]", &[C], &h.in_b[2 * C..])?,
            out_w: u("out_proj.weight", &[C, C], &h.out_w)?,
            out_b: u("out_proj.bias", &[C], &h.out_b)?,
            w1: u("ffn.w1", &[FFN_HIDDEN, C], &h.w1)?,
            b1: u("ffn.b1", &[FFN_HIDDEN], &h.b1)?,
            w2: u("ffn.w2", &[C, FFN_HIDDEN], &h.w2)?,
            b2: u("ffn.b2", &[C], &h.b2)?,
            ln0_w: u("norms.0.weight", &[C], &h.ln0_w)?,
            ln0_b: u("norms.0.bias", &[C], &h.ln0_b)?,
            ln1_w: u("norms.1.weight", &[C], &h.ln1_w)?,
            ln1_b: u("norms.1.bias", &[C], &h.ln1_b)?,
        })
    }
}

fn ext(g: &mut Graph, t: &GpuTensor, name: &str) -> TensorId {
    g.external(name, t)
}

/// Add one post-norm layer: `x1 = LN0(x + MHA(q_in, k_in, v = mem))`, `LN1(x1 + FFN(x1))`.
///
/// * self-attention: `mem = None`, `k_in = q_in = x + pos` (`pos = None`: no positional encoding);
/// * cross-attention: `mem = Some((m, mpos))`, `k_in = m + mpos`, `v = m`.
///
/// `q_in` may be given precomputed (constant queries); otherwise it is `x + pos`.
pub(crate) fn transformer_layer(
    g: &mut Graph,
    label: &str,
    lw: &LayerGpu,
    x: TensorId,
    pos: Option<TensorId>,
    q_in: Option<TensorId>,
    mem: Option<(TensorId, Option<TensorId>)>,
) -> Result<TensorId> {
    let n = &lw.name;
    let qk_w = ext(g, &lw.qk_w, &format!("{n}.in_proj_weight[q|k]"));
    let qk_b = ext(g, &lw.qk_b, &format!("{n}.in_proj_bias[q|k]"));
    let v_w = ext(g, &lw.v_w, &format!("{n}.in_proj_weight[v]"));
    let v_b = ext(g, &lw.v_b, &format!("{n}.in_proj_bias[v]"));
    let q_in = match (q_in, pos) {
        (Some(q), _) => q,
        (None, Some(p)) => add(g, &format!("{label}.q_in"), x, p)?,
        (None, None) => x,
    };
    let scale = 1.0 / (HEAD_DIM as f32).sqrt();
    let o = match mem {
        None => {
            // q | k from one projection of x + pos; v from x.
            let qk = linear(g, &format!("{label}.qk"), q_in, qk_w, Some(qk_b), Activation::None)?;
            let v = linear(g, &format!("{label}.v"), x, v_w, Some(v_b), Activation::None)?;
            attention(
                g,
                &format!("{label}.attn"),
                Cols::at(qk, 0),
                Cols::at(qk, C),
                Cols::all(v),
                HEADS,
                HEAD_DIM,
                scale,
            )?
        }
        Some((m, mpos)) => {
            let k_in = match mpos {
                Some(p) => add(g, &format!("{label}.k_in"), m, p)?,
                None => m,
            };
            // The q rows of the [q|k] projection for the queries, the k rows for the memory.
            let qq = linear(g, &format!("{label}.q"), q_in, qk_w, Some(qk_b), Activation::None)?;
            let kk = linear(g, &format!("{label}.k"), k_in, qk_w, Some(qk_b), Activation::None)?;
            let v = linear(g, &format!("{label}.v"), m, v_w, Some(v_b), Activation::None)?;
            attention(
                g,
                &format!("{label}.attn"),
                Cols::at(qq, 0),
                Cols::at(kk, C),
                Cols::all(v),
                HEADS,
                HEAD_DIM,
                scale,
            )?
        }
    };
    let out_w = ext(g, &lw.out_w, &format!("{n}.out_proj.weight"));
    let out_b = ext(g, &lw.out_b, &format!("{n}.out_proj.bias"));
    let a = linear_residual(g, &format!("{label}.attn_out"), o, out_w, Some(out_b), Some(x), Activation::None)?;
    let (l0w, l0b) =
        (ext(g, &lw.ln0_w, &format!("{n}.norms.0.weight")), ext(g, &lw.ln0_b, &format!("{n}.norms.0.bias")));
    let x1 = layer_norm(g, &format!("{label}.norm0"), a, Some(l0w), Some(l0b), LN_EPS)?;
    let (w1, b1) = (ext(g, &lw.w1, &format!("{n}.ffn.w1")), ext(g, &lw.b1, &format!("{n}.ffn.b1")));
    let (w2, b2) = (ext(g, &lw.w2, &format!("{n}.ffn.w2")), ext(g, &lw.b2, &format!("{n}.ffn.b2")));
    let h = linear(g, &format!("{label}.ffn1"), x1, w1, Some(b1), Activation::Relu)?;
    let f = linear_residual(g, &format!("{label}.ffn2"), h, w2, Some(b2), Some(x1), Activation::None)?;
    let (l1w, l1b) =
        (ext(g, &lw.ln1_w, &format!("{n}.norms.1.weight")), ext(g, &lw.ln1_b, &format!("{n}.norms.1.bias")));
    layer_norm(g, label, f, Some(l1w), Some(l1b), LN_EPS)
}

/// CPU reference of a linear `y = act(x·Wᵀ + b)` for x [rows, k], W [n, k].
pub(crate) fn lin_ref(x: &[f32], w: &[f32], b: Option<&[f32]>, n: usize, act: Activation) -> Vec<f32> {
    let k = w.len() / n;
    matmul_reference(x, w, b, None, 1, x.len() / k, n, k, BLayout::NK, act)
}

fn add_ref(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| (*x as f64 + *y as f64) as f32).collect()
}

/// CPU reference of [`transformer_layer`] (same argument meanings; `q_in` defaults to x + pos).
pub fn transformer_layer_reference(
    lw: &LayerHost,
    x: &[f32],
    pos: Option<&[f32]>,
    mem: Option<(&[f32], Option<&[f32]>)>,
) -> Vec<f32> {
    let q_in = match pos {
        Some(p) => add_ref(x, p),
        None => x.to_vec(),
    };
    let (kv, k_in) = match mem {
        None => (x.to_vec(), q_in.clone()),
        Some((m, mp)) => (m.to_vec(), mp.map_or_else(|| m.to_vec(), |p| add_ref(m, p))),
    };
    let (wq, wk, wv) = (&lw.in_w[..C * C], &lw.in_w[C * C..2 * C * C], &lw.in_w[2 * C * C..]);
    let (bq, bk, bv) = (&lw.in_b[..C], &lw.in_b[C..2 * C], &lw.in_b[2 * C..]);
    let q = lin_ref(&q_in, wq, Some(bq), C, Activation::None);
    let k = lin_ref(&k_in, wk, Some(bk), C, Activation::None);
    let v = lin_ref(&kv, wv, Some(bv), C, Activation::None);
    let (lq, lk) = (q.len() / C, k.len() / C);
    let o = attention_reference(&q, &k, &v, lq, lk, HEADS, HEAD_DIM, 1.0 / (HEAD_DIM as f32).sqrt());
    let a = matmul_reference(&o, &lw.out_w, Some(&lw.out_b), Some(x), 1, lq, C, C, BLayout::NK, Activation::None);
    let x1 = layer_norm_reference(&a, C, Some(&lw.ln0_w), Some(&lw.ln0_b), LN_EPS);
    let h = lin_ref(&x1, &lw.w1, Some(&lw.b1), FFN_HIDDEN, Activation::Relu);
    let f = matmul_reference(&h, &lw.w2, Some(&lw.b2), Some(&x1), 1, lq, C, FFN_HIDDEN, BLayout::NK, Activation::None);
    layer_norm_reference(&f, C, Some(&lw.ln1_w), Some(&lw.ln1_b), LN_EPS)
}

// ---------------------------------------------------------------------------------------------
// Head weights
// ---------------------------------------------------------------------------------------------

/// Host copy of the planning head's weights plus the load-time precomputations.
#[derive(Clone, Debug)]
pub struct HeadHost {
    /// BEV positional encoding P [10000, 256] (§2.2).
    pub pos: Vec<f32>,
    /// Navigation gates g(k) for k = 0, 1, 2 (§2.4).
    pub gates: [Vec<f32>; 3],
    pub tl_gamma: Vec<f32>,
    pub tl_beta: Vec<f32>,
    pub tl_fc1_w: Vec<f32>,
    pub tl_fc1_b: Vec<f32>,
    pub tl_fc2_w: Vec<f32>,
    pub tl_fc2_b: Vec<f32>,
    pub latent: Vec<LayerHost>,
    /// Way-point positional part Wpos = way_point[:, 0:256] and content W0 = way_point[:, 256:].
    pub way_pos: Vec<f32>,
    pub way_content: Vec<f32>,
    pub way: LayerHost,
    /// ego_fut_decoder.{0,2,4}: (weight, bias).
    pub ego: [(Vec<f32>, Vec<f32>); 3],
}

/// The BEV positional encoding of `LearnedPositionalEncoding` (ssr-head.md §2.2):
/// `P[i·100 + j] = [col_embed[j] | row_embed[i]]`.
pub fn bev_positional_encoding(row_embed: &[f32], col_embed: &[f32]) -> Vec<f32> {
    let half = C / 2;
    let mut p = vec![0f32; N_BEV * C];
    for i in 0..100 {
        for j in 0..100 {
            let r = &mut p[(i * 100 + j) * C..(i * 100 + j + 1) * C];
            r[..half].copy_from_slice(&col_embed[j * half..(j + 1) * half]);
            r[half..].copy_from_slice(&row_embed[i * half..(i + 1) * half]);
        }
    }
    p
}

impl HeadHost {
    pub fn load(w: &Weights) -> Result<Self> {
        let h = Vars::root(w, STAGE).pp("pts_bbox_head");
        let g = |s: &str, shape: &[usize]| h.get_vec(shape, s);
        let row = g("positional_encoding.row_embed.weight", &[100, C / 2])?;
        let col = g("positional_encoding.col_embed.weight", &[100, C / 2])?;
        let pos = bev_positional_encoding(&row, &col);
        let emb = g("navi_embedding.weight", &[3, C])?;
        let (rw, rb) = (g("navi_se.mlp_reduce.weight", &[C, C])?, g("navi_se.mlp_reduce.bias", &[C])?);
        let (ew, eb) = (g("navi_se.mlp_expand.weight", &[C, C])?, g("navi_se.mlp_expand.bias", &[C])?);
        let gate = |k: usize| {
            let z = lin_ref(&emb[k * C..(k + 1) * C], &rw, Some(&rb), C, Activation::Relu);
            lin_ref(&z, &ew, Some(&eb), C, Activation::Sigmoid)
        };
        let gates = [gate(0), gate(1), gate(2)];
        let latent =
            (0..3).map(|l| LayerHost::load(&h.pp(format!("latent_decoder.layers.{l}")))).collect::<Result<Vec<_>>>()?;
        let wp = g("way_point.weight", &[N_WAY, 2 * C])?;
        let way_pos: Vec<f32> = wp.chunks(2 * C).flat_map(|r| r[..C].to_vec()).collect();
        let way_content: Vec<f32> = wp.chunks(2 * C).flat_map(|r| r[C..].to_vec()).collect();
        let ego = [
            (g("ego_fut_decoder.0.weight", &[C, C])?, g("ego_fut_decoder.0.bias", &[C])?),
            (g("ego_fut_decoder.2.weight", &[C, C])?, g("ego_fut_decoder.2.bias", &[C])?),
            (g("ego_fut_decoder.4.weight", &[2, C])?, g("ego_fut_decoder.4.bias", &[2])?),
        ];
        Ok(Self {
            pos,
            gates,
            tl_gamma: g("tokenlearner.layer_norm.weight", &[2 * C])?,
            tl_beta: g("tokenlearner.layer_norm.bias", &[2 * C])?,
            tl_fc1_w: g("tokenlearner.mlp.fc1.weight", &[TL_HIDDEN, 2 * C])?,
            tl_fc1_b: g("tokenlearner.mlp.fc1.bias", &[TL_HIDDEN])?,
            tl_fc2_w: g("tokenlearner.mlp.fc2.weight", &[N_TOKENS, TL_HIDDEN])?,
            tl_fc2_b: g("tokenlearner.mlp.fc2.bias", &[N_TOKENS])?,
            latent,
            way_pos,
            way_content,
            way: LayerHost::load(&h.pp("way_decoder.layers.0"))?,
            ego,
        })
    }
}

/// The planning head's weights on the device (uploaded once, shared by every session), plus the
/// host-side gate table.
#[derive(Clone, Debug)]
pub struct HeadWeights {
    gates: [Vec<f32>; 3],
    pos: GpuTensor,
    tl_gamma: GpuTensor,
    tl_beta: GpuTensor,
    tl_fc1_w: GpuTensor,
    tl_fc1_b: GpuTensor,
    tl_fc2_w: GpuTensor,
    tl_fc2_b: GpuTensor,
    latent: Vec<LayerGpu>,
    /// W0 + Wpos (the way decoder's q_in) and W0 (its identity).
    way_q_in: GpuTensor,
    way_content: GpuTensor,
    way: LayerGpu,
    ego: Vec<(GpuTensor, GpuTensor)>,
}

impl HeadWeights {
    /// Read, precompute and upload the head's weights (ssr-head.md §7.2 keys). The head is f32 at
    /// every precision, so `_opts` changes nothing.
    pub fn load(ctx: &GpuContext, w: &Weights, _opts: &StageOptions) -> Result<Self> {
        Self::from_host(ctx, &HeadHost::load(w)?)
    }

    pub fn from_host(ctx: &GpuContext, h: &HeadHost) -> Result<Self> {
        let p = "pts_bbox_head";
        let u =
            |s: &str, shape: &[usize], d: &[f32]| GpuTensor::from_f32(ctx, &format!("{p}.{s}"), shape, d, DType::F32);
        let latent = h
            .latent
            .iter()
            .enumerate()
            .map(|(l, lh)| LayerGpu::upload(ctx, &format!("{p}.latent_decoder.layers.{l}"), lh))
            .collect::<Result<Vec<_>>>()?;
        let q_in = add_ref(&h.way_content, &h.way_pos);
        let dims = [(C, C), (C, C), (2, C)];
        let ego = h
            .ego
            .iter()
            .zip(dims)
            .enumerate()
            .map(|(i, ((wt, b), (n, k)))| {
                Ok((
                    u(&format!("ego_fut_decoder.{}.weight", 2 * i), &[n, k], wt)?,
                    u(&format!("ego_fut_decoder.{}.bias", 2 * i), &[n], b)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            gates: h.gates.clone(),
            pos: u("bev_pos (P)", &[N_BEV, C], &h.pos)?,
            tl_gamma: u("tokenlearner.layer_norm.weight", &[2 * C], &h.tl_gamma)?,
            tl_beta: u("tokenlearner.layer_norm.bias", &[2 * C], &h.tl_beta)?,
            tl_fc1_w: u("tokenlearner.mlp.fc1.weight", &[TL_HIDDEN, 2 * C], &h.tl_fc1_w)?,
            tl_fc1_b: u("tokenlearner.mlp.fc1.bias", &[TL_HIDDEN], &h.tl_fc1_b)?,
            tl_fc2_w: u("tokenlearner.mlp.fc2.weight", &[N_TOKENS, TL_HIDDEN], &h.tl_fc2_w)?,
            tl_fc2_b: u("tokenlearner.mlp.fc2.bias", &[N_TOKENS], &h.tl_fc2_b)?,
            latent,
            way_q_in: u("way_point (W0 + Wpos)", &[N_WAY, C], &q_in)?,
            way_content: u("way_point (W0)", &[N_WAY, C], &h.way_content)?,
            way: LayerGpu::upload(ctx, &format!("{p}.way_decoder.layers.0"), &h.way)?,
            ego,
        })
    }

    /// The gate row `g(k_cmd)` to write into [`NAVI_GATE_INPUT`] for a command index 0..3.
    pub fn navi_gate(&self, k_cmd: usize) -> Result<&[f32]> {
        self.gates
            .get(k_cmd)
            .map(|v| v.as_slice())
            .ok_or_else(|| Error::InvalidInput(format!("command index {k_cmd} (must be 0, 1 or 2)")))
    }

    /// The BEV positional encoding P on the device ([10000, 256]; the BEV encoder uses it too).
    pub fn bev_pos(&self) -> &GpuTensor {
        &self.pos
    }
}

/// Tensors of the head in a graph.
#[derive(Clone, Copy, Debug)]
pub struct HeadOutputs {
    /// `ego_fut_preds` as [18, 2] (row 6m + t; reshape to [3, 6, 2]): per-step deltas.
    pub ego_fut_preds: TensorId,
    /// Q0 = T[:, :256] [16, 256] (named "scene_tokens").
    pub scene_tokens: TensorId,
    /// Qpos = T[:, 256:] [16, 256].
    pub scene_pos: TensorId,
    /// S, the latent decoder output [16, 256] (named "scene_tokens_decoded").
    pub scene_tokens_decoded: TensorId,
    /// A [16, 10000] (named "token_attention").
    pub token_attention: TensorId,
}

/// Add the planning head on `bev` (B_t, [10000, 256]). Adds the per-frame input
/// [`NAVI_GATE_INPUT`] ([256]). Outputs are intermediates; mark the ones to read back.
impl HeadWeights {
    /// Add the head to `g` on B_t `bev` [10000, 256].
    pub fn build(&self, g: &mut Graph, bev: TensorId) -> Result<HeadOutputs> {
        let w = self;
        if g.shape(bev) != [N_BEV, C] {
            return Err(Error::Graph(format!("head: B_t has shape {:?}, expected [{N_BEV}, {C}]", g.shape(bev))));
        }
        // §2.3–2.4: B_navi = B_t ⊙ g(k_cmd).
        g.set_stage("head.navi");
        let gate = g.input(NAVI_GATE_INPUT, &[C], DType::F32);
        let navi = mul(g, "head.bev_navi", bev, gate)?;

        // §2.5 TokenLearner on X = [B_navi | P].
        g.set_stage("head.tokenlearner");
        let pos = ext(g, &w.pos, "bev_pos (P)");
        let (gm, bt) =
            (ext(g, &w.tl_gamma, "tokenlearner.layer_norm.weight"), ext(g, &w.tl_beta, "tokenlearner.layer_norm.bias"));
        let xn = group_norm1_concat(g, "head.tl.norm", navi, pos, Some(gm), Some(bt), GN_EPS)?;
        let (f1w, f1b) =
            (ext(g, &w.tl_fc1_w, "tokenlearner.mlp.fc1.weight"), ext(g, &w.tl_fc1_b, "tokenlearner.mlp.fc1.bias"));
        let (f2w, f2b) =
            (ext(g, &w.tl_fc2_w, "tokenlearner.mlp.fc2.weight"), ext(g, &w.tl_fc2_b, "tokenlearner.mlp.fc2.bias"));
        let hid = linear(g, "head.tl.fc1", xn, f1w, Some(f1b), Activation::Gelu)?;
        let m = linear(g, "head.tl.fc2", hid, f2w, Some(f2b), Activation::None)?;
        // Step 3: M [10000, 16] row-major *viewed* as [16, 10000] (same bytes, no transpose).
        let logits = g.tensor("head.tl.logits (view of M)", &[N_TOKENS, N_BEV], DType::F32);
        g.copy("head.tl.view", m, logits)?;
        let att = softmax(g, "token_attention", logits, 1.0)?;
        // Step 5: T = A·X over the un-normalised X, in its two halves.
        let kn = MatmulOptions { b_layout: BLayout::KN, ..Default::default() };
        let q0 = matmul(g, "scene_tokens", att, navi, None, None, kn)?;
        let qpos = matmul(g, "head.scene_pos", att, pos, None, None, kn)?;

        // §2.8 latent decoder.
        g.set_stage("head.latent_decoder");
        let mut x = q0;
        for (l, lw) in w.latent.iter().enumerate() {
            let label =
                if l + 1 == w.latent.len() { "scene_tokens_decoded".to_string() } else { format!("head.latent.{l}") };
            x = transformer_layer(g, &label, lw, x, Some(qpos), None, None)?;
        }
        let s = x;

        // §2.9–2.10 way decoder: q_in = W0 + Wpos, identity W0, k_in = S + Qpos, v = S.
        g.set_stage("head.way_decoder");
        let q_in = ext(g, &w.way_q_in, "way_point (W0 + Wpos)");
        let w0 = ext(g, &w.way_content, "way_point (W0)");
        let wq = transformer_layer(g, "head.way", &w.way, w0, None, Some(q_in), Some((s, Some(qpos))))?;

        // §2.11 ego_fut_decoder.
        g.set_stage("head.ego_fut_decoder");
        let mut y = wq;
        for (i, (wt, b)) in w.ego.iter().enumerate() {
            let (wt, b) = (
                ext(g, wt, &format!("ego_fut_decoder.{}.weight", 2 * i)),
                ext(g, b, &format!("ego_fut_decoder.{}.bias", 2 * i)),
            );
            let last = i == 2;
            let label = if last { "ego_fut_preds".to_string() } else { format!("head.ego.{}", 2 * i) };
            y = linear(g, &label, y, wt, Some(b), if last { Activation::None } else { Activation::Relu })?;
        }
        Ok(HeadOutputs {
            ego_fut_preds: y,
            scene_tokens: q0,
            scene_pos: qpos,
            scene_tokens_decoded: s,
            token_attention: att,
        })
    }
}

/// Per-step deltas [3, 6, 2] (flat, as `ego_fut_preds`) → cumulative positions per mode.
pub fn cumulative_trajectories(ego_fut_preds: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; MODES * FUT_TS * 2];
    for m in 0..MODES {
        let (mut x, mut y) = (0f32, 0f32);
        for t in 0..FUT_TS {
            let i = (m * FUT_TS + t) * 2;
            x += ego_fut_preds[i];
            y += ego_fut_preds[i + 1];
            out[i] = x;
            out[i + 1] = y;
        }
    }
    out
}

/// What [`head_reference`] computes (flat row-major, shapes as [`HeadOutputs`]).
#[derive(Clone, Debug)]
pub struct HeadReference {
    pub ego_fut_preds: Vec<f32>,
    pub scene_tokens: Vec<f32>,
    pub scene_pos: Vec<f32>,
    pub scene_tokens_decoded: Vec<f32>,
    pub token_attention: Vec<f32>,
}

/// CPU reference of the whole head (ssr-head.md §8 steps 2–6) on B_t [10000, 256].
pub fn head_reference(h: &HeadHost, bev: &[f32], k_cmd: usize) -> HeadReference {
    let gate = &h.gates[k_cmd];
    let navi: Vec<f32> = bev.iter().enumerate().map(|(i, &v)| (v as f64 * gate[i % C] as f64) as f32).collect();
    let x = concat_last_reference(&navi, C, &h.pos, C);
    let xn = group_norm1_reference(&x, 2 * C, Some(&h.tl_gamma), Some(&h.tl_beta), GN_EPS);
    let hid = lin_ref(&xn, &h.tl_fc1_w, Some(&h.tl_fc1_b), TL_HIDDEN, Activation::Gelu);
    let m = lin_ref(&hid, &h.tl_fc2_w, Some(&h.tl_fc2_b), N_TOKENS, Activation::None);
    // The .view: flat M read as [16, 10000].
    let att = softmax_reference(&m, N_BEV, 1.0);
    let t = matmul_reference(&att, &x, None, None, 1, N_TOKENS, 2 * C, N_BEV, BLayout::KN, Activation::None);
    let q0: Vec<f32> = t.chunks(2 * C).flat_map(|r| r[..C].to_vec()).collect();
    let qpos: Vec<f32> = t.chunks(2 * C).flat_map(|r| r[C..].to_vec()).collect();
    let mut s = q0.clone();
    for lw in &h.latent {
        s = transformer_layer_reference(lw, &s, Some(&qpos), None);
    }
    let wq = transformer_layer_reference(&h.way, &h.way_content, Some(&h.way_pos), Some((&s, Some(&qpos))));
    let d0 = lin_ref(&wq, &h.ego[0].0, Some(&h.ego[0].1), C, Activation::Relu);
    let d1 = lin_ref(&d0, &h.ego[1].0, Some(&h.ego[1].1), C, Activation::Relu);
    let d = lin_ref(&d1, &h.ego[2].0, Some(&h.ego[2].1), 2, Activation::None);
    HeadReference { ego_fut_preds: d, scene_tokens: q0, scene_pos: qpos, scene_tokens_decoded: s, token_attention: att }
}
