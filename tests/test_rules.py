"""Every key of every composed config is typed and range-checked before a run opens; runs that measure nothing fail.

The walk below finds its keys in the composed configs and their ranges in depthbench/config/schema.py, or for
model.net, loss.fn and data.source in the signature of the class their _target_ names (depthbench.config.ranges),
so a key added to a YAML option (and to its schema or its class) is covered without a new test.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
import typing

import pytest
import torch
from hydra._internal.config_loader_impl import ConfigLoaderImpl
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import ConfigCompositionException
from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.nodes import AnyNode, BooleanNode, FloatNode, IntegerNode, StringNode

from depthbench.config import schema
from depthbench.config_roots import group_dir
from depthbench.errors import DepthbenchError
from depthbench.config.ranges import spec
from depthbench.config.rules import HYDRA_KEYS, check, kwarg_bounds, option_class, problems
from depthbench.runner import run
from depthbench.tracking import resolve_uri
from tests.conftest import TINY
from tests.helpers import depthbench

GROUPS = ["model", "loss", "schedule", "data", "trainer", "tracking", "experiment"]
OPTIONS = [()] + [(f"{g}={p.stem}",) for g in GROUPS for p in sorted(group_dir(g).glob("*.yaml"))]
PARSER = OverridesParser.create()


def _override(cfg: DictConfig, line: str) -> DictConfig:
    """``cfg`` with one command-line override applied by Hydra's own override code (composing again per key is slow)."""
    out = copy.deepcopy(cfg)
    ConfigLoaderImpl._apply_overrides_to_config(PARSER.parse_overrides([line]), out)
    return out


def _leaves(node: DictConfig, prefix: str = ""):
    """(key, field metadata, node) for every value under a typed node, lists as one value."""
    kind = OmegaConf.get_type(node)
    for f in dataclasses.fields(kind):
        key, child = f"{prefix}{f.name}", node._get_node(f.name)
        if f.metadata.get("signature"):  # a class's keyword arguments, typed by its signature
            yield key, f.metadata, child
            params = spec(option_class(child, key))
            for name in child:
                meta = {"param": params[name]} if name not in HYDRA_KEYS else {"kwarg": name}
                yield f"{key}.{name}", meta, child._get_node(name)
        elif f.metadata.get("open"):  # a class's keyword arguments (or null): untyped, each checked by the rules
            yield key, f.metadata, child
            for name in child if isinstance(child, DictConfig) else ():
                yield f"{key}.{name}", {"kwarg": name}, child._get_node(name)
        elif isinstance(child, DictConfig) and not child._is_none():
            yield key, f.metadata, child
            yield from _leaves(child, key + ".")
        elif isinstance(child, ListConfig):
            yield key, f.metadata, child
            for i, item in enumerate(child):
                if isinstance(item, DictConfig):
                    yield from _leaves(item, f"{key}.{i}.")
        else:
            yield key, f.metadata, child


def _wrong_type(child, metadata) -> str | None:
    """A value of the wrong type for this node, as a user would type it (None: it takes any value)."""
    if "param" in metadata:  # a constructor parameter: the type its annotation gives
        p = metadata["param"]
        if p.kind is None:
            return None
        return "abc" if p.items else {str: "[1,2]", bool: "maybe", int: "abc", float: "abc"}[p.kind]
    if isinstance(child, AnyNode):  # an optimizer argument: the type of its current value
        value = child._value()
        return "maybe" if isinstance(value, bool) else "[1,2]" if isinstance(value, str) else "abc"
    if isinstance(child, (IntegerNode, FloatNode)):
        return "abc"
    if isinstance(child, BooleanNode):
        return "maybe"
    if isinstance(child, ListConfig):
        item = child._metadata.element_type
        return "[abc]" if item in (int, float) or dataclasses.is_dataclass(item) else "abc"
    if isinstance(child, (StringNode, DictConfig)):
        return "[1,2]"
    raise AssertionError(f"untyped node {type(child).__name__}")


