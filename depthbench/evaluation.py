"""Evaluation: the protocol (which ground truth, crop, resolution and scaling) and the ``Evaluator`` that
scores a run's test predictions under it, in metres and in the units the run trains on.

The field evaluates NYU in several incompatible ways (BTS and AdaBins: raw Kinect depth, their own
crop, full resolution; FCRN and DenseDepth: filled depth, the Eigen crop); every run records the one
it used in its tags (``eval.*``) so no two numbers are compared across protocols by accident. The
formulas themselves are in ``metrics.py``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F

from depthbench.data.preprocess import normalize_depth, resize_depth
from depthbench.data.split import DepthSplit
from depthbench.errors import DepthbenchError
from depthbench.metrics import average, per_image_metrics
from depthbench.config.schema import Data

__all__ = ["CROPS", "RESOLUTIONS", "crop_mask", "protocol_tags", "Evaluator"]

FRAME = (480, 640)
# 0-based inclusive (row0, row1, col0, col1) on the 640×480 frame
CROPS = {
    "none": None,
    "eigen": (20, 459, 24, 615),  # Eigen et al. / DenseDepth / DORN
    "bts": (45, 470, 41, 600),  # BTS / AdaBins: [45:471, 41:601]
}
RESOLUTIONS = ("output", "full")
SCALED = ("rmse", "sq_rel")  # the metrics in depth units; the other seven are ratios and logs of ratios


def crop_mask(name: str, shape: tuple[int, int]) -> torch.Tensor:
    """(H, W) bool: pixels whose centre falls inside the crop, for any grid laid over the frame."""
    h, w = shape
    box = CROPS[name]
    if box is None:
        return torch.ones(h, w, dtype=torch.bool)
    r0, r1, c0, c1 = box
    rows = (torch.arange(h) + 0.5) * FRAME[0] / h - 0.5  # centres in frame pixel coordinates
    cols = (torch.arange(w) + 0.5) * FRAME[1] / w - 0.5
    return ((rows >= r0) & (rows <= r1))[:, None] & ((cols >= c0) & (cols <= c1))[None, :]


def protocol_tags(data) -> dict[str, str]:
    """The run's ``eval.*`` tags from its ``data`` group (its ``eval`` protocol, depth range and units)."""
    eval_cfg, output_size = data.eval, data.output_size
    res = "480x640 (bilinear upsampling)" if eval_cfg.resolution == "full" else f"{output_size[0]}x{output_size[1]}"
    return {
        "eval.gt": eval_cfg.gt,
        "eval.crop": eval_cfg.crop,
        "eval.resolution": res,
        "eval.depth_range": f"({data.min_depth}, {data.max_depth}) m",
        "eval.median_scaling": str(bool(eval_cfg.median_scaling)).lower(),
        "eval.averaging": "per image, then mean over images",
        "eval.metres_scale": {"per_image_max": "each test image's own ground-truth max (oracle scale)",
                              "max_depth": f"fixed {data.max_depth} m", "none": "metres throughout"}
        [data.depth_norm],
    }


class Evaluator:
    """Scores predictions on the test split in metres and in the normalised units the run trains on.

    Metres are recovered with the scale the model's units were made with: the output-grid ground
    truth's (``normalize_depth`` of the 55x74 map), also when scoring the upsampled prediction
    against the 480x640 map, so a perfect prediction costs only what upsampling costs.
    """

    def __init__(self, test: DepthSplit, data: Data, alignment: str = "none", cap: float | None = None) -> None:
        """``data``: the run's data group as ``config.checked`` typed it (its units, depth range and ``eval``
        protocol). An evaluation's variant (``evaluate.variants``) also gives its ``alignment`` (``metrics.ALIGNMENTS``;
        ``data.eval.median_scaling`` means median) and the depth ``cap`` of valid ground truth and clipping, when
        not ``data.max_depth``."""
        self.data, self.indices, e = data, test.indices, data.eval
        self.upper = data.max_depth if cap is None else cap
        self.alignment = "median" if e.median_scaling else alignment
        # ground truth on the prediction's grid in training units (also what the figures show), and its scale
        self.gt_grid_n, self.scale = normalize_depth(test.depth(e.gt), data.depth_norm, data.max_depth)
        self.gt_m = test.full if self.full else test.depth(e.gt)
        self.gt_n = self.gt_m / self.scale.view(-1, 1, 1, 1) if self.full else self.gt_grid_n
        self.mask = crop_mask(e.crop, tuple(self.gt_m.shape[-2:]))
        valid = torch.isfinite(self.gt_m) & (self.gt_m > data.min_depth) & (self.gt_m < self.upper) & self.mask
        if not valid.any():  # every metric would be NaN: the run measures nothing
            known = self.gt_m[torch.isfinite(self.gt_m) & (self.gt_m > 0)]
            spans = f"it spans {float(known.min()):.3g}-{float(known.max()):.3g} m" if known.numel() else "it has none"
            raise DepthbenchError(
                f"no ground-truth pixel of the {len(test)} test images lies between data.min_depth={data.min_depth} "
                f"and data.max_depth={self.upper} m inside data.eval.crop={e.crop} ({spans}), so nothing can be "
                f"measured: widen the depth range to cover it (e.g. data.min_depth=0.001 data.max_depth=10.0).")

    @property
    def full(self) -> bool:
        """Predictions upsampled to the frame's size (``data.eval.resolution=full``), not scored at the output grid."""
        return self.data.eval.resolution == "full"

    def scores(self, pred_n: torch.Tensor) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Per-image metrics of ``pred_n`` (N,1,h,w, training units; on the output grid, or already at the frame's
        size): (in metres, in training units)."""
        scale = self.scale.double().numpy()
        grid, frame = tuple(self.gt_grid_n.shape[-2:]), tuple(self.gt_m.shape[-2:])
        if tuple(pred_n.shape[-2:]) != (frame if self.full else grid):
            if self.full:  # the field's way: the 55x74 prediction upsampled onto the 480x640 ground truth
                pred_n = F.interpolate(pred_n, size=frame, mode="bilinear", align_corners=False)
            else:  # a frame-sized prediction onto the grid, averaged as the ground truth was (preprocess.resize_depth)
                pred_n = resize_depth(pred_n[:, 0].numpy(), grid)
        pred_m = pred_n * self.scale.view(-1, 1, 1, 1)
        metres = per_image_metrics(pred_m, self.gt_m, self.data.min_depth, self.upper, self.mask,
                                   alignment=self.alignment)
        # In training units every map and bound is the metres one divided by the image's scale, and each alignment
        # commutes with that division: the scale-free metrics are the same numbers, RMSE and Sq Rel scale with it.
        # Derived, not recomputed: the per-pixel pass is what an evaluation costs (half of it at 480x640).
        norm = {k: v / scale if k in SCALED else v.copy() for k, v in metres.items()}
        return metres, norm

    def summary(self, pred_n: torch.Tensor, prefix: str) -> tuple[dict[str, float], pd.DataFrame]:
        """Mean metrics (``<prefix>_m/*``, ``<prefix>_norm/*``) and the per-image table they average."""
        metres, norm = self.scores(pred_n)
        means = {f"{prefix}_{unit}/{k}": v for unit, rows in (("m", metres), ("norm", norm))
                 for k, v in average(rows).items()}
        table = pd.DataFrame({"index": self.indices, **{f"{k}_m": v for k, v in metres.items()},
                              **{f"{k}_norm": v for k, v in norm.items()}})
        return means, table
