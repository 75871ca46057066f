"""The final metrics' names and which way each is better, without torch (config resolvers and rules need them)."""
from __future__ import annotations

__all__ = ["METRICS", "METRIC_NAMES", "FINAL_PREFIXES", "higher_is_better", "direction", "final_metric_problem"]

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "delta1", "delta2", "delta3", "silog")
METRIC_NAMES = {"abs_rel": "Abs Rel", "sq_rel": "Sq Rel", "rmse": "RMSE", "rmse_log": "RMSE log", "log10": "log10",
                "delta1": "δ1", "delta2": "δ2", "delta3": "δ3", "silog": "SILog"}  # as papers print them
FINAL_PREFIXES = ("test_norm", "test_m")  # a run's final test metrics: normalised units and metres
HIGHER_IS_BETTER = ("delta1", "delta2", "delta3")  # every other metric is an error


def higher_is_better(key: str) -> bool:
    """``test_norm/delta1`` → True, ``test_m/abs_rel`` → False."""
    return key.rsplit("/", 1)[-1] in HIGHER_IS_BETTER


def direction(key: str) -> str:
    """Optuna's word for it (``${depthbench.direction:${search.metric}}`` in a search study)."""
    return "maximize" if higher_is_better(key) else "minimize"


def final_metric_problem(key: str, where: str) -> str | None:
    """A sentence when ``key`` is not a final metric every run logs, else None."""
    prefix, _, name = str(key).partition("/")
    if prefix in FINAL_PREFIXES and name in METRICS:
        return None
    return (f"{where}={key} is not a final metric a run logs: use "
            f"{' or '.join(p + '/<metric>' for p in FINAL_PREFIXES)} with <metric> one of {', '.join(METRICS)} (e.g. "
            f"{where}=test_norm/abs_rel).")
