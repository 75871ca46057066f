"""The networks a file may name, and the check a network read back from a file passes before anything is built.

``hydra.utils.instantiate`` calls whatever ``_target_`` names, with ``_args_`` and nested ``_target_`` nodes built
first, and a file that ``torch.load(weights_only=True)`` reads holds exactly the dicts and strings that say
``_target_: torch.load`` (of another file, ``weights_only: false``) or ``_target_: builtins.open``. So a network a
file names (a weights file's saved config, a run's config) is one of the classes the ``model`` config group's options
build (``net._target_`` of ``conf/model/*.yaml``: the list is those files, not a copy of them), with its keyword
arguments as plain values checked as a job's are; anything else is refused before any module is imported.
"""
from __future__ import annotations

import re
from functools import cache

from omegaconf import DictConfig, OmegaConf

from depthbench.config.rules import node_problems
from depthbench.config_roots import group_dir
from depthbench.errors import DepthbenchError

__all__ = ["model_classes", "saved_net"]

HYDRA_KEY = re.compile(r"_.*_")  # instantiate's own keys (_target_, _args_, _partial_, _recursive_, _convert_, ...)
PLAIN = (str, int, float, bool, type(None))


@cache
def model_classes() -> dict[str, str]:
    """``net._target_`` → option name of each model option depthbench ships (``model=<name>``)."""
    found = {}
    for path in sorted(group_dir("model").glob("*.yaml")):
        target = OmegaConf.select(OmegaConf.load(path), "net._target_")
        if isinstance(target, str):
            found[target] = path.stem
    return found


def _not_plain(value, key: str) -> list[str]:
    """What in ``value`` (at ``key``) is more than a keyword argument's data: Hydra's keys, interpolations, objects."""
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in (
            [f"{key} has the key {k!r}, not a name"] if not isinstance(k, str)
            else [f"{key}.{k} is a key of Hydra's instantiate, not a keyword argument"] if HYDRA_KEY.fullmatch(k)
            else _not_plain(v, f"{key}.{k}"))]
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in _not_plain(v, f"{key}.{i}")]
    if not isinstance(value, PLAIN):
        return [f"{key} holds a {type(value).__name__}, not a plain value"]
    if isinstance(value, str) and "${" in value:  # a config depthbench saves is resolved: no interpolation is left
        return [f"{key}={value!r} is an interpolation, which OmegaConf would resolve"]
    return []


def _problems(net) -> list[str]:
    if not isinstance(net, dict):
        return [f"model.net is {type(net).__name__} {str(net)[:80]!r}, not a class and its keyword arguments"]
    target = net.get("_target_")
    if target not in model_classes():
        return [f"model.net._target_={str(target)[:120]!r} is not one of depthbench's models"]
    found = _not_plain({k: v for k, v in net.items() if k != "_target_"}, "model.net")
    if found:
        return found
    return node_problems(OmegaConf.create(net), "model.net")


def saved_net(net, where: str) -> DictConfig:
    """``net``, ``model.net`` as a file holds it, as a node ``runner.build`` may instantiate; else a DepthbenchError
    naming ``where`` (the file), what it names and what a file may name. Nothing is imported, built or called first
    but the option's own class's module (depthbench's) and its signature."""
    found = _problems(net)
    if not found:
        return OmegaConf.create(net)
    accepted = ", ".join(f"model={name}: {target}" for target, name in model_classes().items())
    raise DepthbenchError(
        f"{where} names a network depthbench does not build: {'; '.join(p.rstrip('.') for p in found)}. A file names "
        f"its network only as the class of one of depthbench's model options ({accepted}) with that class's keyword "
        f"arguments as plain values (no other _target_, no _args_, _partial_ or _recursive_, no ${{...}}); nothing "
        f"was built from it or run. Evaluate a checkpoints/final.pt that a depthbench run wrote (docs/evaluate.md).")