def _out_of_range(metadata, child):
    """A value that breaks the field's range (a bound just past it, or a name not among the choices), or None."""
    if metadata.get("kwarg") in ("_target_", "_partial_"):
        return None
    rule = (kwarg_bounds(metadata["kwarg"]) if "kwarg" in metadata else metadata["param"].rule
            if "param" in metadata else schema.bounds(metadata))
    if "choices" in rule:
        return "nonsense"
    integer = ("param" in metadata and metadata["param"].kind is int) or (isinstance(child, IntegerNode)
                                                                          or (isinstance(child, ListConfig)
                                                                              and child._metadata.element_type is int)
               or isinstance(child._value(), int))
    for name, past in (("min", -1), ("gt", 0), ("max", +1), ("lt", 0)):
        if name in rule:
            value = rule[name] + (past if integer else past * 0.5)
            return f"[{value},{value}]" if isinstance(child, ListConfig) else value
    if "length" in rule:
        return "[" + ",".join(["1"] * (rule["length"] + 1)) + "]"
    return None


def _composed(make_cfg, option):
    return make_cfg(*option, tiny=False)


@pytest.mark.parametrize("option", OPTIONS, ids=[" ".join(o) or "default" for o in OPTIONS])
def test_every_key_refuses_a_wrong_type_and_an_out_of_range_value_naming_it(make_cfg, option):
    cfg = _composed(make_cfg, option)
    assert problems(cfg) == []  # every shipped option passes the rules
    walked = set()
    for key, metadata, child in _leaves(cfg):
        wrong = _wrong_type(child, metadata)
        if wrong is not None:
            line = f"{key}={wrong}"
            with pytest.raises((ConfigCompositionException, DepthbenchError)) as e:  # Hydra's schema, or the rules
                check(_override(cfg, line))
            text = f"{e.value} {e.value.__cause__}"
            assert key in text or key.replace(".0.", "[0].") in text, (line, text)
        bad = _out_of_range(metadata, child)
        if bad is not None:
            with pytest.raises(DepthbenchError, match=rf"(^|\s){key.replace('.', '[.]')}="):
                check(_override(cfg, f"{key}={bad}"))
        walked.add(key)
    assert {"subset", "data.eval.crop", "schedule.phases.0.lr", "trainer.optimizer.betas", "model.net", "loss.fn",
            "data.source"} <= walked


@pytest.mark.parametrize("option", OPTIONS, ids=[" ".join(o) or "default" for o in OPTIONS])
def test_a_key_its_class_does_not_take_is_refused_naming_the_classs_parameters(make_cfg, option):
    cfg = _composed(make_cfg, option)
    for key in ("model.net", "loss.fn", "data.source"):
        params = ", ".join(spec(option_class(OmegaConf.select(cfg, key), key)))
        with pytest.raises(DepthbenchError, match=rf"{key}.bogus: \w+ takes no parameter bogus; it takes {params} "):
            check(_override(cfg, f"+{key}.bogus=1"))


def test_every_number_an_option_class_takes_declares_its_range():
    """The signature's counterpart of the schema test below: every model, loss and data option's class."""
    unbounded, seen = [], 0
    for group, node in (("model", "net"), ("loss", "fn"), ("data", "source")):
        for path in sorted(group_dir(group).glob("*.yaml")):
            target = OmegaConf.load(path)[node]._target_
            for name, p in spec(option_class(OmegaConf.create({"_target_": target}), target)).items():
                seen += p.kind in (int, float)
                if p.kind in (int, float) and not p.rule:
                    unbounded.append(f"{target}({name})")
    assert seen > 10 and unbounded == []


@pytest.mark.parametrize("option", OPTIONS, ids=[" ".join(o) or "default" for o in OPTIONS])
def test_every_node_of_every_option_is_typed(make_cfg, option):
    """A YAML option or key without a schema would escape the walk above: it is refused here instead."""
    cfg = _composed(make_cfg, option)
    for key, metadata, child in _leaves(cfg):
        if isinstance(child, DictConfig) and not metadata.get("open"):
            assert dataclasses.is_dataclass(OmegaConf.get_type(child)), f"{key} has no schema"
    for group in ("model", "loss", "data", "schedule", "trainer", "tracking", "report"):
        assert dataclasses.is_dataclass(OmegaConf.get_type(cfg[group])), f"{group} has no schema"


