"""SSR planning head, Future Feature Predictor modules. ssr-head.md §2, §4, §7."""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from .layers import FFN

LN_EPS = 1e-5
GN_EPS = 1e-6


def gelu_exact(x):
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def group_norm1(x_cl: torch.Tensor, gn: nn.GroupNorm) -> torch.Tensor:
    """GroupNorm(1, C) on a tensor laid out [C, L]: one mean / biased variance over all C*L
    values, per-channel affine. Returns [C, L]."""
    mu = x_cl.mean()
    var = ((x_cl - mu) ** 2).mean()
    return (x_cl - mu) / torch.sqrt(var + gn.eps) * gn.weight[:, None] + gn.bias[:, None]


class LearnedPositionalEncoding(nn.Module):
    """pos[i*W + j] = concat(col_embed[j], row_embed[i]) (column/x first)."""

    def __init__(self, num_feats=128, row_num_embed=100, col_num_embed=100):
        super().__init__()
        self.row_embed = nn.Embedding(row_num_embed, num_feats)
        self.col_embed = nn.Embedding(col_num_embed, num_feats)

    def forward(self, bev_h, bev_w):
        col = self.col_embed.weight[:bev_w]                       # [W, 128]
        row = self.row_embed.weight[:bev_h]                       # [H, 128]
        pos = torch.cat([col[None, :, :].expand(bev_h, bev_w, -1), row[:, None, :].expand(bev_h, bev_w, -1)], -1)
        return pos.reshape(bev_h * bev_w, -1)


class SELayer(nn.Module):
    def __init__(self, c=256):
        super().__init__()
        self.mlp_reduce = nn.Linear(c, c)
        self.mlp_expand = nn.Linear(c, c)

    def gate(self, e):
        return torch.sigmoid(self.mlp_expand(F.relu(self.mlp_reduce(e))))


class MlpBlock(nn.Module):
    def __init__(self, cin, hidden, cout):
        super().__init__()
        self.fc1 = nn.Linear(cin, hidden)
        self.fc2 = nn.Linear(hidden, cout)

    def forward(self, x):
        return self.fc2(gelu_exact(self.fc1(x)))


class TokenLearnerV11(nn.Module):
    """§2.5: GroupNorm(1,512) -> MLP 512->64->16 (exact GELU) -> .view(16, N) (reshape, NOT
    transpose) -> softmax over cells -> weighted sum of the un-normalised input."""

    def __init__(self, num_tokens=16, in_channels=512, bottleneck_dim=64):
        super().__init__()
        self.num_tokens = num_tokens
        self.layer_norm = nn.GroupNorm(1, in_channels, eps=GN_EPS)
        self.mlp = MlpBlock(in_channels, bottleneck_dim, num_tokens)

    def forward(self, X):
        N, Cin = X.shape
        Xn = group_norm1(X.t(), self.layer_norm).t()               # [N, 512]
        Mo = self.mlp(Xn).contiguous()                              # [N, 16], p-major
        L = Mo.reshape(self.num_tokens, N)                          # the view: L[s,p] = M_flat[s*N + p]
        A = torch.softmax(L, dim=-1)                                # [16, N]
        T = A @ X                                                   # [16, 512]
        return T, A


class MultiheadAttention(nn.Module):
    """mmcv MultiheadAttention wrapper; `.attn` holds the torch nn.MultiheadAttention parameters
    (in_proj_weight [768,256], in_proj_bias, out_proj). Computation written out per §2.7."""

    def __init__(self, embed_dims=256, num_heads=8):
        super().__init__()
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=0.0)
        self.h = num_heads

    def forward(self, query, key, value, query_pos=None, key_pos=None):
        identity = query
        q_in = query if query_pos is None else query + query_pos
        k_in = key if key_pos is None else key + key_pos
        v_in = value
        E = query.shape[-1]
        d = E // self.h
        W, b = self.attn.in_proj_weight, self.attn.in_proj_bias
        q = q_in @ W[:E].t() + b[:E]
        k = k_in @ W[E:2 * E].t() + b[E:2 * E]
        v = v_in @ W[2 * E:].t() + b[2 * E:]
        q = q * (1.0 / math.sqrt(d))
        Lq, Lk = q.shape[0], k.shape[0]
        qh = q.view(Lq, self.h, d).transpose(0, 1)                  # [h, Lq, d]
        kh = k.view(Lk, self.h, d).transpose(0, 1)
        vh = v.view(Lk, self.h, d).transpose(0, 1)
        A = torch.softmax(qh @ kh.transpose(1, 2), dim=-1)
        o = (A @ vh).transpose(0, 1).reshape(Lq, E)
        out = o @ self.attn.out_proj.weight.t() + self.attn.out_proj.bias
        return identity + out


