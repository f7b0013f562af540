"""BEVFormer encoder of SSR: camera tokens, BEV queries, CAN-bus MLP, ego-motion shift, reference
points, temporal self-attention, spatial cross-attention, FFN, post-norm layers. bev-encoder.md §4-§9.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from .deform import deform_sample
from .layers import FFN

PC_RANGE = (-15.0, -30.0, -2.0, 15.0, 30.0, 2.0)
LN_EPS = 1e-5
POINT_EPS = 1e-5


# --------------------------------------------------------------------------------------------
# Geometry (float64 numpy for the shift, float32 for the reference points; §6, §7)
# --------------------------------------------------------------------------------------------
def compute_shift(can_bus: np.ndarray, bev_h: int, bev_w: int, pc_range=PC_RANGE) -> np.ndarray:
    """§6: shift = float32 [shift_x, shift_y] from the *modified* can_bus (float64)."""
    cb = np.asarray(can_bus, dtype=np.float64)
    real_w = pc_range[3] - pc_range[0]
    real_h = pc_range[4] - pc_range[1]
    grid_length_y = real_h / bev_h
    grid_length_x = real_w / bev_w
    dx, dy = cb[0], cb[1]
    ego_angle = cb[16] / np.pi * 180.0
    translation_length = np.sqrt(dx * dx + dy * dy)
    translation_angle = np.arctan2(dy, dx) / np.pi * 180.0
    bev_angle = ego_angle - translation_angle
    shift_y = translation_length * np.cos(bev_angle / 180.0 * np.pi) / grid_length_y / bev_h
    shift_x = translation_length * np.sin(bev_angle / 180.0 * np.pi) / grid_length_x / bev_w
    return np.array([shift_x * 1, shift_y * 1], dtype=np.float32)


def ref_2d_points(bev_h: int, bev_w: int) -> np.ndarray:
    """§7.1: [N, 2] float32 (x, y) = ((j + 0.5)/W, (i + 0.5)/H), q = i*W + j."""
    ys = (np.arange(bev_h, dtype=np.float32) + np.float32(0.5)) / np.float32(bev_h)
    xs = (np.arange(bev_w, dtype=np.float32) + np.float32(0.5)) / np.float32(bev_w)
    ref = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).reshape(-1, 2)
    return ref.astype(np.float32)


def point_sampling(lidar2img: np.ndarray, img_h: int, img_w: int, bev_h: int, bev_w: int,
                   num_points_in_pillar: int = 4, pc_range=PC_RANGE):
    """§7.2-7.3, all in float32. Returns reference_points_cam [cams, N, D, 2] (u/img_w, v/img_h,
    unclamped) and bev_mask [cams, N, D] bool."""
    f32 = np.float32
    Z = pc_range[5] - pc_range[2]
    # linspace(0.5, Z - 0.5, D) / Z in float32; for D = 4, Z = 4 these are exact half-integers
    zs = (np.linspace(0.5, Z - 0.5, num_points_in_pillar).astype(f32) / f32(Z)).astype(f32)
    xs = (np.arange(bev_w, dtype=f32) + f32(0.5)) / f32(bev_w)
    ys = (np.arange(bev_h, dtype=f32) + f32(0.5)) / f32(bev_h)
    N = bev_h * bev_w
    xn = np.broadcast_to(xs[None, None, :], (num_points_in_pillar, bev_h, bev_w)).reshape(num_points_in_pillar, N)
    yn = np.broadcast_to(ys[None, :, None], (num_points_in_pillar, bev_h, bev_w)).reshape(num_points_in_pillar, N)
    zn = np.broadcast_to(zs[:, None], (num_points_in_pillar, N))
    X = (xn * f32(pc_range[3] - pc_range[0])).astype(f32) + f32(pc_range[0])
    Y = (yn * f32(pc_range[4] - pc_range[1])).astype(f32) + f32(pc_range[1])
    Zc = (zn * f32(pc_range[5] - pc_range[2])).astype(f32) + f32(pc_range[2])
    pts = np.stack([X, Y, Zc, np.ones_like(X)], axis=-1).astype(f32)             # [D, N, 4]
    L = torch.from_numpy(np.asarray(lidar2img, dtype=np.float64).astype(f32))     # [C, 4, 4]
    P = torch.from_numpy(np.ascontiguousarray(pts))                               # [D, N, 4]
    cam = torch.matmul(L[:, None, None, :, :], P[None, :, :, :, None]).squeeze(-1)  # [C, D, N, 4]
    eps = torch.tensor(POINT_EPS, dtype=torch.float32)
    e = cam[..., 2]
    valid = e > eps
    den = torch.maximum(e, eps)
    u = cam[..., 0] / den / torch.tensor(float(img_w), dtype=torch.float32)
    v = cam[..., 1] / den / torch.tensor(float(img_h), dtype=torch.float32)
    mask = valid & (v > 0.0) & (v < 1.0) & (u < 1.0) & (u > 0.0)
    ref_cam = torch.stack([u, v], dim=-1).permute(0, 2, 1, 3).contiguous()       # [C, N, D, 2]
    mask = mask.permute(0, 2, 1).contiguous()                                     # [C, N, D]
    return ref_cam, mask


# --------------------------------------------------------------------------------------------
# Attention modules
# --------------------------------------------------------------------------------------------
class TemporalSelfAttention(nn.Module):
    """§8.2. Offsets index 16h + 8t + 2p + xy, weights 8h + 4t + p; softmax per (head, slot);
    mean over the 2 slots; output_proj + residual."""

    def __init__(self, embed_dims=256, num_heads=8, num_points=4, num_bev_queue=2):
        super().__init__()
        self.M, self.P, self.T, self.C = num_heads, num_points, num_bev_queue, embed_dims
        self.sampling_offsets = nn.Linear(embed_dims * num_bev_queue, num_bev_queue * num_heads * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims * num_bev_queue, num_bev_queue * num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)

    def forward(self, query, query_pos, value, ref_2d_slots, bev_h, bev_w):
        """query x_l [N, C]; query_pos [N, C]; value V_in [2, N, C] or None (no history:
        the current query in both slots); ref_2d_slots [2, N, 2] (hybird_ref_2d)."""
        N, C = query.shape
        M, P, T = self.M, self.P, self.T
        if value is None:
            value = torch.stack([query, query], dim=0)
        identity = query
        qp = query + query_pos
        s = torch.cat([value[0], qp], dim=-1)                                      # [N, 512]
        vp = self.value_proj(value).view(T, N, M, C // M)                          # [2, N, M, 32]
        off = self.sampling_offsets(s).view(N, M, T, P, 2)
        aw = self.attention_weights(s).view(N, M, T, P).softmax(dim=-1)
        norm = torch.tensor([bev_w, bev_h], dtype=query.dtype, device=query.device)
        out = 0
        for t in range(T):
            loc = ref_2d_slots[t].to(query.dtype)[:, None, None, :] + off[:, :, t] / norm   # [N, M, P, 2]
            out = out + deform_sample(vp[t], bev_h, bev_w, loc, aw[:, :, t])
        out = out / T
        return self.output_proj(out) + identity


class MSDeformableAttention3D(nn.Module):
    """§8.3 inner module: offsets index 16h + 2p + xy, weights 8h + p, no output_proj."""

    def __init__(self, embed_dims=256, num_heads=8, num_points=8):
        super().__init__()
        self.M, self.P, self.C = num_heads, num_points, embed_dims
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)

    def forward(self, query, value_proj_out, ref_cam, hf, wf):
        """query [n, C] (hit queries of one camera), value_proj_out [hf*wf, M, 32],
        ref_cam [n, D, 2] -> [n, C]."""
        n = query.shape[0]
        M, P = self.M, self.P
        D = ref_cam.shape[1]
        off = self.sampling_offsets(query).view(n, M, P, 2)
        aw = self.attention_weights(query).view(n, M, P).softmax(dim=-1)
        anchor = torch.arange(P, device=query.device) % D                          # d(p) = p mod 4
        ref = ref_cam.to(query.dtype)[:, anchor, :]                                 # [n, P, 2]
        norm = torch.tensor([wf, hf], dtype=query.dtype, device=query.device)
        loc = ref[:, None, :, :] + off / norm                                       # [n, M, P, 2]
        return deform_sample(value_proj_out, hf, wf, loc, aw)


class SpatialCrossAttention(nn.Module):
    """§8.3: per camera over the hit queries, sum, divide by the clamped count, output_proj,
    residual. No positional encoding."""

    def __init__(self, embed_dims=256, num_cams=6):
        super().__init__()
        self.deformable_attention = MSDeformableAttention3D(embed_dims, 8, 8)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.C = embed_dims

    def forward(self, query, feats, ref_cam, bev_mask, hf, wf):
        """query y_l [N, C]; feats F [cams, hf*wf, C]; ref_cam [cams, N, D, 2]; bev_mask [cams, N, D]."""
        N, C = query.shape
        M = self.deformable_attention.M
        hit = bev_mask.any(dim=-1)                                                  # [cams, N]
        count = hit.sum(dim=0).clamp(min=1).to(query.dtype)                         # [N]
        slots = torch.zeros_like(query)
        for c in range(feats.shape[0]):
            idx = torch.nonzero(hit[c], as_tuple=False).squeeze(-1)
            if idx.numel() == 0:
                continue
            v = self.deformable_attention.value_proj(feats[c]).view(hf * wf, M, C // M)
            r = self.deformable_attention(query[idx], v, ref_cam[c, idx.cpu()].to(query.device), hf, wf)
            slots[idx] += r
        slots = slots / count[:, None]
        return self.output_proj(slots) + query


class BEVFormerLayer(nn.Module):
    """('self_attn','norm','cross_attn','norm','ffn','norm'), post-norm."""

    def __init__(self, embed_dims=256):
        super().__init__()
        self.attentions = nn.ModuleList([TemporalSelfAttention(embed_dims), SpatialCrossAttention(embed_dims)])
        self.ffns = nn.ModuleList([FFN(embed_dims, 512)])
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims, eps=LN_EPS) for _ in range(3)])

    def forward(self, x, pos, tsa_value, ref_2d_slots, bev_h, bev_w, feats, ref_cam, bev_mask, hf, wf, rec=None):
        a = self.attentions[0](x, pos, tsa_value, ref_2d_slots, bev_h, bev_w)
        y = self.norms[0](a)
        b = self.attentions[1](y, feats, ref_cam, bev_mask, hf, wf)
        z = self.norms[1](b)
        c = self.ffns[0](z)
        out = self.norms[2](c)
        if rec is not None:
            rec.update(a=a, y=y, b=b, z=z)
        return out


class BEVFormerEncoder(nn.Module):
    def __init__(self, num_layers=3, embed_dims=256):
        super().__init__()
        self.layers = nn.ModuleList([BEVFormerLayer(embed_dims) for _ in range(num_layers)])


class CanBusMLP(nn.Sequential):
    """Linear(18,128) -> ReLU -> Linear(128,256) -> ReLU -> LayerNorm (keys 0, 2, norm)."""

    def __init__(self, embed_dims=256):
        super().__init__()
        self.add_module("0", nn.Linear(18, embed_dims // 2))
        self.add_module("1", nn.ReLU())
        self.add_module("2", nn.Linear(embed_dims // 2, embed_dims))
        self.add_module("3", nn.ReLU())
        self.add_module("norm", nn.LayerNorm(embed_dims, eps=LN_EPS))


class SSRPerceptionTransformer(nn.Module):
    """`pts_bbox_head.transformer`: camera/level embeddings, CAN-bus MLP, encoder.
    reference_points / map_reference_points are present in the checkpoint but unused."""

    def __init__(self, embed_dims=256, num_cams=6, num_feature_levels=4, num_layers=3):
        super().__init__()
        self.level_embeds = nn.Parameter(torch.zeros(num_feature_levels, embed_dims))
        self.cams_embeds = nn.Parameter(torch.zeros(num_cams, embed_dims))
        self.reference_points = nn.Linear(embed_dims, 3)        # unused
        self.map_reference_points = nn.Linear(embed_dims, 2)    # unused
        self.can_bus_mlp = CanBusMLP(embed_dims)
        self.encoder = BEVFormerEncoder(num_layers, embed_dims)

    def get_bev_features(self, img_feats, bev_queries, bev_pos, can_bus, lidar2img, img_hw,
                         prev_bev, bev_h, bev_w, record_layer0=False):
        """img_feats P [cams, C, hf, wf]; bev_queries [N, C]; bev_pos [N, C]; can_bus float64
        [18] (already modified by the state machine); lidar2img float64 [cams, 4, 4];
        img_hw = padded (H, W); prev_bev [N, C] or None. Returns (bev, intermediates)."""
        dt, dev = bev_queries.dtype, bev_queries.device
        cams, C, hf, wf = img_feats.shape
        inter = {}
        # §4 camera tokens
        feats = img_feats.flatten(2).permute(0, 2, 1) + self.cams_embeds[:, None, :] + self.level_embeds[0][None, None, :]
        # §5 CAN-bus MLP on the float32 copy of the modified can_bus
        cb32 = torch.from_numpy(np.asarray(can_bus, dtype=np.float64).astype(np.float32)).to(dev, dt)
        m = self.can_bus_mlp(cb32)
        q0 = bev_queries + m[None, :]
        # §6 shift (float64 numpy -> float32), §7.1 in-place-shifted ref_2d for both slots
        shift = compute_shift(can_bus, bev_h, bev_w)
        ref2d = ref_2d_points(bev_h, bev_w) + shift[None, :]                         # float32
        ref2d_t = torch.from_numpy(ref2d).to(dev)
        ref_2d_slots = torch.stack([ref2d_t, ref2d_t], dim=0)                         # both slots shifted
        # §7.3 reference points (float32)
        ref_cam, bev_mask = point_sampling(lidar2img, img_hw[0], img_hw[1], bev_h, bev_w)
        ref_cam, bev_mask = ref_cam.to(dev), bev_mask.to(dev)
        inter.update(can_bus_mlp=m, shift=torch.from_numpy(shift), q0=q0, camera_tokens=feats,
                     reference_points_cam=ref_cam, bev_mask=bev_mask)
        # §8.1 TSA value source
        fixed_value = None if prev_bev is None else torch.stack([prev_bev.to(dt), q0], dim=0)
        x = q0
        layer_outs = []
        for l, layer in enumerate(self.encoder.layers):
            rec = {} if (record_layer0 and l == 0) else None
            x = layer(x, bev_pos, fixed_value, ref_2d_slots, bev_h, bev_w, feats, ref_cam, bev_mask, hf, wf, rec)
            if rec is not None:
                inter.update({f"layer0_{k}": v for k, v in rec.items()})
            layer_outs.append(x)
        for l, xo in enumerate(layer_outs[:-1]):
            inter[f"bev_layer{l}"] = xo
        return x, inter
