"""Model 2 of the paper: VGG19 and ResNet-50 stems in parallel, concatenated, six conv layers.

1. both stems see the same ImageNet-normalised image and end at 57×76 (see ``stems.py``);
2. if another input size makes their maps differ, the ResNet map is resized to the VGG map
   ("after making the output dimensions of both pre-trained models same");
3. six conv+BN+ReLU layers on the 320 concatenated channels — the fourth is a 3×3 "valid" conv
   that lands on the 55×74 output grid, so nothing is downsampled and upsampled again;
4. a 1×1 output layer.
With the default widths the model has 3,717,425 trainable parameters (stems 1,786,240 with
torchvision's layout, head 1,931,185): −0.22 % from the paper's 3,725,717, which Keras printed
counting BatchNorm's moving statistics and conv biases that ResNet's convs do not have.
"""
from __future__ import annotations

from typing import Annotated, Sequence

import torch
from torch import nn
import torch.nn.functional as F

from depthbench.models.layers import DepthHead, ImageNetNormalize, conv_bn_relu
from depthbench.models.pretrained import Pretrained, apply_pretrained
from depthbench.models.stems import ResNet50Stem, VGG19Stem
from depthbench.config.ranges import Range

__all__ = ["TransferCNN"]


class TransferCNN(nn.Module):
    def __init__(self, *, head_channels: Annotated[Sequence[int], Range(min=1)],
                 valid_layer: Annotated[int, Range(min=0)], freeze_backbone: bool,
                 pretrained: Pretrained, checkpoint_dir: str | None) -> None:
        super().__init__()
        self.normalize = ImageNetNormalize()
        self.vgg = VGG19Stem()
        self.resnet = ResNet50Stem()
        # "imagenet" or "random": recorded in every run's tags and report rows
        self.backbone_weights = apply_pretrained({"vgg": self.vgg, "resnet": self.resnet}, pretrained, checkpoint_dir)
        layers, cin = [], VGG19Stem.out_channels + ResNet50Stem.out_channels
        for i, cout in enumerate(head_channels):
            layers.append(conv_bn_relu(cin, cout, padding=0 if i == valid_layer else None))
            cin = cout
        self.neck = nn.Sequential(*layers)
        self.head = DepthHead(cin)
        self.freeze_backbone = freeze_backbone
        if freeze_backbone:
            for p in self.backbone_parameters():
                p.requires_grad_(False)

    @staticmethod
    def config_problems(net: dict, key: str) -> list[str]:
        """The rule between its keys (``net``: its keyword arguments, ``key``: where they are, e.g. model.net)."""
        if net["valid_layer"] < len(net["head_channels"]):
            return []
        return [f"{key}.valid_layer={net['valid_layer']} but {key}.head_channels has {len(net['head_channels'])} "
                "layers: the unpadded layer that maps 57x76 onto 55x74 must be one of them (e.g. "
                f"{key}.valid_layer=3)."]

    def backbone_parameters(self):
        yield from self.vgg.parameters()
        yield from self.resnet.parameters()

    def train(self, mode: bool = True) -> "TransferCNN":
        super().train(mode)
        if self.freeze_backbone:  # frozen stems keep ImageNet BatchNorm statistics
            self.vgg.eval()
            self.resnet.eval()
        return self

    def forward_stems(self, rgb: torch.Tensor) -> torch.Tensor:
        """Both stems' maps, concatenated: what a frozen backbone's feature cache stores."""
        x = self.normalize(rgb)
        a, b = self.vgg(x), self.resnet(x)
        if b.shape[-2:] != a.shape[-2:]:
            b = F.interpolate(b, size=a.shape[-2:], mode="bilinear", align_corners=False)
        return torch.cat([a, b], dim=1)

    def forward_from_stems(self, stems: torch.Tensor) -> torch.Tensor:
        return self.forward_head(self.neck(stems))

    def forward_features(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.neck(self.forward_stems(rgb))

    def forward_head(self, features: torch.Tensor) -> torch.Tensor:
        return self.head(features)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, 228, 304) RGB in [0, 1] → (B, 1, 55, 74) positive depth."""
        return self.forward_head(self.forward_features(rgb))
