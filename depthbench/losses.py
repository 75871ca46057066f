"""Training losses, all masked to valid ground-truth pixels.

A pixel is valid when its ground truth is finite and > 0 (0 marks a Kinect hole). Each loss is
computed over the valid pixels of the whole batch; a batch with no valid pixel gives a zero loss
that still carries the graph, so training never sees NaN from missing depth.
"""
from __future__ import annotations

from typing import Annotated

import torch
from torch import nn

from depthbench.config.ranges import Range

__all__ = ["RMSELoss", "RMSLELoss", "SILogLoss", "valid_mask"]


def valid_mask(target: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(target) & (target > 0)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    n = mask.sum()
    return torch.where(mask, x, torch.zeros_like(x)).sum() / n.clamp(min=1)


class RMSELoss(nn.Module):
    """sqrt(mean((p − g)²)). ``eps`` inside the root keeps its gradient finite at zero error."""

    def __init__(self, *, eps: Annotated[float, Range(gt=0)]) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        mask = valid_mask(target)
        target = torch.where(mask, target, torch.zeros_like(target))  # NaN/inf holes would poison the gradient
        return torch.sqrt(_masked_mean((pred - target) ** 2, mask) + self.eps)


class RMSLELoss(nn.Module):
    """The paper's log loss: sqrt(mean((ln p − ln g)²)), i.e. the log of the ratio p/g, not log1p.

    ``eps`` (in the training units) floors the prediction before the log, so a
    prediction that collapses to 0 gives a large finite loss instead of −inf; valid targets are > 0.
    """

    def __init__(self, *, eps: Annotated[float, Range(gt=0)]) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        mask = valid_mask(target)
        d = torch.log(pred.clamp(min=self.eps)) - torch.log(torch.where(mask, target, torch.ones_like(target)))
        return torch.sqrt(_masked_mean(d**2, mask) + 1e-12)


class SILogLoss(nn.Module):
    """Eigen et al. 2014 scale-invariant loss: mean(d²) − λ·mean(d)², d = ln p − ln g, per image then averaged.

    λ = 0 is the log-space MSE, λ = 1 is fully scale invariant; Eigen et al. train with 0.5.
    """

    def __init__(self, *, lam: Annotated[float, Range(min=0, max=1)], eps: Annotated[float, Range(gt=0)]) -> None:
        super().__init__()
        self.lam, self.eps = lam, eps

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        mask = valid_mask(target)
        d = torch.log(pred.clamp(min=self.eps)) - torch.log(torch.where(mask, target, torch.ones_like(target)))
        d = torch.where(mask, d, torch.zeros_like(d)).flatten(1)
        n = mask.flatten(1).sum(1)
        has = n > 0
        n = n.clamp(min=1)
        per_image = (d**2).sum(1) / n - self.lam * (d.sum(1) / n) ** 2
        return (per_image * has).sum() / has.sum().clamp(min=1)
