"""The first layers of ImageNet VGG19 and ResNet-50, with torchvision's parameter names.

Keeping torchvision's names (``features.N.*``; ``conv1``, ``bn1``, ``layer1.0.conv1`` …) lets the
published checkpoints ``vgg19-dcbb9e9d.pth`` and ``resnet50-0676ba61.pth`` load with
``load_state_dict`` without depending on torchvision. Both stems are cut where the paper cuts
them ("ten layers of VGG19 and 12 layers of ResNet50", counted as Keras counts layers): for a
228×304 input each ends at 57×76.
"""
from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

__all__ = ["VGG19Stem", "ResNet50Stem"]


def _init_like_torchvision(module: nn.Module) -> None:
    """torchvision's initialisation (He, fan-out), so random stems keep activations at a usable scale.

    PyTorch's default conv init shrinks the variance at every layer: seven of them left VGG's
    features ~30x smaller than ResNet's, and the head all but ignored the VGG branch.
    """
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class VGG19Stem(nn.Module):
    """VGG19 ``features[0:16]``: block1, block2, block3_conv1..3 (Keras' first 10 layers). 256 ch, ÷4."""

    out_channels = 256

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for cout in (64, 64, "M", 128, 128, "M", 256, 256, 256):
            if cout == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True)]
                cin = cout
        self.features = nn.Sequential(*layers)
        _init_like_torchvision(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class _Bottleneck1Start(nn.Module):
    """The first two convolutions of ResNet-50's conv2_block1 (``layer1.0``), ending at bn2 as Keras' layer 12."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(64, 64, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(64, 64, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(64)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))


class ResNet50Stem(nn.Module):
    """ResNet-50 conv1, bn1, relu, max-pool, then ``layer1.0`` up to bn2. 64 ch, ÷4."""

    out_channels = 64

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = nn.Sequential(OrderedDict([("0", _Bottleneck1Start())]))
        _init_like_torchvision(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer1(self.maxpool(self.relu(self.bn1(self.conv1(x)))))
