"""Alignment (metrics.align and its fits) against hand-computed values, and what it does to the metrics."""
import numpy as np
import pytest
import torch

from depthbench.metrics import (ALIGNMENTS, align, compute_metrics, lsq_disp_scale_shift, lsq_scale, lsq_scale_shift,
                                median_scale)


def t(*values):
    return torch.tensor(values, dtype=torch.float64)


def test_median_scale_by_hand():
    assert float(median_scale(t(1, 2, 3), t(2, 4, 6))) == 2.0
    # an even count: torch's median is the lower middle value (2 of 1, 2, 4, 8), as the training runs used it
    assert float(median_scale(t(1, 2, 4, 8), t(3, 3, 3, 3))) == 1.5


def test_lsq_scale_by_hand():
    assert float(lsq_scale(t(1, 2), t(2, 3))) == pytest.approx((1 * 2 + 2 * 3) / (1 + 4))  # Σpg / Σp² = 1.6
    assert float(lsq_scale(t(0, 0), t(2, 3))) == 1.0  # nothing to scale: left alone


def test_lsq_scale_shift_by_hand():
    s, b = lsq_scale_shift(t(0, 1, 2), t(1, 3, 5))  # g = 2p + 1 exactly
    assert (float(s), float(b)) == pytest.approx((2.0, 1.0))
    s, b = lsq_scale_shift(t(1, 2, 3), t(1, 1, 4))  # cov 3 / var 2 = 1.5; t = mean g − 1.5 · mean p = 2 − 3
    assert (float(s), float(b)) == pytest.approx((1.5, -1.0))
    s, b = lsq_scale_shift(t(5, 5, 5), t(1, 2, 6))  # a constant prediction: its best constant, the mean
    assert (float(s), float(b)) == (0.0, 3.0)


def test_lsq_in_disparity_by_hand():
    p = t(1, 2, 4)  # disparities 1, 0.5, 0.25
    g = 1 / (2 / p + 0.5)  # 1/g = 2 · (1/p) + 0.5
    s, b = lsq_disp_scale_shift(p, g)
    assert (float(s), float(b)) == pytest.approx((2.0, 0.5))
    assert torch.allclose(align(p, g, torch.ones(3, dtype=torch.bool), "lsq_disp_scale_shift"), g)


def test_a_fit_crossing_zero_disparity_gives_the_far_limit():
    p = t(1, 2, 4)
    g = t(1, 2, 4)
    out = align(p, g, torch.tensor([True, True, False]), "lsq_disp_scale_shift", lo=0.5, hi=3.0)
    assert float(out.max()) <= 3.0 + 1e-12 and float(out.min()) >= 0.5 - 1e-12


def test_fits_use_only_the_valid_pixels():
    p, g = t(1, 2, 100), t(2, 4, 1)
    valid = torch.tensor([True, True, False])
    assert torch.equal(align(p, g, valid, "median"), p * 2)  # medians of (1, 2) and (2, 4): the lower, 1 and 2
    assert torch.allclose(align(p, g, valid, "lsq_scale"), p * 2)
    assert torch.allclose(align(p, g, valid, "lsq_scale_shift"), p * 2)


G = np.array([[[1.0, 2.0, 4.0, 3.0]], [[2.0, 5.0, 0.0, 7.0]]])  # two images, one hole
P = np.array([[[1.5, 2.2, 3.0, 3.1]], [[2.5, 4.0, 9.0, 6.5]]])


@pytest.mark.parametrize("alignment", ["median", "lsq_scale", "lsq_scale_shift", "lsq_disp_scale_shift"])
def test_alignment_removes_what_it_fits(alignment):
    """A prediction off by what an alignment fits scores exactly as the prediction itself under that alignment."""
    off = {"median": lambda p: 1.25 * p, "lsq_scale": lambda p: 1.25 * p, "lsq_scale_shift": lambda p: 0.7 * p + 0.4,
           "lsq_disp_scale_shift": lambda p: 1 / (0.6 / p + 0.05)}[alignment]
    a, b = compute_metrics(P, G, alignment=alignment), compute_metrics(off(P), G, alignment=alignment)
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), k
    if alignment != "lsq_disp_scale_shift":  # and unaligned, the offset costs
        assert compute_metrics(off(P), G)["abs_rel"] > compute_metrics(P, G)["abs_rel"]


def test_a_perfect_affine_prediction_scores_zero_under_scale_and_shift():
    m = compute_metrics(0.5 * G + 1.0, G, alignment="lsq_scale_shift")  # the hole has no say in the fit
    assert m["abs_rel"] == pytest.approx(0, abs=1e-12) and m["delta1"] == 1.0


def test_median_scaling_flag_is_the_median_alignment():
    assert compute_metrics(P, G, median_scaling=True) == compute_metrics(P, G, alignment="median")


def test_an_unknown_alignment_is_refused():
    with pytest.raises(ValueError, match="lsq_scale"):
        compute_metrics(P, G, alignment="affine")
    assert ALIGNMENTS[0] == "none"


@pytest.mark.parametrize("alignment", ALIGNMENTS)
@pytest.mark.parametrize("full", [False, True])
def test_training_units_are_the_metres_metrics_rescaled(alignment, full):
    """Evaluator derives the normalised metrics from the metres ones (one per-pixel pass): they equal a direct
    computation in normalised units (to the float32 rounding of the maps), under every alignment, on the grid and at
    the frame's size."""
    from depthbench.data.split import DepthSplit
    from depthbench.evaluation import Evaluator
    from depthbench.metrics import per_image_metrics
    from depthbench.config.schema import Data, Eval

    gen = torch.Generator().manual_seed(0)
    grid = torch.rand(3, 1, 6, 8, generator=gen) * 8 + 0.5
    grid[0, 0, 0, :3] = 0  # holes
    frame = torch.rand(3, 1, 24, 32, generator=gen) * 8 + 0.5
    split = DepthSplit(torch.zeros(3, 3, 6, 8, dtype=torch.uint8), grid, grid, np.arange(3), frame if full else None)
    data = Data(depth_norm="per_image_max", min_depth=1e-3, max_depth=10.0,
                eval=Eval(gt="filled", crop="eigen", resolution="full" if full else "output", median_scaling=False))
    ev = Evaluator(split, data, alignment, cap=7.0)
    pred_n = torch.rand(3, 1, 6, 8, generator=gen) + 0.2
    _, norm = ev.scores(pred_n)
    if full:
        pred_n = torch.nn.functional.interpolate(pred_n, size=(24, 32), mode="bilinear", align_corners=False)
    scale = ev.scale.double().numpy()
    direct = per_image_metrics(pred_n, ev.gt_n, 1e-3 / scale, 7.0 / scale, ev.mask, alignment=alignment)
    for k in direct:
        np.testing.assert_allclose(norm[k], direct[k], rtol=1e-6, atol=1e-9, err_msg=k)  # float32 maps
