"""Layers both the BEV encoder and the planning head use (mmcv's building blocks)."""
from __future__ import annotations

from torch import nn


class FFN(nn.Module):
    """mmcv FFN: layers.0.0 Linear -> ReLU, layers.1 Linear; identity added (bev-encoder.md §8.4,
    ssr-head.md §2.7)."""

    def __init__(self, embed_dims=256, feedforward_channels=512):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(embed_dims, feedforward_channels), nn.ReLU()),
            nn.Linear(feedforward_channels, embed_dims))

    def forward(self, x):
        return x + self.layers(x)
