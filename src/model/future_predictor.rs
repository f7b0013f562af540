//! The Future Feature Predictor (ssr-head.md §4): MLN conditioned on the selected mode's deltas,
//! the 2-layer latent world model (self-attention without positional encoding) and the
//! TokenFuser, giving the predicted future BEV `B̂` [10000, 256].
//!
//! Only built when the future-BEV output is enabled; otherwise it adds no tensors, no weights
//! and no dispatches. The command selects the mode on the GPU: the per-frame input
//! [`COMMAND_ONEHOT_INPUT`] ([1, 3], exactly one 1) multiplies the deltas viewed as [3, 12]
//! (exact in fp32: one product by 1 plus products by 0).
//!
//! Graph stages: `ffp.mln`, `ffp.world_model`, `ffp.tokenfuser`.

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::graph::TensorId;
use crate::kernels::elementwise::{add, mul};
use crate::kernels::matmul::{linear, matmul, matmul_reference, Activation, BLayout, MatmulOptions};
use crate::kernels::norm::{group_norm1, group_norm1_reference, layer_norm, layer_norm_reference};
use crate::kernels::Graph;
use crate::model::planning_head::{
    lin_ref, transformer_layer, transformer_layer_reference, LayerGpu, LayerHost, C, FUT_TS, MODES, N_BEV, N_TOKENS,
    N_WAY,
};
use crate::model::vars::Vars;
use crate::model::StageOptions;
use crate::tensor::{DType, GpuTensor};
use crate::weights::Weights;

/// Per-frame graph input of the FFP: the one-hot of `k_cmd`, [1, 3].
pub const COMMAND_ONEHOT_INPUT: &str = "ffp.command_onehot";

/// TokenFuser bottleneck.
pub const TF_HIDDEN: usize = 64;
const GN_EPS: f32 = 1e-6;
const LN_EPS: f32 = 1e-5;

/// The one-hot row written into [`COMMAND_ONEHOT_INPUT`] for command index `k_cmd`.
pub fn command_onehot(k_cmd: usize) -> [f32; 3] {
    let mut v = [0f32; 3];
    v[k_cmd.min(2)] = 1.0;
    v
}

/// Host copy of the FFP weights (ssr-head.md §7.3, 42 keys).
#[derive(Clone, Debug)]
pub struct FfpHost {
    pub reduce_w: Vec<f32>,
    pub reduce_b: Vec<f32>,
    pub gamma_w: Vec<f32>,
    pub gamma_b: Vec<f32>,
    pub beta_w: Vec<f32>,
    pub beta_b: Vec<f32>,
    pub world_model: Vec<LayerHost>,
    pub norm_w: Vec<f32>,
    pub norm_b: Vec<f32>,
    pub norm1_w: Vec<f32>,
    pub norm1_b: Vec<f32>,
    pub norm2_w: Vec<f32>,
    pub norm2_b: Vec<f32>,
    pub dense_w: Vec<f32>,
    pub dense_b: Vec<f32>,
    pub fc1_w: Vec<f32>,
    pub fc1_b: Vec<f32>,
    pub fc2_w: Vec<f32>,
    pub fc2_b: Vec<f32>,
}

