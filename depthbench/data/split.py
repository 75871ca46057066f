"""Preprocessed split held in memory, and the deterministic draw of a training subset."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["DepthSplit", "draw_subset"]


@dataclass
class DepthSplit:
    """``rgb`` (N,3,h,w) uint8; ``raw``/``filled`` (N,1,h',w') float32 metres (0 = missing); source ``indices``;
    ``full`` (N,1,H,W): one depth map at the frame's own size, when the evaluation protocol asks for it."""

    rgb: torch.Tensor
    raw: torch.Tensor
    filled: torch.Tensor
    indices: np.ndarray
    full: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def depth(self, which: str) -> torch.Tensor:
        if which not in ("raw", "filled"):
            raise ValueError(f"depth source {which!r}: choose raw or filled")
        return getattr(self, which)


def draw_subset(pool_size: int, size: int, seed: int) -> np.ndarray:
    """``size`` distinct indices of ``range(pool_size)``, sorted, the same for the same seed on every machine."""
    if size == pool_size:
        return np.arange(pool_size)
    return np.sort(np.random.default_rng(seed).choice(pool_size, size=size, replace=False))
