"""Image backbone (ResNet-50, C5 only) and 1-level FPN neck. bev-encoder.md §2, §3."""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

BN_EPS = 1e-5


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=BN_EPS)


class Bottleneck(nn.Module):
    """pytorch-style bottleneck: the stride sits on the 3x3 conv (conv2)."""
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, downsample: bool):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = _bn(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = _bn(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = _bn(out)
        self.downsample = (nn.Sequential(nn.Conv2d(inplanes, out, 1, stride=stride, bias=False), _bn(out))
                           if downsample else None)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        sc = x if self.downsample is None else self.downsample(x)
        return F.relu(y + sc)


class ResNet50(nn.Module):
    """Module names as mmdet ResNet: conv1, bn1, layer1..layer4 (blocks 3, 4, 6, 3)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = _bn(64)
        inplanes = 64
        for s, (blocks, planes, stride) in enumerate([(3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2)], 1):
            layers = []
            for b in range(blocks):
                layers.append(Bottleneck(inplanes, planes, stride if b == 0 else 1, downsample=(b == 0)))
                inplanes = planes * 4
            self.add_module(f"layer{s}", nn.Sequential(*layers))

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        x = self.layer1(x)
        x = self.layer2(x)
        x = self.layer3(x)
        return self.layer4(x)  # C5


class ConvModule(nn.Module):
    """mmcv ConvModule without norm/act: just `.conv` (with bias)."""

    def __init__(self, cin, cout, k, padding=0):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=padding, bias=True)

    def forward(self, x):
        return self.conv(x)


class FPN(nn.Module):
    """One input level, one output: P = fpn_conv(lateral_conv(C5)). No activation."""

    def __init__(self, in_channels=2048, out_channels=256):
        super().__init__()
        self.lateral_convs = nn.ModuleList([ConvModule(in_channels, out_channels, 1)])
        self.fpn_convs = nn.ModuleList([ConvModule(out_channels, out_channels, 3, padding=1)])

    def forward(self, c5):
        return self.fpn_convs[0](self.lateral_convs[0](c5))
