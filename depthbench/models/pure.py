"""Model 1 of the paper: a pure CNN with no pretrained parts.

The paper's figure is lost; its text fixes 8 conv layers before the output layer, each with
BatchNorm and ReLU, three of which "consider the global relation of the scene", and 711,682
parameters. Our reading (documented in docs/models.md):

1. four *local* layers bring 228×304 down to 55×74 — two stride-2 convs (÷4 → 57×76) and a
   3×3 "valid" conv (57×76 → 55×74), the output size the paper states;
2. three *global* layers: 3×3 convs with dilation 4, 8 and 16, whose receptive field (≈ 60 output
   pixels, ≈ 250 input pixels) spans the whole 55×74 map, so every output sees the scene layout;
3. a 1×1 layer mixes the context before the 1×1 output layer.
Default widths give 711,697 trainable parameters (+0.002 %).
"""
from __future__ import annotations

from typing import Annotated, Sequence

import torch
from torch import nn

from depthbench.config.ranges import Range
from depthbench.models.layers import DepthHead, ImageNetNormalize, conv_bn_relu

__all__ = ["PureCNN"]


class PureCNN(nn.Module):
    backbone_weights = "none"  # nothing pretrained

    def __init__(self, *, stem_channels: Annotated[int, Range(min=1)], width: Annotated[int, Range(min=1)],
                 mix_channels: Annotated[int, Range(min=1)],
                 dilations: Annotated[Sequence[int], Range(min=1)]) -> None:
        super().__init__()
        self.normalize = ImageNetNormalize()
        self.local = nn.Sequential(
            conv_bn_relu(3, stem_channels, 5, stride=2),    # 114×152
            conv_bn_relu(stem_channels, width, stride=2),   # 57×76
            conv_bn_relu(width, width),
            conv_bn_relu(width, width, padding=0),          # 55×74, the output grid
        )
        self.context = nn.Sequential(*(conv_bn_relu(width, width, dilation=d) for d in dilations))
        self.mix = conv_bn_relu(width, mix_channels, 1)
        self.head = DepthHead(mix_channels)

    def forward_features(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.mix(self.context(self.local(self.normalize(rgb))))

    def forward_head(self, features: torch.Tensor) -> torch.Tensor:
        return self.head(features)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, 228, 304) RGB in [0, 1] → (B, 1, 55, 74) positive depth."""
        return self.forward_head(self.forward_features(rgb))
