"""The report's only contact with MLflow: select runs, read them into DataFrames.

Everything downstream (tables, statistics, figures, markdown) is a pure function of the
``Selection`` built here, so a report can be rebuilt from any store, SQLite file or server.
"""
from __future__ import annotations

import ast
import logging
import os
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, urlparse

import pandas as pd
import torch
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.tracking import HTTP_DEFAULTS, KIND_TAG, auth_error, logged_value, sqlite_path
from depthbench.tracking.history import histories
from depthbench.report.published import training_runs
from depthbench.report.tables import representatives

__all__ = ["Selection", "select", "read_curves", "protocol_label", "CURVE_KEYS"]

log = logging.getLogger(__name__)
MAX_DRAWN = 12  # configurations with qualitative grids: more would not be read
# the histories the figures and the threshold table need (finals come from the runs themselves)
CURVE_KEYS = ("train/epoch_loss", "test/epoch", "test_norm/abs_rel", "test_norm/rmse", "test_m/abs_rel", "test_m/rmse")
PARAMS = {"model": "model", "loss": "loss", "schedule": "schedule", "subset": "subset", "data": "data",
          "seed": "trainer.seed", "precision": "trainer.precision", "phases": "schedule.phases",
          "n_parameters": "n_parameters", "depth_norm": "data.depth_norm",
          "freeze_backbone": "model.net.freeze_backbone", "trial": "search.trial.number",
          "study": "search.trial.study"}
TAGS = {"backbone_weights": "backbone_weights", "data_source": "data_source", "error": "error",
        "command": "command", "commit": "mlflow.source.git.commit", "git_dirty": "git_dirty",
        "parent": "mlflow.parentRunId", "n_train": "n_train", "n_test": "n_test", "overrides": "overrides",
        "pruned": "search.pruned", "pruned_epoch": "search.pruned_epoch",
        "precision_chosen": "precision.chosen",  # what trainer.precision=auto trained in
        "kind": "depthbench.kind"}  # "evaluation": a python -m depthbench.evaluate run (report/published.py)


@dataclass
class Selection:
    """What the report is built from: one row per run, metric curves, per-image metrics and snapshots."""

    uri: str
    experiment: str
    description: str  # how the runs were selected, for the header
    runs: pd.DataFrame  # index run_id; PARAMS, TAGS, eval.* and speed.* tags, status, times, final metrics (metric.<key>)
    curves: pd.DataFrame  # run_id, key, step, value
    per_image: pd.DataFrame  # run_id, epoch, index, <metric>_m, <metric>_norm (each run's last evaluation)
    snapshots: dict[str, dict] = field(default_factory=dict)  # run_id -> {"inputs": {...}, epoch: pred}
    sweep: dict[str, str] = field(default_factory=dict)  # the parent run's tags when a sweep was selected


def _client(uri: str) -> MlflowClient:
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per file read otherwise
    for key, value in HTTP_DEFAULTS.items():  # a down server fails in seconds, not MLflow's minutes
        os.environ.setdefault(key, value)
    if sqlite_path(uri) is not None and not sqlite_path(uri).is_file():
        # MLflow would silently create an empty store here
        raise DepthbenchError(f"no MLflow store at {uri}: run the report from the directory the sweep ran in, or "
                              f"pass --tracking-uri sqlite:////abs/path/mlflow.db (or http://host:port for a server).")
    return MlflowClient(uri)


def _experiment(client: MlflowClient, uri: str, name: str):
    try:
        exp = client.get_experiment_by_name(name)
    except Exception as e:  # MlflowException, or requests' connection errors for a server
        if (refused := auth_error(uri, e, name)) is not None:
            raise refused from None
        first = str(e).splitlines()[0][:300] if str(e) else type(e).__name__
        raise DepthbenchError(f"cannot reach the MLflow store at {uri} ({first}): check --tracking-uri, start the "
                              f"server (mlflow server …), or make the file readable.") from None
    if exp is None:
        names = ", ".join(e.name for e in client.search_experiments()) or "none"
        raise DepthbenchError(f"no experiment {name!r} in {uri} (it has: {names}): pass --experiment NAME.")
    return exp


def _sweep_parent(client: MlflowClient, exp_id: str, sweep: str):
    """A sweep by parent run id, by run name (sweep-YYYYmmdd-HHMMSS), or ``latest``."""
    if sweep == "latest":
        parents = client.search_runs([exp_id], "tags.sweep = 'true'", order_by=["attributes.start_time DESC"],
                                     max_results=1)
    else:
        parents = client.search_runs([exp_id], f"tags.sweep = 'true' AND attributes.run_name = '{sweep}'")
        parents = parents or [r for r in client.search_runs([exp_id], "tags.sweep = 'true'")
                              if r.info.run_id == sweep]
    if not parents:
        raise DepthbenchError(f"no sweep {sweep!r} in this experiment: pass a sweep's parent run id or name "
                              f"(mlflow ui lists them as sweep-…), or --sweep latest.")
    return parents[0]


