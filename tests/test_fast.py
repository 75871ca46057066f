"""The fast path: channels_last and torch.compile give the eager contiguous results; bad values are rejected."""
import pytest
import torch
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

from depthbench import engine
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.runner import build, fast_path, run, train_settings
from depthbench.schedule import parse_phases
from tests.helpers import ListTracker


def _losses(cfg) -> list[float]:
    phases = parse_phases(cfg.schedule)
    _, train_set, test_set = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    torch.manual_seed(0)
    tracker = ListTracker()
    model, loss_fn = build(cfg.model.net), build(cfg.loss.fn)
    settings, _ = fast_path(cfg, train_settings(cfg, phases[-1].end), model, train_set, 2)
    engine.train(model, loss_fn, train_set, test_set, phases=phases,
                 optimizer_factory=instantiate(cfg.trainer.optimizer), settings=settings, tracker=tracker)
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


@pytest.mark.parametrize("override", ["trainer.compile=maybe", "model.channels_last=sure", "trainer.compile=yes please"])
def test_bad_fast_path_values_are_rejected(make_cfg, override):
    with pytest.raises(ConfigCompositionException, match=f"Error merging override {override}"):  # the schema's bool
        make_cfg(override)


def test_compile_failure_is_a_readable_error(make_cfg, monkeypatch):
    def broken_compile(fn):
        def call(x):
            raise torch._dynamo.exc.TorchDynamoException("no C++ compiler")
        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    s = train_settings(make_cfg("trainer.compile=true"), 2)
    forward = engine.fast_forward(torch.nn.Identity(), torch.nn.Identity(), s)
    with pytest.raises(DepthbenchError, match=r"trainer.compile=true but torch.compile failed.*no C\+\+ compiler"):
        forward(torch.zeros(1))


@pytest.mark.slow  # compiling the train and eval graphs takes ~1 min on 2 CPU cores
def test_compiled_tiny_run_trains(make_cfg):
    eager = _losses(make_cfg("model=pure", *SGD))
    compiled = _losses(make_cfg("model=pure", "trainer.compile=true", *SGD))
    assert compiled == pytest.approx(eager, rel=1e-3, abs=1e-5)
    final = run(make_cfg("model=pure", "trainer.compile=true"))
    assert 0 < final["test_norm/rmse"] < 10