impl FfpHost {
    pub fn load(w: &Weights) -> Result<Self> {
        let root = Vars::root(w, "the Future Feature Predictor");
        let g = |s: &str, shape: &[usize]| root.get_vec(shape, s);
        let m = root.pp("pts_bbox_head.action_mln");
        let wp = 2 * FUT_TS;
        Ok(Self {
            reduce_w: m.get_vec(&[C, wp], "reduce.0.weight")?,
            reduce_b: m.get_vec(&[C], "reduce.0.bias")?,
            gamma_w: m.get_vec(&[C, C], "gamma.weight")?,
            gamma_b: m.get_vec(&[C], "gamma.bias")?,
            beta_w: m.get_vec(&[C, C], "beta.weight")?,
            beta_b: m.get_vec(&[C], "beta.bias")?,
            world_model: (0..2)
                .map(|l| LayerHost::load(&root.pp(format!("latent_world_model.layers.{l}"))))
                .collect::<Result<_>>()?,
            norm_w: g("tokenfuser.norm.weight", &[C])?,
            norm_b: g("tokenfuser.norm.bias", &[C])?,
            norm1_w: g("tokenfuser.norm1.weight", &[C])?,
            norm1_b: g("tokenfuser.norm1.bias", &[C])?,
            norm2_w: g("tokenfuser.norm2.weight", &[C])?,
            norm2_b: g("tokenfuser.norm2.bias", &[C])?,
            dense_w: g("tokenfuser.dense.weight", &[TF_HIDDEN, N_TOKENS])?,
            dense_b: g("tokenfuser.dense.bias", &[TF_HIDDEN])?,
            fc1_w: g("tokenfuser.mlp.fc1.weight", &[TF_HIDDEN, C])?,
            fc1_b: g("tokenfuser.mlp.fc1.bias", &[TF_HIDDEN])?,
            fc2_w: g("tokenfuser.mlp.fc2.weight", &[TF_HIDDEN, TF_HIDDEN])?,
            fc2_b: g("tokenfuser.mlp.fc2.bias", &[TF_HIDDEN])?,
        })
    }
}

/// The FFP weights on the device.
#[derive(Clone, Debug)]
pub struct FfpWeights {
    t: Vec<(String, GpuTensor)>,
    world_model: Vec<LayerGpu>,
}

impl FfpWeights {
    /// Read and upload the 42 FFP keys (f32 at every precision, so `_opts` changes nothing).
    pub fn load(ctx: &GpuContext, w: &Weights, _opts: &StageOptions) -> Result<Self> {
        Self::from_host(ctx, &FfpHost::load(w)?)
    }

    pub fn from_host(ctx: &GpuContext, h: &FfpHost) -> Result<Self> {
        let wp = 2 * FUT_TS;
        let list: Vec<(&str, Vec<usize>, &[f32])> = vec![
            ("action_mln.reduce.0.weight", vec![C, wp], &h.reduce_w),
            ("action_mln.reduce.0.bias", vec![C], &h.reduce_b),
            ("action_mln.gamma.weight", vec![C, C], &h.gamma_w),
            ("action_mln.gamma.bias", vec![C], &h.gamma_b),
            ("action_mln.beta.weight", vec![C, C], &h.beta_w),
            ("action_mln.beta.bias", vec![C], &h.beta_b),
            ("tokenfuser.norm.weight", vec![C], &h.norm_w),
            ("tokenfuser.norm.bias", vec![C], &h.norm_b),
            ("tokenfuser.norm1.weight", vec![C], &h.norm1_w),
            ("tokenfuser.norm1.bias", vec![C], &h.norm1_b),
            ("tokenfuser.norm2.weight", vec![C], &h.norm2_w),
            ("tokenfuser.norm2.bias", vec![C], &h.norm2_b),
            ("tokenfuser.dense.weight", vec![TF_HIDDEN, N_TOKENS], &h.dense_w),
            // A column [64, 1]: the dense bias is added per bottleneck row of Vᵀ [64, 256].
            ("tokenfuser.dense.bias", vec![TF_HIDDEN, 1], &h.dense_b),
            ("tokenfuser.mlp.fc1.weight", vec![TF_HIDDEN, C], &h.fc1_w),
            ("tokenfuser.mlp.fc1.bias", vec![TF_HIDDEN], &h.fc1_b),
            ("tokenfuser.mlp.fc2.weight", vec![TF_HIDDEN, TF_HIDDEN], &h.fc2_w),
            ("tokenfuser.mlp.fc2.bias", vec![TF_HIDDEN], &h.fc2_b),
        ];
        let t = list
            .into_iter()
            .map(|(n, s, d)| Ok((n.to_string(), GpuTensor::from_f32(ctx, n, &s, d, DType::F32)?)))
            .collect::<Result<Vec<_>>>()?;
        let world_model = h
            .world_model
            .iter()
            .enumerate()
            .map(|(l, lh)| LayerGpu::upload(ctx, &format!("latent_world_model.layers.{l}"), lh))
            .collect::<Result<_>>()?;
        Ok(Self { t, world_model })
    }

