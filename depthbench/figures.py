"""Figures a run logs: the qualitative grid of RGB, ground truth and prediction (paper Figs 3–6, 8–14)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # runs headless, in jobs and CI
import matplotlib.pyplot as plt
import numpy as np
import torch

__all__ = ["prediction_grid", "DEPTH_CMAP"]

DEPTH_CMAP = "magma_r"  # near = bright, far = dark, one map everywhere


def prediction_grid(rgb: torch.Tensor, gt: torch.Tensor, pred: torch.Tensor, title: str = ""):
    """One row per image: RGB | ground truth | prediction, depth on a shared colour range per row."""
    k = len(rgb)
    fig, axes = plt.subplots(k, 3, figsize=(9, 2.4 * k), squeeze=False, constrained_layout=True)
    for r in range(k):
        g, p = gt[r, 0].numpy(), pred[r, 0].numpy()
        valid = g > 0
        vmin, vmax = (float(g[valid].min()), float(g[valid].max())) if valid.any() else (0.0, 1.0)
        axes[r, 0].imshow(rgb[r].permute(1, 2, 0).numpy())
        axes[r, 1].imshow(np.where(valid, g, np.nan), cmap=DEPTH_CMAP, vmin=vmin, vmax=vmax)
        im = axes[r, 2].imshow(p, cmap=DEPTH_CMAP, vmin=vmin, vmax=vmax)
        fig.colorbar(im, ax=axes[r, 1:], shrink=0.9)
        for c, name in enumerate(("RGB", "ground truth", "prediction")):
            axes[r, c].set_axis_off()
            if r == 0:
                axes[r, c].set_title(name)
    if title:
        fig.suptitle(title)
    return fig
