"""Losses against hand-computed values; masking of holes; every conf/loss option never NaN."""
import math

import pytest
import torch

from depthbench.config import compose_config
from depthbench.runner import build
from tests.conftest import CONF
from tests.helpers import option

# valid pixels: (p, g) = (1, 1), (3, 2), (4, 4); the 0 in the target is a Kinect hole
PRED = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
TARGET = torch.tensor([[[[1.0, 0.0], [2.0, 4.0]]]])


def test_rmse_hand_computed():
    assert option("loss", "rmse")(PRED, TARGET).item() == pytest.approx(math.sqrt(1 / 3), rel=1e-6)


def test_rmsle_is_the_log_of_the_ratio_not_log1p():
    expected = math.sqrt(math.log(1.5) ** 2 / 3)
    assert option("loss", "rmsle")(PRED, TARGET).item() == pytest.approx(expected, rel=1e-5)
    log1p_version = math.sqrt((math.log(4) - math.log(3)) ** 2 / 3)
    assert abs(option("loss", "rmsle")(PRED, TARGET).item() - log1p_version) > 1e-2


def test_rmsle_is_scale_free():
    assert option("loss", "rmsle")(PRED * 10, TARGET
                                   * 10).item() == pytest.approx(option("loss", "rmsle")(PRED, TARGET).item(), rel=1e-5)


@pytest.mark.parametrize("lam", [0.0, 0.5, 1.0])
def test_silog_hand_computed(lam):
    d = [0.0, math.log(1.5), 0.0]
    expected = sum(x * x for x in d) / 3 - lam * (sum(d) / 3) ** 2
    assert option("loss", "silog", lam=lam)(PRED, TARGET).item() == pytest.approx(expected, rel=1e-5)


def test_silog_with_lambda_one_ignores_a_global_scale():
    target = torch.rand(2, 1, 5, 5) + 0.5
    assert option("loss", "silog", lam=1.0)(target * 3.0, target).item() == pytest.approx(0.0, abs=1e-6)


def test_silog_is_per_image_then_averaged():
    pred = torch.ones(2, 1, 1, 2)
    target = torch.tensor([[[[1.0, 0.0]]], [[[2.0, 4.0]]]])
    per = [0.0, (math.log(0.5) ** 2 + math.log(0.25) ** 2) / 2 - 0.5 * ((math.log(0.5) + math.log(0.25)) / 2) ** 2]
    assert option("loss", "silog")(pred, target).item() == pytest.approx(sum(per) / 2, rel=1e-5)


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF / "loss").glob("*.yaml")))  # every loss option
@pytest.mark.parametrize("case", ["all_holes", "nan_target", "zero_pred", "exact"])
def test_never_nan(name, case):
    loss = build(compose_config([f"loss={name}"]).loss.fn)
    pred = torch.rand(2, 1, 4, 4, requires_grad=True)
    target = torch.rand(2, 1, 4, 4) + 0.1
    if case == "all_holes":
        target = torch.zeros_like(target)
    elif case == "nan_target":
        target[0, 0, 0, 0], target[1, 0, 1, 1] = float("nan"), float("inf")
    elif case == "zero_pred":
        pred = torch.zeros(2, 1, 4, 4, requires_grad=True)
    elif case == "exact":
        pred = target.clone().requires_grad_(True)
    value = loss(pred, target)
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(pred.grad).all()
    if case == "all_holes":
        assert value.item() == pytest.approx(0.0, abs=1e-5)
