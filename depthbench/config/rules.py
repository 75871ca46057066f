"""Every check on a composed config, in one place: ``check(cfg)`` runs before any store or run is created.

Hydra has already refused wrong types and unknown keys of the shared keys (``depthbench.config.schema``).
Here come the ranges the schema's fields declare (``min``/``gt``/``max``/``lt``, ``choices``, ``length``),
the keys of ``model.net``, ``loss.fn`` and ``data.source`` against the signature of the class their
``_target_`` names (its types and ranges: ``depthbench.config.ranges``; its own rules between keys: that class's
``config_problems``), and the rules between keys of different groups. Each problem is one sentence naming the key, the
value, the rule and a value that works; all of a config's problems are reported together.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import math
import operator

from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import InterpolationValidationError

from depthbench.config_roots import group_dir
from depthbench.errors import DepthbenchError
from depthbench.metric_names import final_metric_problem
from depthbench.config.ranges import spec
from depthbench.config.schema import bounds
from depthbench.config.variables import VariableError

__all__ = ["check", "problems", "kwarg_bounds", "option_class", "node_problems"]

BOUNDS = (("min", "≥", operator.ge), ("gt", ">", operator.gt), ("max", "≤", operator.le), ("lt", "<", operator.lt))
# a value that works, for fields whose bound alone would make a poor example
EXAMPLES = {"data.min_depth": 1e-3, "data.max_depth": 10.0, "lr": 1e-3, "eps": 1e-6, "input_size": [228, 304],
            "output_size": [55, 74], "frame_size": [480, 640], "betas": [0.9, 0.999], "dilations": [4, 8, 16],
            "head_channels": [256, 256, 144, 144, 48, 48]}


def check(cfg: DictConfig) -> None:
    """Raises one DepthbenchError listing every problem of ``cfg``; returns quietly when there is none."""
    found = problems(cfg)
    if found:
        raise DepthbenchError(" ".join(found))


def problems(cfg: DictConfig) -> list[str]:
    """Three passes, each only when the one before found nothing: the schema's keys (no torch imported, so a bad
    value there is refused in about two seconds), the option classes' keys (importing their modules imports torch),
    then the rules between keys, which assume each key is in its own range."""
    out = _fields(cfg, "")
    if out:
        return out
    out = [p for key, node in _option_nodes(cfg) for p in _signature(node, key)]
    if out:
        return out
    for rule in (_depth_range, _phases, _snapshots, _subset, _option_rules, _optimizer, _device,
                 _search_metric, _search_pruner, _heartbeat):
        out += rule(cfg)
    return out


# -- each key in its declared range -------------------------------------------------------------------
def _fields(node: DictConfig, prefix: str) -> list[str]:
    """The ranges of every field of every typed node under ``node`` (a structured config)."""
    out = []
    kind = OmegaConf.get_type(node)
    if not dataclasses.is_dataclass(kind):
        return out
    for f in dataclasses.fields(kind):
        key = f"{prefix}{f.name}"
        if OmegaConf.is_missing(node, f.name):
            out.append(f"{key} has no value: set it (e.g. {key}=… on the command line, or in its YAML option).")
            continue
        try:
            value = node[f.name]
        except VariableError as e:  # ${depthbench.env:VAR,default} whose variable holds a wrong type
            out.append(str(e).splitlines()[0])  # without OmegaConf's full_key lines
            continue
        except InterpolationValidationError as e:  # e.g. a user's own ${oc.env:VAR} on a typed key
            out.append(f"{key} cannot be read ({' '.join(str(e).split())}): give it a value of its type on the command "
                       f"line.")
            continue
        if f.metadata.get("open"):  # keyword arguments of a class: typed by its signature, or checked by a rule
            continue
        if isinstance(value, DictConfig):
            out += _fields(value, key + ".")
        elif isinstance(value, ListConfig) and any(isinstance(item, DictConfig) for item in value):
            for i, item in enumerate(value):
                out += _fields(item, f"{key}.{i}.")
        else:
            out += _range(key, value, bounds(f.metadata))
    return out


def _range(key: str, value, rule: dict, example=None) -> list[str]:
    """What is wrong with ``value`` (a number, a name or a list of them) under ``rule``, as sentences."""
    example = _example(key, rule) if example is None else example
    if isinstance(value, (ListConfig, list, tuple)):
        example = _show(example if isinstance(example, (list, tuple)) else [example])
        if "length" in rule and len(value) != rule["length"]:
            return [f"{key}={_show(value)} has {len(value)} values: give {rule['length']} (e.g. {key}={example})."]
        problem = next(filter(None, (_in_range(item, rule) for item in value)), None)
        return [] if problem is None else [f"{key}={_show(value)}: each value {problem} (e.g. {key}={example})."]
    problem = _in_range(value, rule)
    return [] if problem is None else [f"{key}={value!r}: {problem} (e.g. {key}={_show(example)})."]


HYDRA_KEYS = ("_target_", "_partial_", "_recursive_", "_convert_", "_args_")  # instantiate's, not the class's


def option_class(node, key: str):
    """The class ``node._target_`` names, or a DepthbenchError naming ``key`` and the fix."""
    target = node.get("_target_") if isinstance(node, DictConfig) else None
    if not isinstance(target, str):
        raise DepthbenchError(f"{key}={_show(node)} names no class: give {key}._target_ (e.g. the one in its YAML "
                              f"option under conf/).")
    module, _, name = target.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except Exception as e:  # ImportError, AttributeError, a module failing on import: all say "cannot be found"
        raise DepthbenchError(f"{key}._target_={target} cannot be imported ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}): name a class importable here (check its "
                              f"spelling, and that its package is installed or on PYTHONPATH).") from None


@functools.lru_cache(maxsize=None)
def shipped_values(key: str, target: str) -> dict:
    """The values the shipped option of ``key``'s group that builds ``target`` sets (``conf/<group>/*.yaml``), without
    its interpolations: the one place each value is written, so the examples of a refusal quote them."""
    for path in sorted(group_dir(key.split(".")[0]).glob("*.yaml")):
        node = OmegaConf.load(path).get(key.split(".", 1)[-1])
        if isinstance(node, DictConfig) and node.get("_target_") == target:
            return {k: OmegaConf.to_container(node)[k] for k in node if k not in HYDRA_KEYS
                    and not OmegaConf.is_interpolation(node, k)}
    return {}


def _signature(node, key: str) -> list[str]:
    """``node``'s keys as keyword arguments of its ``_target_``: each one it takes, of its type, in its range."""
    try:
        cls = option_class(node, key)
    except DepthbenchError as e:
        return [str(e)]
    params, given, out = spec(cls), {k: v for k, v in node.items() if k not in HYDRA_KEYS}, []
    name = getattr(cls, "__name__", str(cls))
    shipped = shipped_values(key, str(node.get("_target_")))
    for k in given:
        if k not in params:
            out.append(f"{key}.{k}: {name} takes no parameter {k}; it takes {', '.join(params) or 'none'} "
                       f"(remove it: ~{key}.{k}).")
    for k, p in params.items():
        rule = p.rule
        default = shipped.get(k, None if p.required else p.default)
        ok_default = default is not None and not p.wrong_type(list(default) if isinstance(default, tuple) else default)
        example = (default if ok_default and not _range(k, default, rule) else "null" if p.optional
                   else f"<{k}>" if p.kind is str and not rule else _example(f"{key}.{k}", rule))
        if k not in given:
            if p.required:
                out.append(f"{key}.{k} has no value: {name} needs it (e.g. +{key}.{k}={_show(example)}).")
            continue
        value = given[k]
        plain = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value
        if p.wrong_type(plain):
            out.append(f"{key}.{k}={_show(value)}: {name} takes {p.describe()} (e.g. {key}.{k}={_show(example)}).")
        else:
            out += _range(f"{key}.{k}", value, rule, example)
    return out