def protocol_label(tags: dict) -> str | None:
    """The protocol a training run's test metrics were measured under, as one label (``eval.*`` tags): Table 2 splits
    configurations by it when it varies, rather than averaging two crops as if they were seeds."""
    gt, crop, res, depth_range, median = (tags.get(f"eval.{k}") for k in ("gt", "crop", "resolution", "depth_range",
                                                                            "median_scaling"))
    if gt is None and crop is None:
        return None  # a run older than its protocol tags
    parts = [f"{gt} gt" if gt else None, f"crop {crop}" if crop else None, res, depth_range,
             "median-scaled" if median == "true" else None]
    return ", ".join(p for p in parts if p)


def _row(run) -> dict:
    p, t = run.data.params, run.data.tags
    row = {"run_id": run.info.run_id, "name": run.info.run_name, "status": run.info.status,
           "artifact_uri": run.info.artifact_uri,
           "start": pd.to_datetime(run.info.start_time, unit="ms"),
           "end": pd.to_datetime(run.info.end_time, unit="ms") if run.info.end_time else pd.NaT}
    row["wall_s"] = (run.info.end_time - run.info.start_time) / 1000 if run.info.end_time else float("nan")
    row.update({k: p.get(v) for k, v in PARAMS.items()})
    row.update({k: t.get(v) for k, v in TAGS.items()})
    row.update({k: v for k, v in t.items() if k.startswith(("eval.", "speed."))})  # protocol; inference speed's machine
    row["protocol"] = protocol_label(t)
    row.update({f"metric.{k}": logged_value(v) for k, v in run.data.metrics.items()})
    return row


def _runs_frame(runs) -> pd.DataFrame:
    df = pd.DataFrame([_row(r) for r in runs]).set_index("run_id")
    for col in ("subset", "seed", "n_parameters", "n_train", "n_test"):
        df[col] = pd.to_numeric(df[col], errors="coerce")
    df["phases"] = [ast.literal_eval(v) if isinstance(v, str) else None for v in df["phases"]]
    return df


def read_curves(client: MlflowClient, uri: str, run_ids: list[str], workers: int) -> pd.DataFrame:
    """The ``CURVE_KEYS`` histories of ``run_ids`` (``tracking.history.histories``: SQL on a SQLite store whose
    schema it knows, else the client), NaN and ±inf as logged."""
    rows = histories(uri, run_ids, CURVE_KEYS, workers, client=client)
    # a step written twice (a resumed run, a replayed spool) counts once: its latest value
    frame = pd.DataFrame(rows, columns=["run_id", "key", "step", "value", "timestamp"]).astype(
        {"step": "int64", "value": "float64", "timestamp": "int64"})
    frame = frame.sort_values("timestamp", kind="stable")  # typed even when empty: NaN tests need float values
    return frame.drop_duplicates(["run_id", "key", "step"], keep="last").drop(columns="timestamp")


class _Artifacts:
    """A run's artifact files: read in place from a local artifact store, downloaded from anything else."""

    def __init__(self, client: MlflowClient, tmp: str) -> None:
        self.client, self.tmp = client, tmp

    def list(self, run_id: str, artifact_uri: str, folder: str) -> list[str]:
        local = _local(artifact_uri)
        try:
            if local:
                return sorted(f"{folder}/{p.name}" for p in (local / folder).glob("*") if p.is_file())
            return sorted(a.path for a in self.client.list_artifacts(run_id, folder))
        except Exception as e:  # a lost artifact store must not hide the run: it shows as incomplete
            log.warning("cannot list %s of run %s: %s", folder, run_id, e)
            return []

    def path(self, run_id: str, artifact_uri: str, path: str) -> Path:
        local = _local(artifact_uri)
        return local / path if local else Path(self.client.download_artifacts(run_id, path, tempfile.mkdtemp(
            dir=self.tmp)))


def _local(artifact_uri: str) -> Path | None:
    parsed = urlparse(artifact_uri or "")
    return Path(unquote(parsed.path)) if parsed.scheme in ("file", "") and artifact_uri else None


