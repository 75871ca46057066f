"""The report's selection: which runs, read through ``tracking.reader.StoreReader``, into DataFrames.

Everything downstream (tables, statistics, figures, markdown) is a pure function of the
``Selection`` built here, so a report can be rebuilt from any store, SQLite file or server.
"""
from __future__ import annotations

import ast
import logging
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import torch

from depthbench.errors import DepthbenchError
from depthbench.tracking import KIND_TAG, logged_value
from depthbench.tracking.reader import StoreReader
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
    # index run_id; PARAMS, TAGS, eval.* and speed.* tags, status, times, final metrics (metric.<key>)
    runs: pd.DataFrame
    curves: pd.DataFrame  # run_id, key, step, value
    per_image: pd.DataFrame  # run_id, epoch, index, <metric>_m, <metric>_norm (each run's last evaluation)
    snapshots: dict[str, dict] = field(default_factory=dict)  # run_id -> {"inputs": {...}, epoch: pred}
    sweep: dict[str, str] = field(default_factory=dict)  # the parent run's tags when a sweep was selected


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


def read_curves(reader: StoreReader, run_ids: list[str], workers: int, sql: bool | None = None) -> pd.DataFrame:
    """The ``CURVE_KEYS`` histories of ``run_ids`` (``StoreReader.histories``: SQL on a SQLite store whose schema it
    knows, else the client; ``sql`` forces one), NaN and ±inf as logged."""
    rows = reader.histories(run_ids, CURVE_KEYS, workers, sql=sql)
    # a step written twice (a resumed run, a replayed spool) counts once: its latest value
    frame = pd.DataFrame(rows, columns=["run_id", "key", "step", "value", "timestamp"]).astype(
        {"step": "int64", "value": "float64", "timestamp": "int64"})
    frame = frame.sort_values("timestamp", kind="stable")  # typed even when empty: NaN tests need float values
    return frame.drop_duplicates(["run_id", "key", "step"], keep="last").drop(columns="timestamp")


def _per_image(reader: StoreReader, tmp: str, run_id: str, artifact_uri: str) -> pd.DataFrame | None:
    """The per-image metrics of the run's last evaluation (what the paired bootstrap resamples)."""
    csvs = [p for p in reader.artifacts(run_id, artifact_uri, "metrics") if p.endswith(".csv")]
    if not csvs:
        return None
    try:
        table = pd.read_csv(reader.artifact(run_id, artifact_uri, csvs[-1], tmp))
    except Exception as e:  # a damaged file costs this run its bootstrap rows, not the report
        log.warning("cannot read %s of run %s (%s): left out of the comparisons", csvs[-1], run_id, e)
        return None
    table.insert(0, "epoch", int(Path(csvs[-1]).stem.rsplit("_", 1)[-1]))
    table.insert(0, "run_id", run_id)
    return table


def _snapshots(reader: StoreReader, tmp: str, run_id: str, artifact_uri: str) -> dict:
    """``{"inputs": {rgb, gt, index}, epoch: prediction, ...}`` from the run's ``predictions/*.pt``."""
    snaps: dict = {}
    for path in (p for p in reader.artifacts(run_id, artifact_uri, "predictions") if p.endswith(".pt")):
        try:
            data = torch.load(reader.artifact(run_id, artifact_uri, path, tmp), weights_only=True)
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
    reader = StoreReader(uri)
    exp_id = reader.experiment_id(experiment)
    filters, described, sweep_tags = [], [f"experiment `{experiment}`"], {}
    if sweep:
        parent = reader.sweep_parent(exp_id, sweep)
        filters.append(f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
        described.append(f"sweep `{parent.info.run_name}` ({parent.info.run_id})")
        sweep_tags = {**parent.data.tags, "status": parent.info.status, "run_id": parent.info.run_id,
                      "name": parent.info.run_name}
    if filter_string:
        filters.append(filter_string)
        described.append(f"filter `{filter_string}`")
    runs = [r for r in reader.runs(exp_id, filters) if r.data.tags.get("sweep") != "true"]
    if sweep and runs:  # and the evaluations of the sweep's models (python -m depthbench.evaluate runs:/<child>/model)
        children = {r.info.run_id for r in runs}
        evaluations = reader.runs(exp_id, [f"tags.`{KIND_TAG}` = 'evaluation'", *filters[1:]])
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
    curves = read_curves(reader, ids, workers)
    # snapshots are drawn for the lowest-seed complete run of each configuration only: read just those
    drawn = representatives(frame[training_runs(frame)])[:MAX_DRAWN]  # evaluations have no snapshots
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(workers) as pool:
        tables = [t for t in pool.map(lambda r: _per_image(reader, tmp, *r), zip(ids, uris)) if t is not None]
        snaps = dict(zip(drawn, pool.map(lambda r: _snapshots(reader, tmp, r, frame.at[r, "artifact_uri"]), drawn)))
    per_image = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=["run_id", "epoch", "index"])
    return Selection(uri, experiment, ", ".join(described), frame, curves, per_image,
                     {r: s for r, s in snaps.items() if s}, sweep_tags)
