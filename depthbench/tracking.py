"""Every MLflow call of depthbench lives here.

Runs are written through ``MlflowClient`` only, never through ``mlflow.start_run``'s global
"active run", so a failed job cannot leak an active run into the next job of a sweep. Per-step
metrics are buffered and written with ``log_batch``; the buffer is flushed at the end of each
epoch (at most every few seconds) and always before the run is closed, success or not.
"""
from __future__ import annotations

import getpass
import logging
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import mlflow.data
import numpy as np
import torch
from mlflow.entities import DatasetInput, InputTag, Metric, Param
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import (MLFLOW_DATASET_CONTEXT, MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME,
                                     MLFLOW_SOURCE_NAME, MLFLOW_USER)

from depthbench.errors import DepthbenchError

__all__ = ["resolve_uri", "ensure_experiment", "RunTracker", "flatten", "source_tags", "PARENT_ENV"]

log = logging.getLogger(__name__)
PARENT_ENV = "DEPTHBENCH_PARENT_RUN_ID"  # set by the sweep callback, read by each job
_BATCH_LIMIT = 1000  # MLflow's log_batch cap on metrics per call
PROJECT_ROOT = Path(__file__).resolve().parent.parent


def resolve_uri(tracking_cfg) -> str:
    """``tracking.uri`` as given, or ``sqlite:///<abs launch dir>/<tracking.db_file>`` when null.

    A relative sqlite path would land in each job's working directory; an absolute one keeps every
    run of a sweep in one store that ``mlflow ui`` started in the launch directory finds.
    """
    uri = tracking_cfg.get("uri")
    if uri:
        if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
            uri = "sqlite:///" + str(Path(uri[len("sqlite:///"):]).resolve())
        return uri
    return "sqlite:///" + str(Path(tracking_cfg.get("db_file", "mlflow.db")).resolve())


def ensure_experiment(uri: str, name: str) -> str:
    """Creates the store (schema) and experiment if needed; returns the experiment id.

    Call it once in the launching process: several processes creating a fresh SQLite schema at
    once corrupt it.
    """
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(name)
    if exp is None:
        artifacts = None
        if uri.startswith("sqlite:///"):  # artifacts beside the database, not in whatever cwd a job has
            artifacts = (Path(uri[len("sqlite:///"):]).parent / "mlartifacts").as_uri()
        return client.create_experiment(name, artifact_location=artifacts)
    if exp.lifecycle_stage != "active":
        raise DepthbenchError(f"MLflow experiment {name!r} in {uri} is deleted: restore it (mlflow experiments restore "
                              f"--experiment-id {exp.experiment_id}) or choose another name with tracking.experiment=….")
    return exp.experiment_id


def flatten(data: dict, prefix: str = "") -> dict[str, str]:
    """A resolved config container as ``{"a.b.c": "value"}`` strings, lists kept whole (MLflow params are strings)."""
    out: dict[str, str] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = str(v)
    return out


def git_info() -> dict[str, str]:
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=5,
                                  check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"mlflow.source.git.commit": commit, "git_dirty": str(dirty).lower()}


def source_tags() -> dict[str, str]:
    """Who ran what from which commit: the tags MLflow's fluent API would set, set by hand."""
    return {MLFLOW_USER: getpass.getuser(), MLFLOW_SOURCE_NAME: "python -m depthbench", **git_info(),
            "command": " ".join(["python -m depthbench", *sys.argv[1:]]),
            "torch_version": torch.__version__}