    fn bind(&self, g: &mut Graph, name: &str) -> Result<TensorId> {
        let (n, t) =
            self.t.iter().find(|(n, _)| n == name).ok_or_else(|| Error::Graph(format!("ffp: no weight '{name}'")))?;
        Ok(g.external(n, t))
    }
}

/// What [`FfpWeights::build`] adds to the graph.
#[derive(Clone, Copy, Debug)]
pub struct FfpOutputs {
    /// The predicted future BEV B̂ [10000, 256] (named `future_bev`).
    pub future_bev: TensorId,
}

impl FfpWeights {
    /// Add the FFP: `B̂ = TokenFuser(WM(MLN(S, Δ_cmd)), B_t)`. `bev` is B_t [10000, 256], `s` the
    /// latent decoder output [16, 256], `ego_fut_preds` the head's [18, 2]. Adds the per-frame input
    /// [`COMMAND_ONEHOT_INPUT`]. Returns `future_bev` [10000, 256] (an intermediate; mark it).
    pub fn build(&self, g: &mut Graph, bev: TensorId, s: TensorId, ego_fut_preds: TensorId) -> Result<FfpOutputs> {
        let w = self;
        if g.shape(bev) != [N_BEV, C] || g.shape(s) != [N_TOKENS, C] || g.shape(ego_fut_preds) != [N_WAY, 2] {
            return Err(Error::Graph(format!(
                "ffp: shapes B_t {:?}, S {:?}, ego_fut_preds {:?}",
                g.shape(bev),
                g.shape(s),
                g.shape(ego_fut_preds)
            )));
        }
        let kn = MatmulOptions { b_layout: BLayout::KN, ..Default::default() };
        // §4.1 MLN.
        g.set_stage("ffp.mln");
        let onehot = g.input(COMMAND_ONEHOT_INPUT, &[1, MODES], DType::F32);
        let modes = g.tensor("ffp.deltas_by_mode", &[MODES, 2 * FUT_TS], DType::F32);
        g.copy("ffp.deltas_view", ego_fut_preds, modes)?;
        let wp = matmul(g, "ffp.wp", onehot, modes, None, None, kn)?;
        let xhat = layer_norm(g, "ffp.mln.norm", s, None, None, LN_EPS)?;
        let (rw, rb) = (w.bind(g, "action_mln.reduce.0.weight")?, w.bind(g, "action_mln.reduce.0.bias")?);
        let c = linear(g, "ffp.mln.reduce", wp, rw, Some(rb), Activation::Relu)?;
        let (gw, gb) = (w.bind(g, "action_mln.gamma.weight")?, w.bind(g, "action_mln.gamma.bias")?);
        let (bw, bb) = (w.bind(g, "action_mln.beta.weight")?, w.bind(g, "action_mln.beta.bias")?);
        let gamma = linear(g, "ffp.mln.gamma", c, gw, Some(gb), Activation::None)?;
        let beta = linear(g, "ffp.mln.beta", c, bw, Some(bb), Activation::None)?;
        let scaled = mul(g, "ffp.mln.scaled", xhat, gamma)?;
        let act_query = add(g, "act_query", scaled, beta)?;

        // §4.2 latent world model (no positional encoding).
        g.set_stage("ffp.world_model");
        let mut y = act_query;
        for (l, lw) in w.world_model.iter().enumerate() {
            y = transformer_layer(g, &format!("ffp.wm.{l}"), lw, y, None, None, None)?;
        }

        // §4.3 TokenFuser.
        g.set_stage("ffp.tokenfuser");
        let (n1w, n1b) = (w.bind(g, "tokenfuser.norm1.weight")?, w.bind(g, "tokenfuser.norm1.bias")?);
        let un = group_norm1(g, "ffp.tf.norm1", y, Some(n1w), Some(n1b), GN_EPS)?;
        let (dw, db) = (w.bind(g, "tokenfuser.dense.weight")?, w.bind(g, "tokenfuser.dense.bias")?);
        // Vᵀ[r, c] = Σ_s dense.w[r, s]·Un[s, c] + dense.b[r]  ([64, 256], channels last).
        let vt0 = matmul(g, "ffp.tf.dense", dw, un, None, None, kn)?;
        let vt = add(g, "ffp.tf.dense_bias", vt0, db)?;
        let (n2w, n2b) = (w.bind(g, "tokenfuser.norm2.weight")?, w.bind(g, "tokenfuser.norm2.bias")?);
        let vnt = group_norm1(g, "ffp.tf.norm2", vt, Some(n2w), Some(n2b), GN_EPS)?;
        let (nw, nb) = (w.bind(g, "tokenfuser.norm.weight")?, w.bind(g, "tokenfuser.norm.bias")?);
        let bn = group_norm1(g, "ffp.tf.norm", bev, Some(nw), Some(nb), GN_EPS)?;
        let (f1w, f1b) = (w.bind(g, "tokenfuser.mlp.fc1.weight")?, w.bind(g, "tokenfuser.mlp.fc1.bias")?);
        let (f2w, f2b) = (w.bind(g, "tokenfuser.mlp.fc2.weight")?, w.bind(g, "tokenfuser.mlp.fc2.bias")?);
        let h = linear(g, "ffp.tf.fc1", bn, f1w, Some(f1b), Activation::Gelu)?;
        let mix = linear(g, "ffp.tf.fc2", h, f2w, Some(f2b), Activation::Sigmoid)?;
        // B̂[p, c] = Σ_r Mix[p, r]·Vn[c, r].
        Ok(FfpOutputs { future_bev: matmul(g, "future_bev", mix, vnt, None, None, kn)? })
    }
}

