"""trainer.precision=auto / model.channels_last=null: the decision from timings, the real probe and its cache,
what a run records, and that a resumed run keeps the path its checkpoint was trained with."""
import json
import re

import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench import engine, precision
from depthbench.config import checked
from depthbench.data import load_splits
from tests.helpers import option
from depthbench.runner import build, fast_path, run
from depthbench.tracking import resolve_uri

NO_AMX = {"matmul_fp32": 1.0, "matmul_bf16": 95.0, "fp32": 0.10, "fp32-nhwc": 0.087}  # bf16 never timed
AMX = {"matmul_fp32": 5.0, "matmul_bf16": 1.0, "fp32": 0.40, "fp32-nhwc": 0.30, "bf16": 0.12, "bf16-nhwc": 0.09}
BOTH = (False, True)


def test_without_fast_bf16_kernels_fp32_is_kept_and_bf16_never_timed():
    c = precision.decide(NO_AMX, BOTH, bf16_checked=True)
    assert (c.precision, c.channels_last) == ("fp32", True) and f"under {precision.KERNEL_GATE}x" in c.why


def test_a_clearly_faster_checked_bf16_step_is_chosen_with_its_layout():
    c = precision.decide(AMX, BOTH, bf16_checked=True)
    assert (c.precision, c.channels_last) == ("bf16", True) and "3.33x" in c.why  # 0.30 / 0.09


def test_bf16_needs_the_models_check():
    c = precision.decide(AMX, BOTH, bf16_checked=False)
    assert c.precision == "fp32" and "bf16_checked=false" in c.why


def test_a_marginal_bf16_gain_keeps_fp32_and_a_layout_tie_keeps_contiguous():
    seconds = {**AMX, "bf16": 0.35, "bf16-nhwc": 0.36, "fp32": 0.40, "fp32-nhwc": 0.39}
    c = precision.decide(seconds, BOTH, bf16_checked=True)
    assert (c.precision, c.channels_last) == ("fp32", False)  # 1.14x < 1.3x; NHWC 1.03x < 1.05x


def test_a_fixed_layout_is_kept():
    assert precision.decide(AMX, (False,), bf16_checked=True).channels_last is False


def test_explicit_bf16_on_slow_kernels_is_warned_with_the_measured_slowdown():
    assert "95x as long" in precision.slowdown(NO_AMX)
    assert precision.slowdown(AMX) is None


def test_the_real_probe_runs_once_then_answers_from_its_cache(make_cfg, tmp_path):
    cfg = make_cfg("model=pure", "model.net.stem_channels=4", "model.net.width=4", "model.net.mix_channels=4")
    cfg.trainer.cache_dir = str(tmp_path)
    _, train_set, _ = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    model = build(cfg.model.net)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    first, choice = fast_path(checked(cfg), model, train_set, 2)
    assert first.precision in ("fp32", "bf16") and isinstance(first.channels_last, bool)
    assert {"matmul_fp32", "matmul_bf16", "fp32", "fp32-nhwc"} <= set(choice.seconds)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in state.items())  # timed on a copy
    assert torch.equal(rng, torch.get_rng_state())  # and without drawing from the run's RNG
    files = list((tmp_path / "probes").glob("*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text())["key"]["machine"] == precision.machine(first.device)
    files[0].write_text(files[0].read_text().replace(f'"precision": "{first.precision}"', '"precision": "bf16"'))
    again, _ = fast_path(checked(cfg), model, train_set, 2)
    assert again.precision == "bf16"  # read back from the cache, not measured again


def test_explicit_values_skip_the_probe(make_cfg, tmp_path):
    cfg = make_cfg("model=pure", "trainer.precision=fp32", "model.channels_last=false")
    cfg.trainer.cache_dir = str(tmp_path)
    _, train_set, _ = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    s, choice = fast_path(checked(cfg), option("model", "pure"), train_set, 2)
    assert (s.precision, s.channels_last, choice.why) == ("fp32", False, "set in the config")
    assert not (tmp_path / "probes").exists()


def test_an_explicit_precision_with_a_probed_layout_is_what_the_tags_say(make_cfg, tmp_path):
    """The probe picks the layout; its own precision preference (cached bf16 here) must not reach the tags."""
    cfg = make_cfg("model=pure", "model.net.stem_channels=4", "model.net.width=4", "model.net.mix_channels=4")
    cfg.trainer.cache_dir = str(tmp_path)
    _, train_set, _ = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    model = build(cfg.model.net)
    fast_path(checked(cfg), model, train_set, 2)
    (cached,) = (tmp_path / "probes").glob("*.json")
    cached.write_text(re.sub(r'"precision": "\w+"', '"precision": "bf16"', cached.read_text()))
    cfg.trainer.precision = "fp32"
    s, choice = fast_path(checked(cfg), model, train_set, 2)
    assert s.precision == choice.tags()["precision.chosen"] == "fp32"
    assert choice.why.startswith("precision fp32 set in the config")


def test_a_run_records_the_choice(make_cfg):
    cfg = make_cfg()
    result = run(cfg)
    tags = MlflowClient(resolve_uri(cfg.tracking)).get_run(result["run_id"]).data.tags
    assert tags["precision.chosen"] in ("fp32", "bf16") and tags["channels_last.chosen"] in ("true", "false")
    assert "matmul_fp32" in tags["precision.probe"] and tags["precision.why"]


def test_checkpoints_hold_the_path_they_were_trained_with(make_cfg):
    c = checked(make_cfg("trainer.precision=fp32", "model.channels_last=true", "trainer.checkpoint_every=1"))
    _, train_set, test_set = load_splits(c.data, c.subset, c.subset_seed)
    model, loss_fn = build(c.model.net), build(c.loss.fn)
    machine, _ = fast_path(c, model, train_set, 2)
    saved = []
    from tests.helpers import ListTracker

    engine.train(model, loss_fn, train_set, test_set, cfg=c, machine=machine, tracker=ListTracker(),
                 optimizer_factory=torch.optim.Adam, save=saved.append)
    assert saved and saved[0]["fast_path"] == {"precision": "fp32", "channels_last": True}


def test_the_engine_refuses_an_unresolved_path(make_cfg):
    c = checked(make_cfg())
    assert (c.trainer.precision, c.model.channels_last) == ("auto", None)  # the defaults leave both to the probe
    with pytest.raises(ValueError, match="resolve them first"):
        engine.Machine(torch.device("cpu"), c.trainer.precision, c.model.channels_last, 2**30)