def _option_nodes(node, prefix: str = ""):
    """(key, node) of every class node the schema types by its signature (model.net, loss.fn, data.source)."""
    kind = OmegaConf.get_type(node)
    for f in dataclasses.fields(kind) if dataclasses.is_dataclass(kind) else ():
        child = node.get(f.name)
        if f.metadata.get("signature"):
            yield prefix + f.name, child
        elif isinstance(child, DictConfig):
            yield from _option_nodes(child, f"{prefix}{f.name}.")


def _option_rules(cfg) -> list[str]:
    return [p for key, node in _option_nodes(cfg) for p in _class_rules(node, key)]


def _class_rules(node, key: str) -> list[str]:
    """The class's own rules between its keys: ``config_problems(kwargs, key)`` beside the class, given its keyword
    arguments (the node's values over the signature's defaults)."""
    cls = option_class(node, key)
    if not hasattr(cls, "config_problems"):
        return []
    defaults = {k: p.default for k, p in spec(cls).items() if not p.required}
    given = OmegaConf.to_container(node, resolve=True)
    return cls.config_problems({**defaults, **{k: v for k, v in given.items() if k not in HYDRA_KEYS}}, key)


def node_problems(node: DictConfig, key: str) -> list[str]:
    """One class node checked as a job's ``model.net`` is: its keys against the signature, then the class's own
    rules. It imports the module ``_target_`` names, so a node read from a file is held to ``models.options`` first."""
    return _signature(node, key) or _class_rules(node, key)


