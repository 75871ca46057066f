"""The fast path: channels_last and torch.compile give the eager contiguous results; bad values are rejected."""
import pytest
import torch
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

from depthbench import engine
from depthbench.config import checked
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.runner import build, fast_path, run
from tests.helpers import ListTracker


def _losses(cfg) -> list[float]:
    c = checked(cfg)
    _, train_set, test_set = load_splits(c.data, c.subset, c.subset_seed)
    torch.manual_seed(0)
    tracker = ListTracker()
    model, loss_fn = build(c.model.net), build(c.loss.fn)
    machine, _ = fast_path(c, model, train_set, 2)
    engine.train(model, loss_fn, train_set, test_set, cfg=c, machine=machine,
                 optimizer_factory=instantiate(c.trainer.optimizer), tracker=tracker)
    return [m["train/loss"] for _, m in tracker.metrics if "train/loss" in m]


# SGD: Adam's first steps move every weight by ~lr whatever the gradient's size, so float-rounding
# differences between memory layouts would grow into visibly different losses within a few steps
SGD = ["trainer.optimizer._target_=torch.optim.SGD", "~trainer.optimizer.betas",
       "trainer.precision=fp32"]  # fp32 on every machine: the layouts' rounding is what is compared


def test_channels_last_gives_the_contiguous_losses(make_cfg):
    contiguous = _losses(make_cfg("model=pure", "model.channels_last=false", *SGD))
    nhwc = _losses(make_cfg("model=pure", "model.channels_last=true", *SGD))
    assert len(contiguous) == len(nhwc) == 4
    assert nhwc == pytest.approx(contiguous, rel=1e-4, abs=1e-6)


def test_model_configs_leave_the_layout_to_the_probe_or_fix_it(make_cfg):
    for model in ("pure", "transfer"):
        assert make_cfg(f"model={model}").model.channels_last in (None, True, False)


@pytest.mark.parametrize("override",
                         ["trainer.compile=maybe", "model.channels_last=sure", "trainer.compile=yes please"])
def test_bad_fast_path_values_are_rejected(make_cfg, override):
    with pytest.raises(ConfigCompositionException, match=f"Error merging override {override}"):  # the schema's bool
        make_cfg(override)


def test_compile_failure_is_a_readable_error(make_cfg, monkeypatch):
    def broken_compile(fn):
        def call(x):
            raise torch._dynamo.exc.TorchDynamoException("no C++ compiler")
        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    machine = engine.Machine(torch.device("cpu"), "fp32", False, 2**30)
    forward = engine.fast_forward(torch.nn.Identity(), torch.nn.Identity(), machine, compile=True)
    with pytest.raises(DepthbenchError, match=r"trainer.compile=true but torch.compile failed.*no C\+\+ compiler"):
        forward(torch.zeros(1))


@pytest.mark.slow  # compiling the train and eval graphs takes ~1 min on 2 CPU cores
def test_compiled_tiny_run_trains(make_cfg):
    eager = _losses(make_cfg("model=pure", *SGD))
    compiled = _losses(make_cfg("model=pure", "trainer.compile=true", *SGD))
    assert compiled == pytest.approx(eager, rel=1e-3, abs=1e-5)
    final = run(make_cfg("model=pure", "trainer.compile=true"))
    assert 0 < final["test_norm/rmse"] < 10
