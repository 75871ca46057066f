"""Building blocks shared by the models."""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

__all__ = ["conv_bn_relu", "ImageNetNormalize", "DepthHead"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, *, stride: int = 1, padding: int | None = None,
                 dilation: int = 1) -> nn.Sequential:
    """Conv → BatchNorm → ReLU, the paper's unit. ``padding=None`` keeps the size ("same")."""
    if padding is None:
        padding = dilation * (kernel - 1) // 2
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, dilation=dilation),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ImageNetNormalize(nn.Module):
    """Maps RGB in [0, 1] to ImageNet mean/std units, the input the pretrained stems expect."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class DepthHead(nn.Module):
    """1×1 convolution to one channel, then softplus so depth is always positive (RMSLE takes its log)."""

    def __init__(self, cin: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(cin, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(self.proj(x))