def _in_range(value, rule: dict) -> str | None:
    """What is wrong with ``value`` under ``rule``, as a clause, or None."""
    if value is None:  # Optional fields: null means "not set" (threads, test_limit, checkpoint_dir)
        return None
    if "choices" in rule:
        return None if value in rule["choices"] else f"choose one of {', '.join(rule['choices'])}"
    if isinstance(value, float) and not math.isfinite(value):
        return "must be a finite number"
    limits = [(sign, ok, rule[name]) for name, sign, ok in BOUNDS if name in rule]
    if all(ok(value, limit) for _, ok, limit in limits):
        return None
    return "must be " + " and ".join(f"{sign} {limit}" for sign, _, limit in limits)


def _example(key: str, rule: dict):
    leaf = key.rsplit(".", 1)[-1]
    for name in (key, leaf):
        if name in EXAMPLES:
            return EXAMPLES[name]
    if "choices" in rule:
        return rule["choices"][0]
    value = rule.get("min", rule.get("gt", 0) + 1)
    return [value] * rule["length"] if "length" in rule else value


def _show(value) -> str:
    """A value as it is typed on the command line."""
    if isinstance(value, (ListConfig, list, tuple)):
        return "[" + ",".join(_show(v) for v in value) + "]"
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


# -- rules between keys -------------------------------------------------------------------------------
def _depth_range(cfg) -> list[str]:
    lo, hi = cfg.data.min_depth, cfg.data.max_depth
    if lo < hi:
        return []
    return [f"data.min_depth={lo} is not below data.max_depth={hi}: valid ground truth lies between them, so set "
            f"min_depth < max_depth (e.g. data.min_depth=0.001 data.max_depth=10.0)."]


def _phases(cfg) -> list[str]:
    """Contiguous from epoch 0, each ending after it starts, each batch no larger than the subset."""
    name, phases, subset = cfg.schedule.name, cfg.schedule.phases, cfg.subset
    if not phases:
        return [f"schedule={name} has no phases: give schedule.phases a list of {{start, end, lr, batch_size}} "
                f"(e.g. schedule.phases=[{{start:0,end:250,lr:1e-3,batch_size:4}}])."]
    out, expected = [], 0
    for i, p in enumerate(phases):
        where = f"schedule.phases.{i} of schedule={name}"
        if p.start != expected:
            out.append(f"{where} starts at epoch {p.start} but the previous phase ends at {expected}: phases must be "
                       f"contiguous from epoch 0 (set start: {expected}).")
        if p.end <= p.start:
            out.append(f"{where} ends at {p.end}, not after its start {p.start}: set end > start "
                       f"(e.g. end: {p.start + 1}).")
        if p.batch_size > subset:
            out.append(f"{where} has batch_size={p.batch_size} but the training subset has {subset} images: use a "
                       f"batch between 1 and {subset}, a larger subset (subset=32), or a schedule with smaller "
                       f"batches (schedule=constant).")
        expected = p.end
    return out


def _snapshots(cfg) -> list[str]:
    if not cfg.schedule.phases:
        return []
    total = cfg.schedule.phases[-1].end
    past = [e for e in cfg.schedule.snapshot_epochs if e > total]
    if not past:
        return []
    within = [e for e in cfg.schedule.snapshot_epochs if e <= total] or [total]
    return [f"schedule.snapshot_epochs={_show(cfg.schedule.snapshot_epochs)} has {_show(past)} past the schedule's "
            f"last epoch {total}, where no snapshot is ever taken: keep them between 1 and {total} "
            f"(e.g. schedule.snapshot_epochs={_show(within)})."]


def _subset(cfg) -> list[str]:
    """subset ≤ the train split, when the split's size is known without reading the data (else the run checks it)."""
    try:
        pool = instantiate(cfg.data.source).size("train")
    except DepthbenchError:  # a missing data file: the run reports it, FAILED, with where to get it
        return []
    except InstantiationException as e:
        return [f"data.source._target_={cfg.data.source._target_} cannot be built ({str(e).splitlines()[0]}): "
                f"choose a data option instead (e.g. data=synthetic)."]
    if cfg.subset <= pool:
        return []
    return [f"subset={cfg.subset} but the {cfg.data.name} train split has {pool} images: choose a subset between "
            f"1 and {pool} (e.g. subset={min(32, pool)}), or a larger train split."]