class RunTracker:
    """One MLflow run for one job, as a context manager.

    On exit the buffered metrics are written and the run ends FINISHED, FAILED (any exception; the
    error goes into the ``error`` tag and ``error.txt``) or KILLED (Ctrl-C / SIGTERM).
    """

    def __init__(self, uri: str, experiment: str, run_name: str, tags: dict[str, str] | None = None,
                 flush_seconds: float = 5.0) -> None:
        self.uri, self.experiment, self.run_name = uri, experiment, run_name
        self.extra_tags = dict(tags or {})
        self.flush_seconds = flush_seconds
        self.client = MlflowClient(uri)
        self.run_id: str | None = None
        self._buffer: list[Metric] = []
        self._last_flush = time.monotonic()
        self.logging_seconds = 0.0  # time spent inside MLflow calls, reported at the end

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> "RunTracker":
        exp_id = ensure_experiment(self.uri, self.experiment)
        tags = {MLFLOW_RUN_NAME: self.run_name, **source_tags(), **self.extra_tags}
        parent = os.environ.get(PARENT_ENV)
        if parent:
            tags[MLFLOW_PARENT_RUN_ID] = parent
        self.run_id = self.client.create_run(exp_id, run_name=self.run_name, tags=tags).info.run_id
        log.info("MLflow run %s (%s) in %s", self.run_name, self.run_id, self.uri)
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        flush_error = None
        try:
            self.flush(force=True)
        except Exception as e:  # keep the original error visible; report this one too
            log.error("could not write the last metrics to %s: %s", self.uri, e)
            flush_error = e
        error = exc if exc_type is not None else flush_error
        status = "FINISHED"
        if error is not None:
            status = "KILLED" if isinstance(error, KeyboardInterrupt) else "FAILED"
            message = f"{type(error).__name__}: {error}"
            self.client.set_tag(self.run_id, "error", message[:5000])
            self.client.log_text(self.run_id, message, "error.txt")
        self.client.set_tag(self.run_id, "logging_seconds", f"{self.logging_seconds:.3f}")
        self.client.set_terminated(self.run_id, status)
        if exc_type is None and flush_error is not None:
            raise flush_error  # a run whose metrics were not all written must not look successful
        return False

    # -- what a run logs -------------------------------------------------------------------------
    def log_params(self, params: dict[str, str]) -> None:
        items = [Param(k, str(v)[:6000]) for k, v in params.items()]  # MLflow caps a param at 6000 chars
        for i in range(0, len(items), 100):  # and a batch at 100 params
            self._timed(self.client.log_batch, self.run_id, params=items[i : i + 100])

    def set_tags(self, tags: dict[str, str]) -> None:
        for k, v in tags.items():
            self._timed(self.client.set_tag, self.run_id, k, str(v))

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        ts = int(time.time() * 1000)
        self._buffer.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items())
        if len(self._buffer) >= _BATCH_LIMIT:
            self.flush(force=True)

    def flush(self, force: bool = True) -> None:
        if not self._buffer or (not force and time.monotonic() - self._last_flush < self.flush_seconds):
            return
        while self._buffer:
            chunk = self._buffer[:_BATCH_LIMIT]
            self._timed(self.client.log_batch, self.run_id, metrics=chunk)
            del self._buffer[: len(chunk)]  # only what was written leaves the buffer
        self._last_flush = time.monotonic()

    def log_figure(self, fig, path: str) -> None:
        try:
            self._timed(self.client.log_figure, self.run_id, fig, path)
        finally:
            plt.close(fig)

    def log_dict(self, data, path: str) -> None:
        self._timed(self.client.log_dict, self.run_id, data, path)

    def log_text(self, text: str, path: str) -> None:
        self._timed(self.client.log_text, self.run_id, text, path)

    def log_dataset(self, indices: np.ndarray, name: str, source: str, context: str) -> None:
        """Dataset lineage in the run's inputs: which frames (by index) of which source, with a digest."""
        with warnings.catch_warnings():  # a local path matches MLflow's local-artifact source twice; harmless
            warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted")
            ds = mlflow.data.from_numpy(np.asarray(indices), source=source, name=name)
        tags = [InputTag(MLFLOW_DATASET_CONTEXT, context)]
        self._timed(self.client.log_inputs, self.run_id, [DatasetInput(ds._to_mlflow_entity(), tags)])

    def log_state(self, state: dict, path: str) -> None:
        """``torch.save`` to a temp file, then upload as an artifact at ``path`` (e.g. checkpoints/final.pt)."""
        folder, name = os.path.split(path)
        with tempfile.TemporaryDirectory() as tmp:
            local = os.path.join(tmp, name)
            torch.save(state, local)
            self._timed(self.client.log_artifact, self.run_id, local, folder or None)

    def _timed(self, fn, *args, **kwargs):
        tic = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.logging_seconds += time.perf_counter() - tic
