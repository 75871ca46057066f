"""Depth models: ``pure`` (paper's Model 1), ``transfer`` (Model 2), ``eigen2014`` (Model 0: Eigen et al.'s), and the
contract every model keeps.

A model is any ``nn.Module`` that ``conf/model/<name>.yaml`` builds (``net._target_``) and that is a
``DepthModel``; one that also is a ``StemModel`` gets its frozen stems' features cached by the engine.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from depthbench.errors import DepthbenchError
from depthbench.models.eigen2014 import EigenCoarseFine
from depthbench.models.pure import PureCNN
from depthbench.models.transfer import TransferCNN

__all__ = ["DepthModel", "StemModel", "PureCNN", "TransferCNN", "EigenCoarseFine", "check_model", "has_frozen_stems",
           "count_parameters"]


@runtime_checkable
class DepthModel(Protocol):
    """RGB ``(B, 3, 228, 304)`` in [0, 1] → positive depth ``(B, 1, 55, 74)`` in the units the run trains on."""

    backbone_weights: str  # what is pretrained: "none", or "imagenet" / "random" stems (the run's tag says which)

    def __call__(self, rgb: torch.Tensor) -> torch.Tensor: ...
    def parameters(self, recurse: bool = True): ...


@runtime_checkable
class StemModel(DepthModel, Protocol):
    """A model whose input passes through stems that can be frozen: ``forward == forward_from_stems ∘
    forward_stems``."""

    freeze_backbone: bool  # True: the stems are not trained, so the engine may compute their output once per image

    def forward_stems(self, rgb: torch.Tensor) -> torch.Tensor: ...
    def forward_from_stems(self, stems: torch.Tensor) -> torch.Tensor: ...


def check_model(model, target: str) -> DepthModel:
    """``model`` if it keeps the ``DepthModel`` contract, else a message saying what the class lacks."""
    if not isinstance(model, torch.nn.Module) or not isinstance(model, DepthModel):
        raise DepthbenchError(
            f"model.net._target_={target} built a {type(model).__name__}, which is not a depth model: it must be a "
            f"torch.nn.Module with a `backbone_weights` attribute (\"none\" when nothing is pretrained). "
            f"CONTRIBUTING.md lists what a model needs."
        )
    return model


def has_frozen_stems(model) -> bool:
    return isinstance(model, StemModel) and bool(model.freeze_backbone)


def count_parameters(model) -> int:
    """Trainable and frozen ``nn.Parameter`` values (BatchNorm's running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters())