def _per_image(files: _Artifacts, run_id: str, artifact_uri: str) -> pd.DataFrame | None:
    """The per-image metrics of the run's last evaluation (what the paired bootstrap resamples)."""
    csvs = [p for p in files.list(run_id, artifact_uri, "metrics") if p.endswith(".csv")]
    if not csvs:
        return None
    try:
        table = pd.read_csv(files.path(run_id, artifact_uri, csvs[-1]))
    except Exception as e:  # a damaged file costs this run its bootstrap rows, not the report
        log.warning("cannot read %s of run %s (%s): left out of the comparisons", csvs[-1], run_id, e)
        return None
    table.insert(0, "epoch", int(Path(csvs[-1]).stem.rsplit("_", 1)[-1]))
    table.insert(0, "run_id", run_id)
    return table


def _snapshots(files: _Artifacts, run_id: str, artifact_uri: str) -> dict:
    """``{"inputs": {rgb, gt, index}, epoch: prediction, ...}`` from the run's ``predictions/*.pt``."""
    snaps: dict = {}
    for path in (p for p in files.list(run_id, artifact_uri, "predictions") if p.endswith(".pt")):
        try:
            data = torch.load(files.path(run_id, artifact_uri, path), weights_only=True)
        except Exception as e:
            log.warning("cannot read %s of run %s (%s): left out of the grids", path, run_id, e)
            continue
        if path.endswith("inputs.pt"):
            snaps["inputs"] = data
        else:
            snaps[int(data["epoch"])] = data["pred"].float()
    return snaps


def select(uri: str, experiment: str = "depthbench", sweep: str | None = None, filter_string: str = "",
           workers: int = 8) -> Selection:
    """Runs of ``experiment`` (sweep parents excluded), optionally one sweep's children (with the evaluations of their
    models) and an MLflow filter."""
    client = _client(uri)
    exp = _experiment(client, uri, experiment)
    filters, described, sweep_tags = [], [f"experiment `{experiment}`"], {}
    if sweep:
        parent = _sweep_parent(client, exp.experiment_id, sweep)
        filters.append(f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
        described.append(f"sweep `{parent.info.run_name}` ({parent.info.run_id})")
        sweep_tags = {**parent.data.tags, "status": parent.info.status, "run_id": parent.info.run_id,
                      "name": parent.info.run_name}
    if filter_string:
        filters.append(filter_string)
        described.append(f"filter `{filter_string}`")
    try:
        runs = client.search_runs([exp.experiment_id], " AND ".join(filters), max_results=50000,
                                  order_by=["attributes.start_time ASC"])
    except MlflowException as e:
        raise DepthbenchError(f"MLflow rejected the selection ({str(e).splitlines()[0][:300]}): a filter reads like "
                              f"\"params.model = 'transfer' AND tags.data_source = 'nyu'\".") from None
    runs = [r for r in runs if r.data.tags.get("sweep") != "true"]
    if sweep and runs:  # and the evaluations of the sweep's models (python -m depthbench.evaluate runs:/<child>/model)
        children = {r.info.run_id for r in runs}
        evaluations = client.search_runs([exp.experiment_id], " AND ".join([f"tags.`{KIND_TAG}` = 'evaluation'",
                                                                            *filters[1:]]),
                                         max_results=50000, order_by=["attributes.start_time ASC"])
        of_children = [r for r in evaluations if r.data.tags.get("eval.source_run") in children]
        if of_children:
            runs += of_children
            described[1] += (f" and {len(of_children)} evaluation{'s' * (len(of_children) > 1)} "
                             f"of its models")
    if not runs:
        raise DepthbenchError(f"no runs match {', '.join(described)} in {uri}: check the experiment, sweep and "
                              f"filter (mlflow ui --backend-store-uri {uri} lists what is there).")
    frame = _runs_frame(runs)
    ids, uris = list(frame.index), list(frame["artifact_uri"])
    curves = read_curves(client, uri, ids, workers)
    # snapshots are drawn for the lowest-seed complete run of each configuration only: read just those
    drawn = representatives(frame[training_runs(frame)])[:MAX_DRAWN]  # evaluations have no snapshots
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(workers) as pool:
        files = _Artifacts(client, tmp)
        tables = [t for t in pool.map(lambda r: _per_image(files, *r), zip(ids, uris)) if t is not None]
        snaps = dict(zip(drawn, pool.map(lambda r: _snapshots(files, r, frame.at[r, "artifact_uri"]), drawn)))
    per_image = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=["run_id", "epoch", "index"])
    return Selection(uri, experiment, ", ".join(described), frame, curves, per_image,
                     {r: s for r, s in snaps.items() if s}, sweep_tags)
