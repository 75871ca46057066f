"""The qualitative grid (paper Figs 3–6, 8–14): RGB | ground truth | one column per prediction.

One implementation for the grid a run logs at each snapshot epoch and the report's grids that set
several configurations side by side.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # runs headless, in jobs and CI
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["prediction_grid", "DEPTH_CMAP"]

DEPTH_CMAP = "magma_r"  # near = bright, far = dark, one map everywhere
CELL = (114, 152)  # pixels per panel: the 228x304 RGB at half size, a 55x74 map about doubled
GAP = 4


def _unit_range(depth: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``depth`` on its row's ground-truth range: 0 = the nearest valid pixel, 1 = the farthest."""
    valid = gt > 0
    lo, hi = (float(gt[valid].min()), float(gt[valid].max())) if valid.any() else (0.0, 1.0)
    return (depth - lo) / max(hi - lo, 1e-12)


def _fit(img: np.ndarray) -> np.ndarray:
    """Nearest-neighbour resize to one ``CELL``: no smoothing, so each predicted value stays visible."""
    h, w = img.shape[:2]
    return img[np.arange(CELL[0]) * h // CELL[0]][:, np.arange(CELL[1]) * w // CELL[1]]


def prediction_grid(rgb, gt, columns: list[tuple[str, object]], title: str = ""):
    """A figure of rows of test images: RGB (N,3,H,W uint8), ground truth (N,1,h,w; holes white), then one
    column per ``(name, prediction (N,1,h,w))``, all on one colour scale per row (its ground truth's range),
    so columns compare at a glance. Arrays or tensors.

    The panels are composed into one pixel mosaic and drawn as a single image: a matplotlib axes per
    panel costs ~40 ms each to lay out and resample, which a 12-configuration grid multiplies.
    """
    rgb, gt = np.asarray(rgb), np.asarray(gt)
    columns = [(name, np.asarray(pred, dtype=np.float32)) for name, pred in columns]
    cmap = matplotlib.colormaps[DEPTH_CMAP]
    k, width = len(rgb), 2 + len(columns)
    mosaic = np.ones((k * (CELL[0] + GAP) - GAP, width * (CELL[1] + GAP) - GAP, 3))
    for r in range(k):
        g = gt[r, 0]
        panels = [rgb[r].transpose(1, 2, 0) / 255.0,
                  np.where((g > 0)[..., None], cmap(np.clip(_unit_range(g, g), 0, 1))[..., :3], 1.0)]
        panels += [cmap(np.clip(_unit_range(pred[r, 0], g), 0, 1))[..., :3] for _, pred in columns]
        for c, panel in enumerate(panels):
            y, x = r * (CELL[0] + GAP), c * (CELL[1] + GAP)
            mosaic[y : y + CELL[0], x : x + CELL[1]] = _fit(panel)
    h, w = mosaic.shape[:2]
    top, right = 48, 90  # pixels for the titles and the colour bar
    fig = plt.figure(figsize=((w + right) / 100, (h + top) / 100), dpi=100)
    ax = fig.add_axes((0, 0, w / (w + right), h / (h + top)))
    ax.imshow(mosaic, interpolation="nearest")
    ax.set_axis_off()
    for c, name in enumerate(["RGB", "ground truth", *(name for name, _ in columns)]):
        ax.text(c * (CELL[1] + GAP) + CELL[1] / 2, -4, name, ha="center", va="bottom", fontsize=7)
    cax = fig.add_axes((w / (w + right) + 0.01, 0.1, 12 / (w + right), 0.7))
    bar = fig.colorbar(matplotlib.cm.ScalarMappable(cmap=cmap), cax=cax)
    bar.set_label("depth in the row's ground-truth range", fontsize=7)
    bar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=9, y=1 - 8 / (h + top), va="top")
    return fig
