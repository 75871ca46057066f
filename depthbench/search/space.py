"""A search space written in Hydra's sweep syntax, as Optuna distributions.

``hydra.sweeper.params`` (then the command line, which overrides it per key) holds one override per key:
``interval(a, b)`` (uniform, float), ``tag(log, interval(a, b))`` (log-uniform),
``choice(x, y, ...)``, ``range(start, stop[, step])`` (Hydra's: stop excluded) or a plain value (fixed, not searched).
One parser for the sweeper that asks, the report that reads the runs back and the test that draws a study's trials.
"""
from __future__ import annotations

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, Override, RangeSweep, Transformer
from hydra.errors import HydraException
from omegaconf import DictConfig

from depthbench.errors import DepthbenchError

__all__ = ["read", "job_overrides", "sweep_lines", "check_sweep"]


def _distribution(o: Override):
    import optuna.distributions as d

    value = o.value()
    if isinstance(value, ChoiceSweep):
        return d.CategoricalDistribution(list(o.sweep_iterator(transformer=Transformer.encode)))
    if isinstance(value, RangeSweep):
        values = list(o.sweep_iterator())
        if value.shuffle or not values:
            return d.CategoricalDistribution(values)
        if all(isinstance(v, int) for v in (value.start, value.stop, value.step)):
            return d.IntDistribution(values[0], values[-1], step=int(value.step))
        return d.FloatDistribution(values[0], values[-1], step=value.step)
    if isinstance(value, IntervalSweep):
        log = "log" in value.tags
        if isinstance(value.start, int) and isinstance(value.end, int):
            return d.IntDistribution(value.start, value.end, log=log)
        return d.FloatDistribution(value.start, value.end, log=log)
    raise DepthbenchError(f"{o.input_line}: a search can only draw interval(...), tag(log, interval(...)), choice(...) "
                          f"or range(...); write one of those, or a plain value to fix the key.")


def read(lines: list[str]) -> tuple[dict, dict[str, str]]:
    """(Optuna distributions of the searched keys, the fixed overrides as text), a later line overriding an earlier
    one per key: the sweeper's params first, then the command line."""
    searched, fixed = {}, {}
    for o in OverridesParser.create().parse_overrides(lines):
        key = o.get_key_element()
        searched.pop(key, None)
        fixed.pop(key, None)
        if o.is_sweep_override():
            searched[key] = _distribution(o)
        else:
            fixed[key] = o.get_value_element_as_str()
    return searched, fixed


def job_overrides(params: dict, fixed: dict[str, str]) -> list[str]:
    """A trial's overrides as a job gets them: its drawn values, then the fixed ones (the run's ``overrides`` tag)."""
    return [*(f"{k}={v}" for k, v in params.items()), *(f"{k}={v}" for k, v in fixed.items())]


def sweep_lines(config: DictConfig) -> list[str]:
    """A search's space as its sweeper reads it: ``hydra.sweeper.params``, then the command line (per key)."""
    return [*(f"{k}={v}" for k, v in (config.hydra.sweeper.get("params") or {}).items()), *config.hydra.overrides.task]


def check_sweep(config: DictConfig) -> None:
    """A search's jobs are drawn as it runs (the rules check each as it starts); its space must parse before."""
    try:
        read(sweep_lines(config))
    except HydraException as e:
        raise DepthbenchError(f"the search space (hydra.sweeper.params, then the command line) does not parse: {e}. "
                              f"Write each searched key as interval(a, b), tag(log, interval(a, b)), choice(x, y, ...) "
                              f"or range(a, b).") from None
