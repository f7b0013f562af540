"""Deformable bilinear sampling kernel shared by TSA and SCA. bev-encoder.md §9.

Implemented as an explicit gather (not grid_sample) so that every rule of §9 is visible:
pixel-centre convention (align_corners=False), the early-out bounds test done in float before any
integer conversion, and zero padding per out-of-range corner.
"""
from __future__ import annotations

import torch


def deform_sample(value: torch.Tensor, H: int, W: int, loc: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
    """value: [H*W, M, D] (index y*W + x, head h = channels of head h);
    loc: [Q, M, P, 2] normalised (x, y); attn: [Q, M, P].
    Returns [Q, M*D]: out[q, h*D + e] = sum_p attn[q,h,p] * bilinear(value[:, h, e], loc[q,h,p])."""
    HW, M, D = value.shape
    assert HW == H * W
    Q, M2, P, _ = loc.shape
    assert M2 == M
    dt = value.dtype
    px = loc[..., 0].to(dt) * W - 0.5
    py = loc[..., 1].to(dt) * H - 0.5
    inside = (py > -1) & (px > -1) & (py < H) & (px < W)
    # neutralise far-away locations before flooring (|loc| can be ~1e7); they contribute 0 anyway
    px = torch.where(inside, px, torch.zeros_like(px))
    py = torch.where(inside, py, torch.zeros_like(py))
    x0f = torch.floor(px)
    y0f = torch.floor(py)
    fx = px - x0f
    fy = py - y0f
    x0 = x0f.long()
    y0 = y0f.long()
    # head-major flat value table: row m*HW + y*W + x
    table = value.permute(1, 0, 2).reshape(M * HW, D)
    head = torch.arange(M, device=value.device).view(1, M, 1)
    a = attn.to(dt)
    out = torch.zeros(Q, M, D, dtype=dt, device=value.device)
    for dy, dx, w in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
        xi = x0 + dx
        yi = y0 + dy
        ok = inside & (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
        idx = head * HW + yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)      # [Q, M, P]
        coef = torch.where(ok, w * a, torch.zeros_like(w))                  # [Q, M, P]
        g = table[idx.reshape(-1)].view(Q, M, P, D)
        out += (coef.unsqueeze(-1) * g).sum(dim=2)
    return out.reshape(Q, M * D)


def deform_sample_grid_sample(value: torch.Tensor, H: int, W: int, loc: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
    """Cross-check path: mmcv's multi_scale_deformable_attn_pytorch formulation (grid_sample,
    bilinear, zeros, align_corners=False on grid = 2*loc - 1). Same maths as deform_sample."""
    import torch.nn.functional as F
    HW, M, D = value.shape
    Q, _, P, _ = loc.shape
    v = value.permute(1, 2, 0).reshape(M, D, H, W)
    grid = (2 * loc.to(value.dtype) - 1).permute(1, 0, 2, 3)                 # [M, Q, P, 2]
    s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [M, D, Q, P]
    out = (s * attn.to(value.dtype).permute(1, 0, 2).unsqueeze(1)).sum(-1)     # [M, D, Q]
    return out.permute(2, 0, 1).reshape(Q, M * D)
