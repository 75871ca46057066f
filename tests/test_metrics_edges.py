"""The metrics at their edges, where a changed operator or constant would otherwise go unseen (see
reports/tests/mutation.md): strict depth bounds, exact δ thresholds, SILog's mean term, median scaling
per image, masks, NaN predictions, input shapes and types."""
import math
import warnings

import numpy as np
import pytest
import torch

from depthbench.metrics import compute_metrics, per_image_metrics


def test_the_valid_range_is_open_at_both_ends_with_the_default_bounds():
    g = np.array([[[2.0, 1e-3, 10.0, 10.5]]])  # only 2.0 lies strictly inside (1e-3, 10)
    p = np.array([[[2.0, 5.0, 5.0, 5.0]]])
    assert compute_metrics(p, g)["abs_rel"] == 0.0 and per_image_metrics(p, g)["abs_rel"][0] == 0.0


@pytest.mark.parametrize("ratio,deltas", [(1.25, (0, 1, 1)), (1.5625, (0, 0, 1)), (1.7, (0, 0, 1)),
                                          (1.953125, (0, 0, 0))])
def test_delta_thresholds_are_strict_powers_of_1_25(ratio, deltas):
    """1.25, 1.25² = 1.5625 and 1.25³ = 1.953125 are exact in binary: a ratio equal to one is not below it."""
    m = compute_metrics(np.array([[[ratio]]]), np.array([[[1.0]]]))
    assert (m["delta1"], m["delta2"], m["delta3"]) == deltas


def test_silog_subtracts_the_squared_mean_log_error():
    g = np.array([[[1.0, 1.0]]])
    p = np.array([[[2.0, 4.0]]])  # e = (ln 2, 2 ln 2): mean(e²) = 2.5 ln²2, mean(e)² = 2.25 ln²2
    assert compute_metrics(p, g)["silog"] == pytest.approx(100 * 0.5 * math.log(2), rel=1e-12)
    assert compute_metrics(2 * g, g)["silog"] == pytest.approx(0.0, abs=1e-12)  # a global scale costs nothing


def test_median_scaling_is_per_image_over_valid_pixels_only():
    rng = np.random.default_rng(0)
    g = rng.uniform(1, 5, size=(2, 3, 5))
    p = g * np.array([0.3, 1.8])[:, None, None]  # a different scale per image (inside the depth range)
    g[0, 0, 0], p[0, 0, 0] = 0.0, 1e6  # a hole: its (absurd) prediction must not enter the median
    rows = per_image_metrics(p, g, median_scaling=True)
    assert rows["abs_rel"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert per_image_metrics(p, g)["abs_rel"] == pytest.approx([0.7, 0.8], rel=1e-12)  # unscaled
    one = compute_metrics(np.array([[[0.5, 7.0]]]), np.array([[[2.0, 0.0]]]), median_scaling=True)
    assert one["abs_rel"] == pytest.approx(0.0, abs=1e-12)  # one valid pixel: scaled onto it


def test_median_scaling_survives_a_zero_prediction_and_an_empty_image():
    g = np.array([[[2.0, 4.0]], [[0.0, 0.0]]])
    rows = per_image_metrics(np.zeros_like(g), g, median_scaling=True)
    # a zero median cannot be scaled up: the prediction stays 0, clipped to min_depth
    assert rows["abs_rel"][0] == pytest.approx(((2 - 1e-3) / 2 + (4 - 1e-3) / 4) / 2)
    assert math.isnan(rows["abs_rel"][1])  # no valid pixel: NaN row, no error


def test_a_mask_only_removes_pixels():
    g = np.array([[[1.0, 1.0, 0.0, 1.0]]])
    p = np.array([[[1.0, 3.0, 3.0, 2.0]]])
    mask = np.array([[True, False, True, True]])  # keeps the hole a hole, drops the second pixel
    assert compute_metrics(p, g, mask=mask)["abs_rel"] == pytest.approx(0.5)
    assert compute_metrics(p, g, mask=mask, median_scaling=True)["abs_rel"] == pytest.approx(
        per_image_metrics(p, g, mask=mask, median_scaling=True)["abs_rel"][0])


def test_a_nan_prediction_scores_as_the_minimum_depth():
    m = compute_metrics(np.array([[[np.nan, 2.0]]]), np.array([[[2.0, 2.0]]]))
    assert m["abs_rel"] == pytest.approx((2 - 1e-3) / 2 / 2)


def test_inputs_any_shape_and_type_give_float64_rows():
    rng = np.random.default_rng(1)
    g = rng.uniform(1, 5, size=(2, 1, 3, 4))  # (N, 1, H, W) with H > 1
    p = g * 1.1
    ref = per_image_metrics(p[:, 0], g[:, 0])
    got = per_image_metrics(torch.tensor(p, requires_grad=True), torch.tensor(g))  # a tensor still in a graph
    for k, v in ref.items():
        assert v.dtype == np.float64 and got[k].dtype == np.float64
        assert got[k] == pytest.approx(v, rel=1e-12)
    # one (H, W) map in float32: computed in float64 from the float32 values, not in float32
    p32, g32 = p[0, 0].astype(np.float32), g[0, 0].astype(np.float32)
    single, exact = per_image_metrics(p32, g32), per_image_metrics(p32.astype(np.float64)[None],
                                                                   g32.astype(np.float64)[None])
    for k, v in exact.items():
        assert single[k].dtype == np.float64 and single[k] == pytest.approx(v, rel=1e-13, abs=1e-15), k
    # nested lists are float64 numbers, not float32 tensors
    lists = per_image_metrics(p[:, 0].tolist(), g[:, 0].tolist())
    for k, v in ref.items():
        assert lists[k] == pytest.approx(v, rel=1e-13, abs=1e-15), k


def test_other_ranks_are_named_in_the_error():
    with pytest.raises(ValueError, match=r"expected depth shaped \(N,H,W\) or \(N,1,H,W\), got \(3,\)"):
        compute_metrics(np.ones(3), np.ones(3))


def test_an_image_without_valid_pixels_averages_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Mean of empty slice" would be one
        assert math.isnan(compute_metrics(np.ones((1, 2, 2)), np.zeros((1, 2, 2)))["rmse"])
