"""The field's nine depth metrics (as BTS, AdaBins and monodepth2 compute them), per image then averaged
(the BTS/AdaBins convention; DenseDepth and FCRN pool all pixels).

One implementation, in torch; numpy inputs are converted. A pixel counts when
``min_depth < g < max_depth`` (and g is finite); predictions are clipped to ``[min_depth, max_depth]``.
Bounds may be scalars or one value per image (normalised units with a per-image scale).
Images with no valid pixel are left out of the mean (their per-image rows are NaN).

Alignment (``ALIGNMENTS``) fits each prediction to its ground truth over that image's valid pixels before clipping,
for models that predict depth only up to a scale (and shift): ``median`` (monodepth2), ``lsq_scale`` (least squares
in depth, s·p), ``lsq_scale_shift`` (least squares in depth, s·p + t) and ``lsq_disp_scale_shift`` (least squares in
disparity, 1 / (s/p + t): MiDaS's, for models whose output is inverse depth up to an affine map).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from depthbench.metric_names import METRIC_NAMES, METRICS

__all__ = ["METRICS", "METRIC_NAMES", "ALIGNMENTS", "per_image_metrics", "average", "compute_metrics", "align",
           "median_scale", "lsq_scale", "lsq_scale_shift", "lsq_disp_scale_shift"]

ALIGNMENTS = ("none", "median", "lsq_scale", "lsq_scale_shift", "lsq_disp_scale_shift")


def _as_batch(x) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().to("cpu", torch.float64)
    if t.dim() == 4:
        if t.shape[1] != 1:
            raise ValueError(f"expected (N,1,H,W) depth, got shape {tuple(t.shape)}")
        t = t[:, 0]
    if t.dim() == 2:
        t = t[None]
    if t.dim() != 3:
        raise ValueError(f"expected depth shaped (N,H,W) or (N,1,H,W), got {tuple(t.shape)}")
    return t


def _bound(b, n: int) -> torch.Tensor:
    return torch.as_tensor(np.asarray(b, dtype=np.float64)).expand(n).reshape(n, 1, 1)


def per_image_metrics(pred, target, min_depth=1e-3, max_depth=10.0, mask=None,
                      median_scaling: bool = False, alignment: str = "none") -> dict[str, np.ndarray]:
    """Each metric as an array of one value per image. ``mask`` (optional) further restricts valid pixels.

    ``alignment`` (one of ``ALIGNMENTS``) fits each prediction to its ground truth over its valid pixels before
    clipping; ``median_scaling=True`` is ``alignment="median"``: median(g) / median(p) (monodepth2's protocol).
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment {alignment!r}: choose one of {', '.join(ALIGNMENTS)}")
    if median_scaling:
        alignment = "median"
    p, g = _as_batch(pred), _as_batch(target)
    if p.shape != g.shape:
        raise ValueError(f"prediction {tuple(p.shape)} and target {tuple(g.shape)} differ in shape")
    lo, hi = _bound(min_depth, len(g)), _bound(max_depth, len(g))
    valid = torch.isfinite(g) & (g > lo) & (g < hi)
    if mask is not None:
        valid &= _as_batch(mask).bool()
    p = torch.nan_to_num(p, nan=0.0)  # NaN → clipped to min_depth below: a bad prediction, not a skip
    if alignment != "none":
        p = torch.stack([align(p[i], g[i], valid[i], alignment, float(lo[i]), float(hi[i])) for i in range(len(g))])
    # the valid pixels only, image after image: every term below is computed once per pixel that counts
    counts = valid.sum((1, 2))
    img = torch.repeat_interleave(torch.arange(len(g)), counts)
    g = g[valid]
    p = p[valid].clamp(min=lo.view(-1)[img], max=hi.view(-1)[img])
    n = counts.to(torch.float64)

    def mean(x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(len(n), dtype=torch.float64).index_add_(0, img, x) / n

    ratio = torch.maximum(g / p, p / g)
    e = torch.log(p) - torch.log(g)
    d2 = (g - p) ** 2
    e2 = mean(e**2)
    out = {
        "abs_rel": mean((g - p).abs() / g),
        "sq_rel": mean(d2 / g),
        "rmse": mean(d2).sqrt(),
        "rmse_log": e2.sqrt(),
        "log10": mean(e.abs()) / math.log(10),  # |log10 g − log10 p| = |ln p − ln g| / ln 10
        "delta1": mean((ratio < 1.25).double()),
        "delta2": mean((ratio < 1.25**2).double()),
        "delta3": mean((ratio < 1.25**3).double()),
        "silog": 100 * (e2 - mean(e) ** 2).clamp(min=0).sqrt(),
    }
    return {k: v.numpy() for k, v in out.items()}  # n == 0 → NaN rows


def median_scale(p: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """s = median(g) / median(p) (torch's median: the lower middle value of an even count); 1 with no pixel."""
    if g.numel() == 0:
        return torch.ones((), dtype=torch.float64)
    return g.median() / p.median().clamp(min=1e-12)


def lsq_scale(p: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """s minimising Σ (s·p − g)²: Σpg / Σp²; 1 with no pixel or an all-zero prediction."""
    den = (p * p).sum()
    return (p * g).sum() / den if g.numel() and den > 0 else torch.ones((), dtype=torch.float64)


def lsq_scale_shift(p: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(s, t) minimising Σ (s·p + t − g)²: s = cov(p, g) / var(p), t = mean(g) − s·mean(p); a constant prediction
    (var 0) gets s = 0, t = mean(g), its best constant; no pixel gets (1, 0)."""
    if g.numel() == 0:
        return torch.ones((), dtype=torch.float64), torch.zeros((), dtype=torch.float64)
    pm, gm = p.mean(), g.mean()
    var = ((p - pm) ** 2).sum()
    s = ((p - pm) * (g - gm)).sum() / var if var > 0 else torch.zeros((), dtype=torch.float64)
    return s, gm - s * pm


def lsq_disp_scale_shift(p: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(s, t) minimising Σ (s/p + t − 1/g)²: ``lsq_scale_shift`` in disparity (inverse depth)."""
    return lsq_scale_shift(1 / p.clamp(min=1e-12), 1 / g)


def align(p: torch.Tensor, g: torch.Tensor, valid: torch.Tensor, how: str, lo: float = 1e-3,
          hi: float = 10.0) -> torch.Tensor:
    """Prediction ``p`` (one image) fitted to ``g`` over ``valid`` pixels by ``how`` (``ALIGNMENTS``), before
    clipping to [lo, hi]. In disparity the fitted inverse depth is kept within [1/hi, 1/lo] before inverting, so a
    fit that crosses zero gives the far limit, not a negative depth."""
    pv, gv = p[valid], g[valid]
    if how == "none":
        return p
    if how == "median":
        return p * median_scale(pv, gv)
    if how == "lsq_scale":
        return p * lsq_scale(pv, gv)
    if how == "lsq_scale_shift":
        s, t = lsq_scale_shift(pv, gv)
        return s * p + t
    if how == "lsq_disp_scale_shift":
        s, t = lsq_disp_scale_shift(pv, gv)
        return 1 / (s / p.clamp(min=1e-12) + t).clamp(min=1 / hi, max=1 / lo)
    raise ValueError(f"alignment {how!r}: choose one of {', '.join(ALIGNMENTS)}")


def average(rows: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean over the images that had valid pixels; NaN only when none had."""
    return {k: float(np.nanmean(v)) if np.isfinite(v).any() else math.nan for k, v in rows.items()}


def compute_metrics(pred, target, min_depth=1e-3, max_depth=10.0, mask=None,
                    median_scaling: bool = False, alignment: str = "none") -> dict[str, float]:
    """Mean over images of :func:`per_image_metrics`."""
    return average(per_image_metrics(pred, target, min_depth, max_depth, mask, median_scaling, alignment))
