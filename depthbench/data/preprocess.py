"""Frame preprocessing shared by every data source (synthetic now, NYU later).

640×480 RGB → 304×228 (antialiased bilinear); depth → 74×55 by averaging only the valid pixels
under each output cell, so Kinect holes (0) neither drag depth towards 0 nor leak into the
target; a cell stays a hole when under half of it was measured.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["resize_rgb", "resize_depth", "normalize_depth", "DEPTH_NORMS"]

DEPTH_NORMS = ("none", "per_image_max", "max_depth")


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """(N, H, W, 3) uint8 → (N, 3, h, w) uint8."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=tuple(size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8)


def resize_depth(depth: np.ndarray, size: tuple[int, int], min_valid: float = 0.5) -> torch.Tensor:
    """(N, H, W) metres, 0/NaN/inf = missing → (N, 1, h, w) float32 metres, 0 = missing."""
    d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[:, None]
    valid = (torch.isfinite(d) & (d > 0)).float()
    d = torch.where(valid > 0, d, torch.zeros_like(d))
    frac = F.adaptive_avg_pool2d(valid, tuple(size))
    mean = F.adaptive_avg_pool2d(d, tuple(size)) / frac.clamp(min=1e-12)
    return torch.where(frac >= min_valid, mean, torch.zeros_like(mean))


def normalize_depth(depth: torch.Tensor, mode: str, max_depth: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth in the units a run trains on, and the per-image scale back to metres (metres = units × scale).

    ``per_image_max`` divides each map by its own largest valid value (the public re-implementation of
    the paper does this; its RMSE of 0.116 is in these units), ``max_depth`` by the dataset's range,
    ``none`` keeps metres.
    """
    n = depth.shape[0]
    if mode == "none":
        scale = torch.ones(n)
    elif mode == "max_depth":
        scale = torch.full((n,), float(max_depth))
    elif mode == "per_image_max":
        scale = depth.flatten(1).amax(1).clamp(min=1e-6)  # holes are 0, so the max is over valid pixels
    else:
        raise ValueError(f"data.depth_norm={mode!r}: choose one of {', '.join(DEPTH_NORMS)}")
    return depth / scale.view(n, 1, 1, 1), scale
