"""MLflow's fluent run (``mlflow.start_run`` and ``mlflow.log_metric``), as a tutorial's training loop logs.
depthbench's own runs never use it (a failed job would leak its active run into the next job of a sweep): only the
benchmark's textbook loop does, to measure what that way of logging costs."""
from __future__ import annotations

from contextlib import contextmanager

import mlflow

from depthbench.tracking.store import global_uri

__all__ = ["fluent_run"]


@contextmanager
def fluent_run(uri: str, experiment: str):
    """A fluent run in ``experiment`` of the store ``uri``; yields ``mlflow.log_metric`` itself, so what the loop times
    is MLflow's own call."""
    with global_uri(uri):
        mlflow.set_experiment(experiment)
        with mlflow.start_run():
            yield mlflow.log_metric
