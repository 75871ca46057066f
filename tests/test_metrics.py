"""The nine metrics against hand-computed values; masking, clipping, per-image averaging, input types."""
import math

import numpy as np
import pytest
import torch

from depthbench.metrics import METRICS, compute_metrics, per_image_metrics

G = np.array([[[1.0, 2.0, 4.0]]])  # one image, three valid pixels
P = np.array([[[2.0, 2.0, 2.0]]])
L2 = math.log(2)
EXPECTED = {
    "abs_rel": (1 + 0 + 0.5) / 3,
    "sq_rel": (1 + 0 + 1) / 3,
    "rmse": math.sqrt(5 / 3),
    "rmse_log": math.sqrt(2 * L2**2 / 3),
    "log10": 2 * math.log10(2) / 3,
    "delta1": 1 / 3,  # ratios 2, 1, 2
    "delta2": 1 / 3,  # 1.25² = 1.5625 < 2
    "delta3": 1 / 3,  # 1.25³ = 1.953 < 2
    "silog": 100 * math.sqrt(2 * L2**2 / 3),  # e = (ln2, 0, −ln2): mean 0
}


def test_keys_are_the_nine_metrics():
    assert tuple(compute_metrics(P, G)) == METRICS == (
        "abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "delta1", "delta2", "delta3", "silog")


def test_hand_computed():
    got = compute_metrics(P, G)
    for k, v in EXPECTED.items():
        assert got[k] == pytest.approx(v, rel=1e-9), k


def test_torch_numpy_and_channel_dim_agree():
    a = compute_metrics(P, G)
    b = compute_metrics(torch.tensor(P, dtype=torch.float32), torch.tensor(G, dtype=torch.float32))
    c = compute_metrics(P[:, None], G[:, None])
    for k in METRICS:
        assert a[k] == pytest.approx(b[k], rel=1e-6) and a[k] == pytest.approx(c[k], rel=1e-12)


def test_invalid_ground_truth_is_masked():
    g = np.array([[[1.0, 2.0, 4.0, 0.0, 12.0, np.nan]]])  # hole, beyond max_depth, NaN
    p = np.array([[[2.0, 2.0, 2.0, 5.0, 5.0, 5.0]]])
    assert compute_metrics(p, g)["abs_rel"] == pytest.approx(EXPECTED["abs_rel"])


def test_predictions_are_clipped_to_the_depth_range():
    g = np.array([[[5.0, 5.0]]])
    p = np.array([[[50.0, -3.0]]])  # → 10 and 1e-3
    assert compute_metrics(p, g)["abs_rel"] == pytest.approx(((10 - 5) / 5 + (5 - 1e-3) / 5) / 2)


def test_per_image_then_averaged():
    g = np.array([[[1.0, 1.0, 1.0, 1.0]], [[1.0, 0.0, 0.0, 0.0]]])
    p = np.array([[[1.0, 1.0, 1.0, 1.0]], [[2.0, 2.0, 2.0, 2.0]]])
    rows = per_image_metrics(p, g)
    assert rows["abs_rel"].tolist() == pytest.approx([0.0, 1.0])
    assert compute_metrics(p, g)["abs_rel"] == pytest.approx(0.5)  # pooled pixels would give 0.2


def test_image_without_valid_pixels_is_left_out():
    g = np.array([[[2.0, 2.0]], [[0.0, 0.0]]])
    p = np.array([[[1.0, 1.0]], [[1.0, 1.0]]])
    rows = per_image_metrics(p, g)
    assert math.isnan(rows["rmse"][1])
    assert compute_metrics(p, g)["rmse"] == pytest.approx(1.0)
    assert math.isnan(compute_metrics(p[1:], g[1:])["rmse"])


def test_per_image_bounds_for_normalised_units():
    g = np.array([[[0.5, 1.0]], [[0.25, 1.0]]])
    p = np.array([[[2.0, 2.0]], [[0.5, 0.5]]])
    got = per_image_metrics(p, g, min_depth=np.array([1e-4, 1e-4]), max_depth=np.array([1.5, 4.0]))
    # image 0: predictions clipped to 1.5 → |0.5−1.5|/0.5 and |1−1.5|/1
    assert got["abs_rel"][0] == pytest.approx((2.0 + 0.5) / 2)
    assert got["abs_rel"][1] == pytest.approx((1.0 + 0.5) / 2)


def test_perfect_prediction():
    g = np.random.default_rng(0).uniform(0.5, 9, size=(3, 4, 5))
    m = compute_metrics(g, g)
    assert m["abs_rel"] == m["rmse"] == m["silog"] == 0.0 and m["delta1"] == 1.0


def test_bad_shapes_are_reported():
    with pytest.raises(ValueError, match="differ in shape"):
        compute_metrics(np.ones((1, 2, 2)), np.ones((1, 2, 3)))
    with pytest.raises(ValueError, match=r"\(N,1,H,W\)"):
        compute_metrics(np.ones((1, 3, 2, 2)), np.ones((1, 3, 2, 2)))