def _numbers(kind, seen=None):
    """Every int/float field (or list of them) of a schema dataclass and those it holds."""
    seen = seen if seen is not None else set()
    if kind in seen:
        return
    seen.add(kind)
    hints = typing.get_type_hints(kind)
    for f in dataclasses.fields(kind):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
        inner = typing.get_args(args[0]) or args
        if dataclasses.is_dataclass(inner[0]):
            yield from _numbers(inner[0], seen)
        elif inner[0] in (int, float):
            yield f"{kind.__name__}.{f.name}", f.metadata


def test_every_number_in_the_schema_declares_its_range():
    """So a new numeric key cannot arrive unchecked: the walk tries to break every declared range."""
    fields = [n for node in schema.SCHEMAS.values() for n in _numbers(node)]
    assert len(fields) > 25
    unbounded = [name for name, metadata in fields if not schema.bounds(metadata)]
    assert unbounded == []


def test_schema_choices_are_the_codes_own():
    from depthbench.data.preprocess import DEPTH_NORMS
    from depthbench.evaluation import CROPS, RESOLUTIONS

    meta = {f.name: f.metadata for f in dataclasses.fields(schema.Eval)}
    assert set(meta["crop"]["choices"]) == set(CROPS)
    assert set(meta["resolution"]["choices"]) == set(RESOLUTIONS)
    data = {f.name: f.metadata for f in dataclasses.fields(schema.Data)}
    assert set(data["depth_norm"]["choices"]) == set(DEPTH_NORMS)


@pytest.mark.parametrize("overrides,message", [
    (["data.min_depth=20"], "data.min_depth=20.0 is not below data.max_depth=10.0"),
    (["data.min_depth=10", "data.max_depth=10"], "data.min_depth=10.0 is not below data.max_depth=10.0"),
    (["schedule.snapshot_epochs=[1,3]"],
     r"schedule.snapshot_epochs=\[1,3\] has \[3\] past the schedule's last epoch 2"),
    (["subset=900", "schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:2}]"],
     "subset=900 but the synthetic train split has 795 images"),
    (["data.source.train_size=3"], "subset=4 but the synthetic train split has 3 images"),
    (["subset=1"], "batch_size=2 but the training subset has 1 images"),
    (["model=transfer", "model.net.valid_layer=6"], "model.net.valid_layer=6 but model.net.head_channels has 6"),
    (["trainer.snapshot_images=-1"], "trainer.snapshot_images=-1: must be ≥ 1"),
    (["data.max_depth=-1"], r"data.max_depth=-1.0: must be > 0 \(e.g. data.max_depth=10.0\)"),
    (["data.max_depth=inf"], "data.max_depth=inf: must be a finite number"),
])
def test_rules_between_keys_name_key_value_rule_and_a_fix(make_cfg, overrides, message):
    with pytest.raises(DepthbenchError, match=message) as e:
        check(make_cfg(*overrides))
    assert "e.g." in str(e.value) or "use " in str(e.value) or "choose " in str(e.value)


def test_cuda_without_a_gpu_is_refused_before_a_run(make_cfg):
    found = problems(make_cfg("trainer.device=cuda"))
    assert found == ([] if torch.cuda.is_available() else
                     ["trainer.device=cuda but torch sees no CUDA GPU: use trainer.device=cpu or auto."])


def test_all_of_a_configs_problems_are_named_at_once(make_cfg):
    """All of one pass's: the schema's keys first (refused without importing torch), then the option classes' keys."""
    bad_classes = ("loss=silog", "loss.fn.lam=2", "model.net.width=0", "data.source.seed=-1")
    found = problems(make_cfg("trainer.eval_batch_size=0", "data.eval.crop=kitti", *bad_classes))
    assert [p.split("=")[0] for p in found] == ["data.eval.crop", "trainer.eval_batch_size"]
    found = problems(make_cfg(*bad_classes))
    assert [p.split("=")[0] for p in found] == ["data.source.seed", "model.net.width", "loss.fn.lam"]


