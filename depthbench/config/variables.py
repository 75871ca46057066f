"""The environment variables the YAML groups read as defaults of typed keys (``${depthbench.env:VAR,default}``, e.g.
MLflow's ``MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL`` for ``tracking.system_metrics_interval``), refused in one
paragraph when they hold a value of the wrong type."""
from __future__ import annotations

import os

from hydra.errors import CompactHydraException
from omegaconf import OmegaConf
from omegaconf.errors import InterpolationResolutionError, ValidationError
from omegaconf.nodes import BooleanNode, FloatNode

from depthbench.errors import DepthbenchError

__all__ = ["VariableError", "env"]


class VariableError(DepthbenchError, InterpolationResolutionError, CompactHydraException):
    """A variable ``${depthbench.env:VAR,default}`` reads that holds a value of the wrong type. Raised while the
    config resolves, it passes OmegaConf as an interpolation error of its own and Hydra prints it as one paragraph,
    where the config is only shown too (``--cfg job --resolve``, which no job or rule sees)."""


def _readers(tree, var: str, prefix: str = "") -> list[str]:
    """The keys of ``tree`` (a config as written, unresolved) whose value reads ``$var`` through ``depthbench.env``."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    found = []
    for k, v in items:
        if isinstance(v, (dict, list)):
            found += _readers(v, var, f"{prefix}{k}.")
        elif isinstance(v, str) and f"depthbench.env:{var}," in v.replace(" ", ""):
            found.append(f"{prefix}{k}")
    return found


def env(var: str, default, *, _root_) -> str | int | float | bool:
    """``$VAR`` when set and not empty (an empty variable is unset), else ``default``; a set variable must read as the
    default's type (a number, or true/false), and its typed key then converts it as it would the command line's text."""
    value = os.environ.get(var)
    if not value:
        return default
    kind = bool if isinstance(default, bool) else float if isinstance(default, (int, float)) else None
    try:
        if kind is bool:
            BooleanNode(value)
        elif kind is float:
            FloatNode(value)
    except ValidationError:
        keys = " and ".join(_readers(OmegaConf.to_container(_root_, resolve=False), var)) or "a key"
        what, shown = ("true or false", str(default).lower()) if kind is bool else ("a number", default)
        raise VariableError(
            f"${var}={value!r} is not {what}, and {keys} takes its value from it: set it to {what} (e.g. {shown}) or "
            f"unset it: its default is {shown}; or give {keys.split(' and ')[0]}=… on the command line, which wins "
            f"over the variable.") from None
    return value
