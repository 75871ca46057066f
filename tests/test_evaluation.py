"""Evaluation protocol: crops on any grid, median scaling, full-resolution evaluation end to end."""
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench.metrics import compute_metrics
from depthbench.evaluation import crop_mask
from depthbench.runner import run
from depthbench.tracking import resolve_uri


def test_crops_on_the_frame_are_the_published_boxes():
    eigen = crop_mask("eigen", (480, 640))
    assert eigen.sum() == 440 * 592 and eigen[20, 24] and eigen[459, 615] and not eigen[19, 24] and not eigen[20, 616]
    bts = crop_mask("bts", (480, 640))
    assert bts.sum() == (471 - 45) * (601 - 41) and bts[45, 41] and not bts[471, 41]
    assert crop_mask("none", (55, 74)).all()


def test_crops_scale_to_the_output_grid():
    small = crop_mask("eigen", (55, 74))
    assert not small[0].any() and not small[:, 0].any() and small[27, 37]
    assert 0.8 < small.float().mean() < 0.9  # the crop keeps 85% of the frame


def test_median_scaling_removes_a_global_scale():
    g = np.random.default_rng(0).uniform(1, 5, size=(2, 6, 6))
    scaled = compute_metrics(g * 1.7, g, median_scaling=True)
    assert scaled["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert compute_metrics(g * 1.7, g)["abs_rel"] == pytest.approx(0.7)


def test_mask_restricts_the_pixels():
    g = np.ones((1, 2, 2))
    p = np.array([[[1.0, 3.0], [1.0, 1.0]]])
    mask = np.array([[True, False], [True, True]])
    assert compute_metrics(p, g, mask=mask)["abs_rel"] == 0.0


def test_full_resolution_cropped_median_scaled_run(make_cfg):
    cfg = make_cfg("data.eval.resolution=full", "data.eval.crop=eigen", "data.eval.median_scaling=true",
                   "data.eval.gt=raw")
    result = run(cfg)
    r = MlflowClient(resolve_uri(cfg.tracking)).get_run(result["run_id"])
    t = r.data.tags
    assert (t["eval.gt"], t["eval.crop"], t["eval.median_scaling"]) == ("raw", "eigen", "true")
    assert t["eval.resolution"].startswith("480x640")
    assert np.isfinite(result["test_m/abs_rel"]) and 0 < result["test_m/delta1"] <= 1
    assert torch.isfinite(torch.tensor(r.data.metrics["baseline_m/rmse"]))


@pytest.mark.parametrize("gt", ["filled", "raw"])
def test_a_perfect_prediction_costs_only_the_upsampling(make_cfg, gt):
    """At the output grid a perfect prediction scores 0; at full resolution it scores exactly what upsampling the
    perfect 55x74 map onto the 480x640 ground truth costs, in metres and in training units alike."""
    from depthbench.data import load_splits
    from depthbench.evaluation import Evaluator
    from depthbench.config import checked

    def evaluator(resolution):
        cfg = make_cfg(f"data.eval.gt={gt}", f"data.eval.resolution={resolution}")
        _, _, test = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
        return Evaluator(test, checked(cfg).data), test

    small, test = evaluator("output")
    metres, norm = small.scores(small.gt_grid_n)
    assert np.nanmax(metres["abs_rel"]) < 1e-6 and np.nanmax(norm["abs_rel"]) < 1e-6 and metres["delta1"].min() == 1

    full, test = evaluator("full")
    metres, norm = full.scores(full.gt_grid_n)
    upsampled = torch.nn.functional.interpolate(test.depth(gt), size=(480, 640), mode="bilinear", align_corners=False)
    cost = compute_metrics(upsampled, test.full)
    assert np.nanmean(metres["abs_rel"]) == pytest.approx(cost["abs_rel"], rel=1e-5)
    assert np.nanmean(metres["rmse"]) == pytest.approx(cost["rmse"], rel=1e-5)
    assert np.nanmean(norm["abs_rel"]) == pytest.approx(cost["abs_rel"], rel=1e-5)  # one scale for both units
    assert 0 < cost["abs_rel"] < 0.05
