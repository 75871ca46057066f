"""The evaluation protocol: which ground truth, which crop, at which resolution, with which scaling.

The field evaluates NYU in several incompatible ways (SPEC §4); every run records the one it used
in its tags (``eval.*``) so no two numbers are compared across protocols by accident.
"""
from __future__ import annotations

import torch


__all__ = ["CROPS", "RESOLUTIONS", "crop_mask", "protocol_tags"]

FRAME = (480, 640)
# 0-based inclusive (row0, row1, col0, col1) on the 640×480 frame
CROPS = {
    "none": None,
    "eigen": (20, 459, 24, 615),  # Eigen et al. / DenseDepth / DORN
    "bts": (45, 470, 41, 600),  # BTS / AdaBins: [45:471, 41:601]
}
RESOLUTIONS = ("output", "full")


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


def protocol_tags(eval_cfg, data_cfg, output_size) -> dict[str, str]:
    res = "480x640 (bilinear upsampling)" if eval_cfg.resolution == "full" else f"{output_size[0]}x{output_size[1]}"
    return {
        "eval.gt": eval_cfg.gt,
        "eval.crop": eval_cfg.crop,
        "eval.resolution": res,
        "eval.depth_range": f"({data_cfg.min_depth}, {data_cfg.max_depth}) m",
        "eval.median_scaling": str(bool(eval_cfg.median_scaling)).lower(),
        "eval.averaging": "per image, then mean over images",
        "eval.metres_scale": {"per_image_max": "each test image's own ground-truth max (oracle scale)",
                              "max_depth": f"fixed {data_cfg.max_depth} m", "none": "metres throughout"}
        [data_cfg.depth_norm],
    }
