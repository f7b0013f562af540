"""Top-level SSR reference: module tree with the original state_dict paths, one-frame forward,
and the temporal state machine (bev-encoder.md §1.3, ssr-head.md §3)."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from .backbone import ResNet50, FPN
from .encoder import SSRPerceptionTransformer
from .head import (LearnedPositionalEncoding, SELayer, TokenLearnerV11, CustomTransformerDecoder, MLN,
                   TokenFuser, _branch, _branch_ln)

NUM_MODES, FUT_TS = 3, 6


class SSRHead(nn.Module):
    """`pts_bbox_head`. Contains the encoder-side parts (bev_embedding, positional_encoding,
    transformer), the planning path, the MLNs and the checkpoint's unused leftovers (§7.4)."""

    def __init__(self, bev_h=100, bev_w=100, embed_dims=256):
        super().__init__()
        self.bev_h, self.bev_w = bev_h, bev_w
        C = embed_dims
        self.bev_embedding = nn.Embedding(bev_h * bev_w, C)
        self.positional_encoding = LearnedPositionalEncoding(C // 2, bev_h, bev_w)
        self.transformer = SSRPerceptionTransformer(C)
        # planning path (§2)
        self.navi_embedding = nn.Embedding(3, C)
        self.navi_se = SELayer(C)
        self.tokenlearner = TokenLearnerV11(16, 2 * C, 64)
        self.latent_decoder = CustomTransformerDecoder(3)
        self.way_point = nn.Embedding(NUM_MODES * FUT_TS, 2 * C)
        self.way_decoder = CustomTransformerDecoder(1, cross=True)
        self.ego_fut_decoder = nn.Sequential(nn.Linear(C, C), nn.ReLU(), nn.Linear(C, C), nn.ReLU(), nn.Linear(C, 2))
        self.action_mln = MLN(12, C)
        # present in the checkpoint, never used (§7.4)
        self.pos_mln = MLN(12, C)
        self.ego_query = nn.Embedding(1, C)
        self.query_embedding = nn.Embedding(300, 2 * C)
        self.map_instance_embedding = nn.Embedding(100, 2 * C)
        self.map_pts_embedding = nn.Embedding(20, 2 * C)
        self.cls_branches = nn.ModuleList([_branch_ln(C, 10)])
        self.reg_branches = nn.ModuleList([_branch(C, 10)])
        self.traj_branches = nn.ModuleList([_branch(2 * C, 12)])
        self.traj_cls_branches = nn.ModuleList([_branch_ln(2 * C, 1)])
        self.map_cls_branches = nn.ModuleList([_branch_ln(C, 3)])
        self.map_reg_branches = nn.ModuleList([_branch(C, 2)])
        self.code_weights = nn.Parameter(torch.tensor([1.0] * 8 + [0.2, 0.2]), requires_grad=False)
        self.map_code_weights = nn.Parameter(torch.ones(4), requires_grad=False)

    def plan(self, bev, bev_pos, k_cmd: int):
        """§2.4-§2.12 on B_t [N, C]. Returns a dict of head tensors."""
        C = bev.shape[1]
        e = self.navi_embedding.weight[k_cmd]
        g = self.navi_se.gate(e)                                    # [C]
        b_navi = bev * g[None, :]
        X = torch.cat([b_navi, bev_pos], dim=-1)                    # [N, 2C] (content | pos)
        T, A = self.tokenlearner(X)
        q0, qpos = T[:, :C], T[:, C:]
        S = self.latent_decoder(q0, pos=qpos)
        wpos, w0 = self.way_point.weight[:, :C], self.way_point.weight[:, C:]   # (pos | content)
        w = self.way_decoder(w0, pos=wpos, memory=S, memory_pos=qpos)
        D = self.ego_fut_decoder(w)                                 # [18, 2]
        preds = D.view(NUM_MODES, FUT_TS, 2)
        trajs = torch.cumsum(preds, dim=1)
        act_query = self.action_mln(S, preds[k_cmd].reshape(-1))
        return dict(navi_gate=g, scene_tokens=q0, scene_pos=qpos, token_attention=A,
                    scene_tokens_decoded=S, ego_fut_preds=preds, trajectories=trajs,
                    trajectory=trajs[k_cmd], act_query=act_query)


class SSR(nn.Module):
    """The detector: img_backbone, img_neck, pts_bbox_head, plus the top-level latent_world_model
    and tokenfuser of the Future Feature Predictor."""

    def __init__(self, bev_h=100, bev_w=100):
        super().__init__()
        self.bev_h, self.bev_w = bev_h, bev_w
        self.img_backbone = ResNet50()
        self.img_neck = FPN(2048, 256)
        self.pts_bbox_head = SSRHead(bev_h, bev_w)
        self.latent_world_model = CustomTransformerDecoder(2)
        self.tokenfuser = TokenFuser(16, 256, 64)

    @property
    def dtype(self):
        return self.img_backbone.conv1.weight.dtype

    @property
    def device(self):
        return self.img_backbone.conv1.weight.device

    @torch.no_grad()
    def forward_frame(self, img, lidar2img, can_bus, command, prev_bev=None, future_bev=True,
                      record=False):
        """One frame, stateless. img [6, 3, H, W] (any float array); lidar2img float64 [6, 4, 4];
        can_bus float64 [18] ALREADY modified (deltas, §1.3); command one-hot [3];
        prev_bev [N, C] or None. Returns a dict of outputs and intermediates."""
        dt, dev = self.dtype, self.device
        head = self.pts_bbox_head
        if isinstance(img, torch.Tensor):                           # already on the device (benchmarks)
            img_t = img.to(dev, dt)
        else:
            img_t = torch.as_tensor(np.asarray(img, dtype=np.float32)).to(dev, dt)
        cmd = np.asarray(command, dtype=np.float32).reshape(-1)
        nz = np.nonzero(cmd)[0]
        if nz.size == 0:
            raise ValueError("command is all zeros")
        k_cmd = int(nz[0])
        c5 = self.img_backbone(img_t)
        p = self.img_neck(c5)                                       # [6, 256, hf, wf]
        bev_pos = head.positional_encoding(self.bev_h, self.bev_w)
        bev, inter = head.transformer.get_bev_features(
            p, head.bev_embedding.weight, bev_pos, can_bus, lidar2img, (img_t.shape[2], img_t.shape[3]),
            prev_bev, self.bev_h, self.bev_w, record_layer0=record)
        out = dict(img_feats=p, bev=bev, bev_pos=bev_pos, k_cmd=k_cmd)
        out.update(inter)
        out.update(head.plan(bev, bev_pos, k_cmd))
        if future_bev:
            s_hat = self.latent_world_model(out["act_query"])     # no positional encoding
            out["future_latent"] = s_hat
            out["future_bev"] = self.tokenfuser(s_hat, bev)
        if record:
            out["c5"] = c5
        return out


class SSRRunner:
    """Temporal state machine (bev-encoder.md §1.3 / ssr-head.md §3)."""

    def __init__(self, model: SSR):
        self.model = model
        self.reset()

    def reset(self):
        self.prev_bev = None
        self.scene_token = None
        self.prev_pos = np.zeros(3, dtype=np.float64)
        self.prev_angle = 0.0

    def step(self, img, lidar2img, can_bus_abs, command, scene_token, **kw):
        if scene_token != self.scene_token:
            self.prev_bev = None
        self.scene_token = scene_token
        cb = np.array(can_bus_abs, dtype=np.float64, copy=True)
        tmp_pos = cb[0:3].copy()
        tmp_angle = float(cb[17])
        if self.prev_bev is not None:
            cb[0:3] -= self.prev_pos
            cb[17] -= self.prev_angle                               # not wrapped
        else:
            cb[0:3] = 0.0
            cb[17] = 0.0
        out = self.model.forward_frame(img, lidar2img, cb, command, prev_bev=self.prev_bev, **kw)
        out["can_bus_modified"] = cb
        out["had_history"] = self.prev_bev is not None
        self.prev_pos = tmp_pos
        self.prev_angle = tmp_angle
        self.prev_bev = out["bev"]
        return out


def setup_device(prefer_cuda=True):
    """float64 on CPU; float32 on CUDA with TF32 disabled (bev-encoder.md §14)."""
    if prefer_cuda and torch.cuda.is_available():
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        return torch.device("cuda"), torch.float32
    return torch.device("cpu"), torch.float64


def load_safetensors_weights(model: SSR, path: str, strict=True):
    from safetensors.torch import load_file
    sd = load_file(path)
    model.load_state_dict(sd, strict=strict)
    return model