class DecoderLayer(nn.Module):
    """mmcv BaseTransformerLayer, ('self_attn'|'cross_attn', 'norm', 'ffn', 'norm'), post-norm."""

    def __init__(self, embed_dims=256, cross=False):
        super().__init__()
        self.cross = cross
        self.attentions = nn.ModuleList([MultiheadAttention(embed_dims, 8)])
        self.ffns = nn.ModuleList([FFN(embed_dims, 512)])
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims, eps=LN_EPS) for _ in range(2)])

    def forward(self, x, pos=None, memory=None, memory_pos=None):
        if self.cross:
            a = self.attentions[0](x, memory, memory, query_pos=pos, key_pos=memory_pos)
        else:
            a = self.attentions[0](x, x, x, query_pos=pos, key_pos=pos)
        x1 = self.norms[0](a)
        return self.norms[1](self.ffns[0](x1))


class CustomTransformerDecoder(nn.Module):
    def __init__(self, num_layers, cross=False):
        super().__init__()
        self.layers = nn.ModuleList([DecoderLayer(256, cross) for _ in range(num_layers)])

    def forward(self, x, pos=None, memory=None, memory_pos=None):
        for layer in self.layers:
            x = layer(x, pos, memory, memory_pos)
        return x


class MLN(nn.Module):
    """§4.1: LayerNorm without affine, then gamma/beta from ReLU(reduce(c))."""

    def __init__(self, c_dim=12, f_dim=256):
        super().__init__()
        self.reduce = nn.Sequential(nn.Linear(c_dim, f_dim), nn.ReLU())
        self.gamma = nn.Linear(f_dim, f_dim)
        self.beta = nn.Linear(f_dim, f_dim)

    def forward(self, x, c):
        xh = F.layer_norm(x, (x.shape[-1],), eps=LN_EPS)
        h = self.reduce(c)
        return self.gamma(h) * xh + self.beta(h)


class TokenFuser(nn.Module):
    """§4.3."""

    def __init__(self, num_tokens=16, in_channels=256, bottleneck_dim=64):
        super().__init__()
        self.norm = nn.GroupNorm(1, in_channels, eps=GN_EPS)
        self.norm1 = nn.GroupNorm(1, in_channels, eps=GN_EPS)
        self.norm2 = nn.GroupNorm(1, in_channels, eps=GN_EPS)
        self.dense = nn.Linear(num_tokens, bottleneck_dim)
        self.mlp = MlpBlock(in_channels, bottleneck_dim, bottleneck_dim)

    def forward(self, U, B):
        Un = group_norm1(U.t(), self.norm1).t()                     # [16, 256]
        V = Un.t() @ self.dense.weight.t() + self.dense.bias        # [256, 64]
        Vn = group_norm1(V, self.norm2)                             # [256, 64]
        Bn = group_norm1(B.t(), self.norm).t()                      # [N, 256]
        Mix = torch.sigmoid(self.mlp(Bn))                           # [N, 64]
        return Mix @ Vn.t()                                         # [N, 256]


def _branch_ln(cin, cout):
    return nn.Sequential(nn.Linear(cin, cin), nn.LayerNorm(cin), nn.ReLU(),
                         nn.Linear(cin, cin), nn.LayerNorm(cin), nn.ReLU(), nn.Linear(cin, cout))


def _branch(cin, cout):
    return nn.Sequential(nn.Linear(cin, cin), nn.ReLU(), nn.Linear(cin, cin), nn.ReLU(), nn.Linear(cin, cout))