def kwarg_bounds(name: str) -> dict:
    """The range of an optimizer keyword argument: betas are two decay rates, every other number is ≥ 0."""
    return {"min": 0, "lt": 1, "length": 2} if name == "betas" else {"min": 0}


def _optimizer(cfg) -> list[str]:
    """``trainer.optimizer``: a class called with the parameters and each phase's lr, its other arguments numbers."""
    opt, out = cfg.trainer.optimizer, []
    if not isinstance(opt.get("_target_"), str):
        out.append(f"trainer.optimizer._target_={opt.get('_target_')!r}: name an optimizer class "
                   f"(e.g. trainer.optimizer._target_=torch.optim.Adam).")
    if opt.get("_partial_") is not True:
        out.append(f"trainer.optimizer._partial_={opt.get('_partial_')!r}: must be true, the harness passes the "
                   f"parameters and each phase's lr (e.g. trainer.optimizer._partial_=true).")
    for name, value in opt.items():
        key, rule = f"trainer.optimizer.{name}", kwarg_bounds(name)
        values = list(value) if isinstance(value, ListConfig) else [value]
        if name in ("_target_", "_partial_") or value is None or isinstance(value, bool):
            continue  # flags (amsgrad, nesterov) and unset arguments (foreach: null) take any value
        if name == "lr":
            out.append(f"{key}={value}: the schedule's phases set the learning rate; remove it (~{key}) and set "
                       f"schedule.phases' lr instead.")
        elif not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            out.append(f"{key}={_show(value)}: an optimizer argument is a number, a list of numbers, true/false or "
                       f"null (e.g. {key}={_show(_example(key, rule))}).")
        elif isinstance(value, ListConfig) and len(values) != rule.get("length", len(values)):
            out.append(f"{key}={_show(value)} has {len(values)} values: give {rule['length']} "
                       f"(e.g. {key}={_show(_example(key, rule))}).")
        elif (problem := next(filter(None, (_in_range(v, rule) for v in values)), None)) is not None:
            out.append(f"{key}={_show(value)}: {'each value ' if len(values) > 1 else ''}{problem} "
                       f"(e.g. {key}={_show(_example(key, rule))}).")
    return out


def _device(cfg) -> list[str]:
    if cfg.trainer.device != "cuda":
        return []
    import torch  # here, not at the top: a config without cuda is checked without loading torch

    if torch.cuda.is_available():
        return []
    return ["trainer.device=cuda but torch sees no CUDA GPU: use trainer.device=cpu or auto."]


def _heartbeat(cfg) -> list[str]:
    """A limit within a few heartbeats would end live runs of other hosts after one late or missed beat."""
    t = cfg.tracking
    if t.stale_after >= 3 * t.heartbeat_interval:
        return []
    return [f"tracking.stale_after={t.stale_after} is under 3 heartbeats (tracking.heartbeat_interval="
            f"{t.heartbeat_interval}): a live run on another host would be ended as stale after a missed beat; set "
            f"tracking.stale_after={max(900, 3 * t.heartbeat_interval):g} or more."]


def _search_metric(cfg) -> list[str]:
    """The metric a search's jobs return must be one the run logs at its end (else every trial would fail)."""
    found = final_metric_problem(cfg.search.metric, "search.metric")
    return [found] if found else []


def _search_pruner(cfg) -> list[str]:
    """``search.pruner``: null, or an ``optuna.pruners`` class and its arguments (numbers ≥ 0, flags, null), named
    before a search starts rather than by every trial failing to build it."""
    pruner = cfg.search.get("pruner")
    if pruner is None:
        return []
    example = "search.pruner='{_target_:optuna.pruners.MedianPruner,n_startup_trials:5,n_warmup_steps:10}'"
    if not isinstance(pruner, DictConfig):
        return [f"search.pruner={_show(pruner)}: not an Optuna pruner. Give null (no pruning) or one of optuna.pruners "
                f"with its arguments, e.g. {example}."]
    out = []
    if not str(pruner.get("_target_")).startswith("optuna.pruners."):
        out.append(f"search.pruner._target_={_show(pruner.get('_target_'))}: name a class of optuna.pruners, e.g. "
                   f"{example}.")
    for name, value in pruner.items():
        key = f"search.pruner.{name}"
        if name == "_target_" or value is None or isinstance(value, bool):
            continue
        if not isinstance(value, (int, float)):
            out.append(f"{key}={_show(value)}: a pruner argument is a number, true/false or null (e.g. {key}=5).")
        elif (problem := _in_range(value, {"min": 0})) is not None:
            out.append(f"{key}={_show(value)}: {problem} (e.g. {key}=5).")
    return out