def test_a_bad_schema_key_is_refused_without_importing_torch(make_cfg):
    import subprocess
    import sys

    code = ("import sys; from depthbench.config import compose_config; from depthbench.config.rules import problems; "
            "assert problems(compose_config(['data.max_depth=-1'])); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr[-2000:]


def test_a_bad_value_creates_no_store_and_no_run(make_cfg, tmp_path):
    cfg = make_cfg("data.max_depth=-1", store=False)
    with pytest.raises(DepthbenchError, match="data.max_depth=-1.0"):
        run(cfg)
    assert not (tmp_path / "mlflow.db").exists()


def test_the_command_line_refuses_in_seconds_before_any_store(tmp_path, frame_cache):
    tic = time.perf_counter()
    out = depthbench(tmp_path, *TINY, "data.max_depth=-1", cache=frame_cache)
    seconds = time.perf_counter() - tic
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "data.max_depth=-1.0: must be > 0 (e.g. data.max_depth=10.0)." in text
    assert "Traceback" not in text and not (tmp_path / "mlflow.db").exists()
    assert seconds < 10
    out = depthbench(tmp_path, *TINY, "trainer.seed=abc", cache=frame_cache)  # Hydra's own message names the key
    assert out.returncode == 1 and "full_key: trainer.seed" in out.stderr and "converted to Integer" in out.stderr


def test_a_class_key_out_of_range_or_unknown_is_refused_by_the_command_line_before_any_store(tmp_path, frame_cache):
    out = depthbench(tmp_path, *TINY, "loss.fn.eps=-1", "+model.net.bogus=1", cache=frame_cache)
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "Traceback" not in text and not (tmp_path / "mlflow.db").exists()
    assert "loss.fn.eps=-1: must be > 0 (e.g. loss.fn.eps=1e-12)." in text
    assert ("model.net.bogus: PureCNN takes no parameter bogus; it takes stem_channels, width, mix_channels, "
            "dilations (remove it: ~model.net.bogus).") in text


def test_a_class_key_its_yaml_sets_is_overridden_in_range_and_trains(make_cfg):
    cfg = make_cfg("loss.fn.eps=1e-10", "trainer.precision=fp32", "model.channels_last=false")
    run(cfg)
    r = _only_run(cfg)
    assert r.info.status == "FINISHED" and float(r.data.params["loss.fn.eps"]) == 1e-10


def test_a_sweep_with_bad_jobs_starts_nothing_and_names_each(tmp_path, frame_cache):
    out = depthbench(tmp_path, "-m", *TINY, "subset=1,4", "trainer.seed=0,abc", cache=frame_cache)
    text = out.stdout + out.stderr
    assert out.returncode == 2, text[-2000:]
    assert "3 of the sweep's 4 jobs cannot run, so none was started and no run was created" in text
    assert "job 0 (" in text and "batch_size=2 but the training subset has 1 images" in text
    assert "job 1 (" in text and "job 3 (" in text and "full_key: trainer.seed" in text
    assert "job 2 (" not in text  # subset=4 trainer.seed=0 is fine
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "multirun").exists()


def _only_run(cfg):
    client = MlflowClient(resolve_uri(cfg.tracking))
    (r,) = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    return r


def test_a_test_split_with_no_valid_pixel_fails_the_run(make_cfg):
    cfg = make_cfg("data.min_depth=50", "data.max_depth=60")  # in range, but no room is 50 m deep
    with pytest.raises(DepthbenchError, match="no ground-truth pixel of the 3 test images lies between"):
        run(cfg)
    r = _only_run(cfg)
    assert r.info.status == "FAILED" and "nothing can be measured" in r.data.tags["error"]
    assert not any(k.startswith("test") for k in r.data.metrics)


def test_a_training_batch_with_no_valid_pixel_fails_the_run(make_cfg, monkeypatch):
    import depthbench.runner as runner

    real = runner.load_splits

    def holes_in_image_0(*args):
        source, train, test = real(*args)
        train.raw = train.raw.clone()
        train.raw[0] = 0  # a frame the Kinect saw nothing of
        return source, train, test

    monkeypatch.setattr(runner, "load_splits", holes_in_image_0)
    cfg = make_cfg("schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:1}]")
    with pytest.raises(DepthbenchError,
                       match=r"the training batch at step \d+ .* has no valid data.train_depth=raw pixel"):
        run(cfg)
    r = _only_run(cfg)
    assert r.info.status == "FAILED" and "its loss measures nothing" in r.data.tags["error"]
    assert all(math.isfinite(v) for v in r.data.metrics.values())