/// CPU reference of the FFP (same inputs; `k_cmd` selects the mode).
pub fn future_predictor_reference(
    h: &FfpHost,
    bev: &[f32],
    s: &[f32],
    ego_fut_preds: &[f32],
    k_cmd: usize,
) -> Vec<f32> {
    let wp = &ego_fut_preds[k_cmd * 2 * FUT_TS..(k_cmd + 1) * 2 * FUT_TS];
    let xhat = layer_norm_reference(s, C, None, None, LN_EPS);
    let c = lin_ref(wp, &h.reduce_w, Some(&h.reduce_b), C, Activation::Relu);
    let gamma = lin_ref(&c, &h.gamma_w, Some(&h.gamma_b), C, Activation::None);
    let beta = lin_ref(&c, &h.beta_w, Some(&h.beta_b), C, Activation::None);
    let mut y: Vec<f32> = xhat
        .iter()
        .enumerate()
        .map(|(i, &v)| (((v as f64 * gamma[i % C] as f64) as f32) as f64 + beta[i % C] as f64) as f32)
        .collect();
    for lw in &h.world_model {
        y = transformer_layer_reference(lw, &y, None, None);
    }
    let un = group_norm1_reference(&y, C, Some(&h.norm1_w), Some(&h.norm1_b), GN_EPS);
    let mut vt =
        matmul_reference(&h.dense_w, &un, None, None, 1, TF_HIDDEN, C, N_TOKENS, BLayout::KN, Activation::None);
    for (i, v) in vt.iter_mut().enumerate() {
        *v = (*v as f64 + h.dense_b[i / C] as f64) as f32;
    }
    let vnt = group_norm1_reference(&vt, C, Some(&h.norm2_w), Some(&h.norm2_b), GN_EPS);
    let bn = group_norm1_reference(bev, C, Some(&h.norm_w), Some(&h.norm_b), GN_EPS);
    let hid = lin_ref(&bn, &h.fc1_w, Some(&h.fc1_b), TF_HIDDEN, Activation::Gelu);
    let mix = lin_ref(&hid, &h.fc2_w, Some(&h.fc2_b), TF_HIDDEN, Activation::Sigmoid);
    matmul_reference(&mix, &vnt, None, None, 1, N_BEV, C, TF_HIDDEN, BLayout::KN, Activation::None)
}
