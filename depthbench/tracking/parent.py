"""A sweep's parent run: made in the launching process (``create_run``: no fluent run to leak), its id handed to each
job by ``PARENT_ENV``, its children listed and it ended by the sweep callback (``depthbench.sweep.callback``)."""
from __future__ import annotations

import os
import time

from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME, MLFLOW_RUN_NOTE, MLFLOW_SOURCE_NAME

from depthbench.tracking import process
from depthbench.tracking.heartbeat import end_own_run
from depthbench.tracking.redaction import redact
from depthbench.tracking.provenance import source_tags
from depthbench.tracking.store import STORE_ERRORS, store_error

__all__ = ["PARENT_ENV", "PARENT_TAG", "PRUNED_TAG", "is_pruned", "parent_from_env", "set_parent", "start_parent_run",
           "child_runs", "sweep_outcome", "end_parent_run", "sweep_progress", "sweep_parents", "ended_children"]

PARENT_ENV = "DEPTHBENCH_PARENT_RUN_ID"  # set by the sweep callback, read by each job
PARENT_TAG = MLFLOW_PARENT_RUN_ID  # the tag that nests a run under its parent in MLflow's UI
PRUNED_TAG = "search.pruned"  # "true" on a trial's run its search's pruner stopped (KILLED, not a failure)


def is_pruned(run) -> bool:
    """A run a search's pruner stopped early (KILLED by design, counted apart from failures)."""
    return run.data.tags.get(PRUNED_TAG) == "true"


def parent_from_env() -> dict[str, str]:
    """The parent tag of a job a sweep launched (``PARENT_ENV``), or none."""
    parent = os.environ.get(PARENT_ENV)
    return {PARENT_TAG: parent} if parent else {}


def set_parent(uri: str, run_id: str, parent_id: str) -> None:
    """Nests a run under a sweep's parent run."""
    MlflowClient(uri).set_tag(run_id, MLFLOW_PARENT_RUN_ID, parent_id)


def start_parent_run(uri: str, experiment_id: str, name: str, tags: dict[str, str], experiment: str | None = None,
                     heartbeat: float | None = None, stale_after: float | None = None) -> str:
    """A sweep's parent run, RUNNING, with who ran it from which commit (``create_run`` sets no system tags), and the
    ``heartbeat`` interval and ``stale_after`` limit it is judged by (``depthbench.tracking.process``)."""
    tags = redact({**source_tags(), MLFLOW_RUN_NAME: name, MLFLOW_SOURCE_NAME: "python -m depthbench -m", **tags,
                   **process.identity_tags(heartbeat, stale_after)})  # who runs it: ended as stale once that is gone
    try:
        return MlflowClient(uri).create_run(experiment_id, run_name=name, tags=tags).info.run_id
    except STORE_ERRORS as e:  # a READ user's sweep stops here, before any run exists
        raise store_error(uri, e, experiment) from None


def child_runs(uri: str, parent_id: str):
    """The runs nested under ``parent_id``."""
    client = MlflowClient(uri)
    return client.search_runs([client.get_run(parent_id).info.experiment_id],
                              filter_string=f"tags.mlflow.parentRunId = '{parent_id}'")


def sweep_outcome(runs, refused: int = 0) -> tuple[str, list, dict[str, str]]:
    """A sweep's status from its children ``runs`` (and ``refused``, its trials that opened no run): FAILED when any
    did not finish (a pruned trial did not fail), else FINISHED; with the children that did not finish and the
    parent's count tags. One rule for the sweep's own end and for its end replayed from a spool."""
    failed = [r for r in runs if r.info.status != "FINISHED" and not is_pruned(r)]
    tags = {"n_children": str(len(runs)), "n_pruned": str(sum(is_pruned(r) for r in runs))}
    return ("FAILED" if failed or refused else "FINISHED"), failed, tags


def end_parent_run(uri: str, parent_id: str, status: str, tags: dict[str, str], end_time: int | None = None) -> str:
    """Sets ``tags`` and ends the parent run with ``status`` (at ``end_time``, epoch ms; now by default); returns its
    name."""
    client = MlflowClient(uri)
    for k, v in redact(tags).items():
        client.set_tag(parent_id, k, v)
    end_own_run(client, parent_id, status, end_time)  # a stale end landing meanwhile is undone
    return client.get_run(parent_id).info.run_name


def sweep_progress(uri: str, parent_id: str, metrics: dict[str, float], step: int, description: str | None = None,
                   tags: dict[str, str] | None = None) -> None:
    """A sweep's progress on its parent run: ``metrics`` at ``step`` (jobs done), its ``tags``, and its description
    (what the UI shows first) replaced by ``description``."""
    client = MlflowClient(uri)
    now = int(time.time() * 1000)
    for k, v in metrics.items():
        client.log_metric(parent_id, k, float(v), timestamp=now, step=step)
    for k, v in redact({**(tags or {}), **({} if description is None else {MLFLOW_RUN_NOTE: description})}).items():
        client.set_tag(parent_id, k, v)


def sweep_parents(uri: str, experiment: str) -> list:
    """The sweeps' parent runs of ``experiment``, newest first (none when it does not exist)."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    return [] if exp is None else client.search_runs([exp.experiment_id], "tags.sweep = 'true'",
                                                     order_by=["attributes.start_time DESC"])


def ended_children(uri: str, parent_id: str) -> int:
    """How many of the runs nested under ``parent_id`` have ended (FINISHED, FAILED or KILLED)."""
    return sum(r.info.status != "RUNNING" for r in child_runs(uri, parent_id))
