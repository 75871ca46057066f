"""Registering a report's best run: a new version of a registered model, with the alias ``best`` moved to it.

The candidates are the report's own ``runs.csv`` (every selected run with its status and final metrics),
so the version registered is the one the report ranks; the write itself is ``tracking.register_model``.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from depthbench import tracking
from depthbench.errors import DepthbenchError
from depthbench.metric_names import higher_is_better
from depthbench.report.published import training_runs

__all__ = ["register_best", "DEFAULT_METRIC"]

DEFAULT_METRIC = "test_norm/abs_rel"


def register_best(uri: str, report: Path, name: str, metric: str = DEFAULT_METRIC) -> tuple[str, int]:
    """Registers the best FINISHED training run of the report at ``report`` (its README.md) by ``metric`` as a new
    version of ``name``, alias ``best``; returns (run id, version)."""
    runs = pd.read_csv(Path(report).parent / "runs.csv", index_col="run_id")
    column = f"metric.{metric}"
    if column not in runs:
        known = sorted(c.removeprefix("metric.") for c in runs if c.startswith("metric.test"))
        raise DepthbenchError(f"--register-metric {metric}: the runs have no such metric; choose one of "
                              f"{', '.join(known) or 'the test_norm/* or test_m/* metrics'}.")
    # a training run's model only: an evaluation logs the same test metrics but no model (a folder has none at all)
    complete = runs[(runs["status"] == "FINISHED") & runs[column].notna() & training_runs(runs)]
    if complete.empty:
        raise DepthbenchError(f"no FINISHED training run with {metric} in the selection, so nothing to register as "
                              f"{name!r}: "
                              f"select runs that finished (the report lists the others under failed runs).")
    higher = higher_is_better(metric)
    best = complete[column].idxmax() if higher else complete[column].idxmin()
    row = complete.loc[best]
    precision = row["precision"]
    if isinstance(row.get("precision_chosen"), str) and row["precision_chosen"] != precision:  # what auto chose
        precision = f"{row['precision_chosen']} (trainer.precision={row['precision']} chose it)"
    description = (
        f"{row['name']} (run {best}): the best of {len(complete)} finished run(s) by {metric} = {row[column]:.4f} "
        f"({'higher' if higher else 'lower'} is better). Configuration: model {row['model']}, loss {row['loss']}, "
        f"schedule {row['schedule']}, subset {row['subset']}, seed {row['seed']}, precision {precision}. "
        f"Data: {row['data_source']}{' (synthetic rooms, not NYU)' if row['data_source'] == 'synthetic' else ''}. "
        f"Stems: {row['backbone_weights']}"
        f"{' (not ImageNet-pretrained)' if row['backbone_weights'] == 'random' else ''}. "
        f"Depth units: {row['depth_norm']}. Report: {Path(report).resolve()}.")
    return best, tracking.register_model(uri, best, name, description)
