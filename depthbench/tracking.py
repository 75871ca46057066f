"""Every MLflow call a job or a sweep makes lives here (``spool.py`` keeps what a store refused; the
report's reads are in ``report/query.py``).

Runs are written through ``MlflowClient`` only, never through ``mlflow.start_run``'s global
"active run", so a failed job cannot leak an active run into the next job of a sweep. Per-step
metrics are buffered and written with ``log_batch``; the buffer is flushed at the end of each
epoch (at most every few seconds) and always before the run is closed, success or not.
"""
from __future__ import annotations

import copy
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import unquote, urlsplit

import matplotlib.pyplot as plt
import mlflow
import mlflow.artifacts
import mlflow.data
import mlflow.models
import mlflow.pytorch
import numpy as np
import torch
import requests
import sqlalchemy.exc
from mlflow.entities import Dataset, DatasetInput, InputTag, LoggedModelInput, Metric, Param
from mlflow.exceptions import MlflowException, RestException
from mlflow.models import infer_signature
from mlflow.tracking import MlflowClient
from mlflow.tracking.context.registry import resolve_tags
from mlflow.utils.mlflow_tags import (MLFLOW_DATASET_CONTEXT, MLFLOW_GIT_BRANCH, MLFLOW_GIT_COMMIT, MLFLOW_GIT_REPO_URL,
                                     MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME, MLFLOW_SOURCE_NAME)

from depthbench import process
import depthbench
from depthbench.errors import DepthbenchError, TrialPruned
from depthbench.files import probe_writable
from depthbench.redaction import redact, redact_files
from depthbench.spool import BATCH_LIMIT, Spool, replay

__all__ = ["sqlite_path", "logged_value", "resolve_uri", "user_tags", "check_store", "ensure_experiment", "RunTracker",
           "flatten", "source_tags", "PARENT_ENV", "find_finished_run", "set_parent", "start_parent_run", "end_parent_run",
           "child_runs", "sweep_progress", "ended_children", "sweep_parents",
           "register_model", "load_model", "attach", "global_uri", "EXPERIMENT_KIND", "DESCRIPTION_TAG", "redact",
           "redact_files", "auth_error", "CREDENTIAL_ENV", "PRUNED_TAG", "is_pruned", "PROJECT_ROOT", "model_origin",
           "KIND_TAG", "Heartbeat", "running_runs", "end_stale_run", "mark_replaced", "revive", "STALE_REASON",
           "REPLACED_BY", "STORE_ERRORS"]

log = logging.getLogger(__name__)
PARENT_ENV = "DEPTHBENCH_PARENT_RUN_ID"  # set by the sweep callback, read by each job
KIND_TAG = "depthbench.kind"  # "evaluation" on a run of python -m depthbench.evaluate (a training run has none)
STALE_REASON = "stale.reason"  # on a run ended KILLED because its process was gone: why (depthbench.stale)
REPLACED_BY = "stale.replaced_by"  # ... and the run of the same configuration (or sweep) that came after it
PRUNED_TAG = "search.pruned"  # "true" on a trial's run its search's pruner stopped (KILLED, not a failure)
PROJECT_ROOT = Path(__file__).resolve().parent.parent
# what a store that is down or locked raises; a write failing so is spooled, not fatal
STORE_ERRORS = (MlflowException, OSError, requests.RequestException, sqlalchemy.exc.SQLAlchemyError)
# MLflow retries a failed HTTP call 7 times over ~2 minutes by default; a run retries itself (RETRY_SECONDS)
HTTP_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                 "MLFLOW_HTTP_REQUEST_TIMEOUT": "10"}
RETRY_SECONDS = 30.0  # after a failed write, later writes go straight to the spool this long
# the experiment tag MLflow 3's UI reads to open an experiment in its model-training view instead of GenAI's
# (the UI's values: genai_development, custom_model_development, ...)
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
SAMPLING_ENV = "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL"  # tracking.system_metrics_interval's default (conf/tracking)
DESCRIPTION_TAG = "mlflow.note.content"  # what the UI shows as a run's (or a model version's) description
# where MLflow's client reads a server's credentials; the only place depthbench takes them from
CREDENTIAL_ENV = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")


def _redacting_records() -> None:
    """Every log record's message from now on is redacted (Hydra logs each sweep job's overrides, for one)."""
    factory = logging.getLogRecordFactory()

    def make(*args, **kwargs):
        record = factory(*args, **kwargs)
        message = record.getMessage()
        if "@" in message:
            record.msg, record.args = redact(message), None
        return record

    make.redacts = True
    logging.setLogRecordFactory(make)


def _credentials_to_env(uri: str) -> str:
    """``uri`` without its user info; credentials found in it move to the environment variables MLflow's client
    reads, so the client still authenticates while nothing depthbench records holds them. Accepted rather than
    refused because MLflow's own client accepts such a URI and cluster job scripts export one: refusing would break
    them, redacting closes the leak."""
    parts = urlsplit(uri)
    if parts.scheme not in ("http", "https") or "@" not in parts.netloc:
        return uri
    clean = redact(uri)
    for name, value in zip(CREDENTIAL_ENV, (parts.username, parts.password)):
        if value is None:
            continue
        value = unquote(value)
        if (os.environ.get(name) or value) != value:  # an empty variable is unset, as MLflow's client takes it
            raise DepthbenchError(
                f"the tracking URI {clean} carries a user name or password in it that differs from ${name}: give the "
                f"credentials once, in MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD, and the URI without "
                f"them ({clean}).")
        os.environ[name] = value
    if os.environ.get("MLFLOW_TRACKING_URI") == uri:  # what subprocesses and MLflow's fluent calls inherit
        os.environ["MLFLOW_TRACKING_URI"] = clean
    if not getattr(logging.getLogRecordFactory(), "redacts", False):  # once a process
        _redacting_records()
        log.warning("the tracking URI carried credentials: they are used from MLFLOW_TRACKING_USERNAME / "
                    "MLFLOW_TRACKING_PASSWORD and every record names the store as %s. Set those variables and drop "
                    "them from the URI (a URI is kept in shell history, shown by ps and written into Hydra's files).",
                    clean)
    return clean


def _user() -> str:
    if os.environ.get("MLFLOW_TRACKING_TOKEN"):
        return "the token in $MLFLOW_TRACKING_TOKEN"
    user = os.environ.get("MLFLOW_TRACKING_USERNAME")
    return f"user {user!r}" if user else "no user ($MLFLOW_TRACKING_USERNAME is not set)"


def auth_error(uri: str, e: BaseException, experiment: str | None = None) -> DepthbenchError | None:
    """The one-paragraph error for a server that refused these credentials (HTTP 401) or this user (403), else None.
    A refusal is not an outage: it is never spooled or retried, the job stops."""
    code = None
    if isinstance(e, MlflowException):
        code = {"UNAUTHENTICATED": 401, "PERMISSION_DENIED": 403}.get(e.error_code)
    elif isinstance(e, requests.HTTPError) and e.response is not None and e.response.status_code in (401, 403):
        code = e.response.status_code  # an artifact upload or download through the server's proxy
    if code is None:
        return None
    what = re.search(r"/api/[^\s?'\"]*", str(e))
    where = f" on {what.group(0).rstrip('.')}" if what else ""
    exp = f"experiment {experiment!r}" if experiment else "the experiment"
    if code == 401:
        fix = ("the user name or password is wrong or missing: set MLFLOW_TRACKING_USERNAME and "
               "MLFLOW_TRACKING_PASSWORD to your account on that server (its admin makes one with python -m "
               "depthbench.server grant), in the environment rather than in the URI")
    else:
        fix = (f"that user may read but not write {exp}: ask its owner or the server's admin for EDIT (python -m "
               f"depthbench.server grant --experiment NAME --owners USER), or log to an experiment you own with "
               f"tracking.experiment=NAME")
    return DepthbenchError(f"the MLflow tracking server {redact(uri)} refused {_user()} (HTTP {code}{where}): {fix}. "
                           f"Nothing was spooled or retried: a refused login or permission is not an outage.")


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI; None for any other store (a server)."""
    return Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None


def logged_value(value: float, is_nan: bool = False) -> float:
    """A metric value as it was logged, from what MLflow's SQL store keeps: NaN is stored as 0 with
    ``is_nan`` set, and ±inf as ±DBL_MAX, which the client hands back as it is (mlflow's
    ``SqlAlchemyStore.sanitize_metric_value``). A run that logged ±DBL_MAX itself reads back as ±inf."""
    if is_nan:
        return float("nan")
    return value if abs(value) < sys.float_info.max else float(np.sign(value)) * float("inf")


def resolve_uri(tracking_cfg) -> str:
    """``tracking.uri`` as given, else ``$MLFLOW_TRACKING_URI`` when set (what every MLflow user sets), else
    ``sqlite:///<abs launch dir>/<tracking.db_file>``.

    A relative sqlite path would land in each job's working directory; an absolute one keeps every
    run of a sweep in one store that ``mlflow ui`` started in the launch directory finds.
    """
    uri = tracking_cfg.get("uri") or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        uri = _credentials_to_env(uri)
        if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
            uri = "sqlite:///" + str(sqlite_path(uri).resolve())
        return uri
    return "sqlite:///" + str(Path(tracking_cfg.get("db_file", "mlflow.db")).resolve())


def user_tags(tracking_cfg) -> dict[str, str]:
    """``tracking.tags``: the user's own tags of every run and sweep parent (ours win where a key is both)."""
    return {str(k): str(v) for k, v in (tracking_cfg.get("tags") or {}).items()}


def check_store(uri: str) -> None:
    """Fails within seconds, saying what to do, when the store cannot be reached or written.

    Runs before a job opens its run. For a server it also sets short HTTP retries for the rest
    of the process (unless the user set them): a mid-run outage then costs seconds, not minutes.
    """
    if uri.startswith(("http://", "https://")):
        for k, v in HTTP_DEFAULTS.items():
            os.environ.setdefault(k, v)
        saved = {k: os.environ.get(k) for k in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT")}
        os.environ.update(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT="5")
        try:
            MlflowClient(uri).search_experiments(max_results=1)
        except RestException as e:
            if e.get_http_status_code() < 500:
                raise _store_error(uri, e) from None
            # it answered, with its own failure: most often its backend database is down or gone
            raise DepthbenchError(
                f"the MLflow tracking server {uri} answers but cannot read its store ({' '.join(str(e).split())[:300]}): "
                f"check the database its --backend-store-uri names (is it running, does it exist?) and the server's "
                f"log, restart the server, or use a local store: tracking=sqlite."
            ) from None
        except STORE_ERRORS as e:
            if (refused := auth_error(uri, e)) is not None:
                raise refused from None
            raise DepthbenchError(
                f"the MLflow tracking server {uri} does not answer ({type(e).__name__}): start it "
                f"(mlflow server --backend-store-uri sqlite:///$PWD/mlflow.db --host 127.0.0.1 --port 5000; a team's "
                f"server on PostgreSQL: README, 'From a laptop to a cluster'), point tracking.uri (or "
                f"MLFLOW_TRACKING_URI) at one that runs, or use a local store: tracking=sqlite."
            ) from None
        finally:
            for k, v in saved.items():
                os.environ[k] = v
    elif (db := sqlite_path(uri)) is not None:  # MLflow would retry an unwritable file for a minute, then trace back
        try:
            probe_writable(db.parent)  # SQLite writes its journal beside the file
            if db.exists():
                open(db, "r+b").close()
        except OSError as e:
            raise DepthbenchError(
                f"the SQLite store {db} cannot be written ({e.strerror or e}): make {db.parent} writable, or put the "
                f"store elsewhere with tracking.db_file=<path> (or tracking.uri=sqlite:////<absolute path>)."
            ) from None


def _store_error(uri: str, e: Exception, experiment: str | None = None) -> DepthbenchError:
    if (refused := auth_error(uri, e, experiment)) is not None:
        return refused
    return DepthbenchError(
        f"the MLflow store {uri} cannot be opened or written ({type(e).__name__}: {str(e)[:300]}): if it is a "
        f"SQLite file, check that its folder is writable and that no other process holds it locked (several "
        f"machines, or many parallel writers, need a server: tracking=server); if it is a server, check that it runs."
    )


def ensure_experiment(uri: str, name: str) -> str:
    """Creates the store (schema) and experiment if needed; returns the experiment id.

    Call it once in the launching process: several processes creating a fresh SQLite schema at
    once corrupt it.
    """
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    client = MlflowClient(uri)
    try:
        exp = client.get_experiment_by_name(name)
        if exp is None:
            artifacts = None
            if sqlite_path(uri):  # artifacts beside the database, not in whatever cwd a job has
                artifacts = (sqlite_path(uri).parent / "mlartifacts").as_uri()
            try:
                return client.create_experiment(name, artifact_location=artifacts, tags=dict([EXPERIMENT_KIND]))
            except MlflowException as e:
                if e.error_code != "RESOURCE_ALREADY_EXISTS":  # else another launcher created it just now
                    raise
                exp = client.get_experiment_by_name(name)
    except STORE_ERRORS as e:
        raise _store_error(uri, e, name) from None
    if exp.lifecycle_stage != "active":
        raise DepthbenchError(f"MLflow experiment {name!r} in {uri} is deleted: restore it (mlflow experiments restore "
                              f"--experiment-id {exp.experiment_id}) or choose another name with tracking.experiment=….")
    if EXPERIMENT_KIND[0] not in exp.tags:  # made before the tag was set (or by hand): the UI would open GenAI's view
        try:
            client.set_experiment_tag(exp.experiment_id, *EXPERIMENT_KIND)
        except STORE_ERRORS as e:
            raise _store_error(uri, e, name) from None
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


def find_finished_run(uri: str, experiment: str, digest: str):
    """The latest FINISHED run of this configuration (tag ``config_digest``) in the store, or None."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], max_results=1, order_by=["attributes.end_time DESC"],
                              filter_string=f"tags.config_digest = '{digest}' and attributes.status = 'FINISHED'")
    return runs[0] if runs else None


def set_parent(uri: str, run_id: str, parent_id: str) -> None:
    """Nests a run under a sweep's parent run."""
    MlflowClient(uri).set_tag(run_id, MLFLOW_PARENT_RUN_ID, parent_id)


def start_parent_run(uri: str, experiment_id: str, name: str, tags: dict[str, str],
                     experiment: str | None = None) -> str:
    """A sweep's parent run, RUNNING, with who ran it from which commit (``create_run`` sets no system tags)."""
    tags = redact({**source_tags(), MLFLOW_RUN_NAME: name, MLFLOW_SOURCE_NAME: "python -m depthbench -m", **tags,
                   **process.identity_tags()})  # who runs it: depthbench.stale ends it once that process is gone
    try:
        return MlflowClient(uri).create_run(experiment_id, run_name=name, tags=tags).info.run_id
    except STORE_ERRORS as e:  # a READ user's sweep stops here, before any run exists
        raise _store_error(uri, e, experiment) from None


def child_runs(uri: str, parent_id: str):
    """The runs nested under ``parent_id``."""
    client = MlflowClient(uri)
    return client.search_runs([client.get_run(parent_id).info.experiment_id],
                              filter_string=f"tags.mlflow.parentRunId = '{parent_id}'")


def end_parent_run(uri: str, parent_id: str, status: str, tags: dict[str, str]) -> str:
    """Sets ``tags`` and ends the parent run with ``status``; returns its name."""
    client = MlflowClient(uri)
    for k, v in redact(tags).items():
        client.set_tag(parent_id, k, v)
    client.set_terminated(parent_id, status)
    return client.get_run(parent_id).info.run_name


def sweep_progress(uri: str, parent_id: str, metrics: dict[str, float], step: int, description: str | None = None,
                   tags: dict[str, str] | None = None) -> None:
    """A sweep's progress on its parent run: ``metrics`` at ``step`` (jobs done), its ``tags``, and its description
    (what the UI shows first) replaced by ``description``."""
    client = MlflowClient(uri)
    now = int(time.time() * 1000)
    for k, v in metrics.items():
        client.log_metric(parent_id, k, float(v), timestamp=now, step=step)
    for k, v in redact({**(tags or {}), **({} if description is None else {DESCRIPTION_TAG: description})}).items():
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


class Heartbeat:
    """A daemon thread that rewrites a run's ``process.heartbeat`` tag (epoch ms) every ``interval`` seconds while its
    process lives: how a process on another host tells that this run is still being run (``depthbench.process``).
    One tag write a beat (milliseconds); a store that does not answer costs a missed beat, never the run."""

    def __init__(self, uri: str, run_id: str, interval: float) -> None:
        self.uri, self.run_id, self.interval = uri, run_id, float(interval)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{run_id[:8]}", daemon=True)

    def start(self) -> "Heartbeat":
        self._thread.start()
        return self

    def _beat(self) -> None:
        client = MlflowClient(self.uri)
        while not self._stop.wait(self.interval):
            try:
                client.set_tag(self.run_id, process.HEARTBEAT, str(int(time.time() * 1000)))
                revive(client, self.run_id)
            except Exception as e:  # the store is down or refuses: the run's own writes say so; keep beating
                log.debug("heartbeat of run %s not written: %s", self.run_id, e)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=15)  # a beat in flight: a store that hangs is left to its own timeout


def revive(client: MlflowClient, run_id: str, reopen: bool = True) -> None:
    """A run that was ended as stale while its process lived on (another host judged it by a heartbeat that a long
    store outage held back) is this process' again: the mistake is kept as ``stale.mistaken``, ``stale.reason`` and
    its ``error`` go, and (``reopen``) it is RUNNING again."""
    run = client.get_run(run_id)
    reason = run.data.tags.get(STALE_REASON)
    if reason is None:
        return
    client.set_tag(run_id, "stale.mistaken", f"ended as stale ({reason}) while its process still ran")
    client.delete_tag(run_id, STALE_REASON)
    if run.data.tags.get("error", "").startswith("stale: "):
        client.delete_tag(run_id, "error")
    if reopen and run.info.status == "KILLED":
        client.update_run(run_id, status="RUNNING")
    log.warning("run %s had been ended as stale (%s), but its process still runs it: %s", run_id, reason,
                "reopened as RUNNING" if reopen else "its own end stands")


def running_runs(uri: str, experiment: str | None = None) -> list:
    """The RUNNING runs of ``experiment`` (every experiment when None) in the store; none when the store or the
    experiment does not exist yet (a SQLite file is never created here)."""
    db = sqlite_path(uri)
    if db is not None and not db.is_file():
        return []
    for k, v in HTTP_DEFAULTS.items():  # a server that is down costs seconds here, not MLflow's two minutes of retries
        os.environ.setdefault(k, v)
    client = MlflowClient(uri)
    if experiment is None:
        ids = [e.experiment_id for e in client.search_experiments()]
    else:
        exp = client.get_experiment_by_name(experiment)
        ids = [exp.experiment_id] if exp is not None and exp.lifecycle_stage == "active" else []
    runs, token = [], None
    while ids:
        page = client.search_runs(ids, "attributes.status = 'RUNNING'", max_results=1000, page_token=token)
        runs += page
        token = page.token
        if not token:
            break
    return runs


def end_stale_run(uri: str, run_id: str, reason: str, end_ms: int, by: str) -> bool:
    """Ends a RUNNING run whose process is gone as KILLED, at ``end_ms`` (its last sign of life), tagged why
    (``stale.reason``, and ``error`` when it has none: what the report lists) and by whom (``stale.ended_by``).
    Read again first: a process that ended its run and exited between the listing and the pid check is gone, but
    its run's end stands (False)."""
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    if run.info.status != "RUNNING":
        return False
    tags = {STALE_REASON: reason, "stale.ended_by": by}
    if "error" not in run.data.tags:
        tags["error"] = f"stale: {reason}"
    for k, v in redact(tags).items():
        client.set_tag(run_id, k, v)
    client.set_terminated(run_id, "KILLED", end_time=int(end_ms))
    return True


def mark_replaced(uri: str, experiment_id: str, key: str, value: str, run_id: str) -> list[str]:
    """Tags ``stale.replaced_by=run_id`` on the runs with tag ``key == value`` that were ended as stale and name no
    replacement yet (a configuration's ``config_digest``, a sweep's ``sweep_digest``); returns their ids."""
    client = MlflowClient(uri)
    try:
        found = client.search_runs([experiment_id], f"tags.{key} = '{value}' and attributes.status = 'KILLED'")
        replaced = [r.info.run_id for r in found if r.info.run_id != run_id and STALE_REASON in r.data.tags
                    and REPLACED_BY not in r.data.tags]
        for old in replaced:
            client.set_tag(old, REPLACED_BY, run_id)
    except STORE_ERRORS as e:  # a pointer between two records: not worth failing the new run for
        log.warning("could not name run %s as the replacement of this configuration's stale runs (%s: %s)", run_id,
                    type(e).__name__, str(e)[:200])
        return []
    return replaced


@contextmanager
def global_uri(uri: str):
    """MLflow's fluent and model calls (log_model, load_model, resolving ``models:/`` in the registry) read the
    global tracking URI, not a client's: point it at ``uri`` for the call, then back. ``set_tracking_uri`` also
    writes $MLFLOW_TRACKING_URI (so that subprocesses inherit it); that is restored exactly too, or a later run
    of the same process, or a child, would take it for the user's choice."""
    previous, env = mlflow.get_tracking_uri(), os.environ.get("MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(previous)
        if env is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = env


def register_model(uri: str, run_id: str, name: str, description: str, alias: str = "best") -> int:
    """Registers the run's logged model ``model`` as a new version of ``name`` and points ``alias`` at it
    (aliases, not the deprecated stages); returns the version number."""
    client = MlflowClient(uri)
    try:
        client.get_registered_model(name)
    except MlflowException as e:
        if e.error_code != "RESOURCE_DOES_NOT_EXIST":
            raise
        client.create_registered_model(name, description="depthbench depth models: RGB (B,3,228,304) in [0,1] "
                                                          "→ depth (B,1,55,74) in the run's units")
    models = client.search_logged_models([client.get_run(run_id).info.experiment_id],
                                         filter_string=f"source_run_id = '{run_id}' AND name = 'model'")
    if not models:
        raise DepthbenchError(f"run {run_id} has no logged model named 'model' (runs before models were logged have "
                              f"only checkpoints/final.pt): rerun its configuration, or pick another run.")
    with global_uri(uri):
        version = client.create_model_version(name, models[0].model_uri, run_id=run_id, description=description,
                                              model_id=models[0].model_id)
    client.set_registered_model_alias(name, alias, version.version)
    return int(version.version)


def load_model(model_uri: str, uri: str):
    """``mlflow.pytorch.load_model(model_uri)`` against the store ``uri`` (a torch.export module, exported in eval
    mode: BatchNorm uses its running statistics); a DepthbenchError naming the URI when it does not resolve."""
    db = sqlite_path(uri)
    if db is not None and not db.is_file():  # MLflow would create an empty store and then not find the model
        raise DepthbenchError(f"no MLflow store at {uri} to resolve {model_uri} in: run from the directory the runs "
                              f"were made in, or pass --tracking-uri sqlite:////abs/path/mlflow.db (or a server URL).")
    try:
        with global_uri(uri):
            return mlflow.pytorch.load_model(model_uri)
    except Exception as e:  # MlflowException, OSError, a wrong flavor: all mean "not a model this store holds"
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        raise DepthbenchError(
            f"cannot load the model {model_uri} from {uri} ({type(e).__name__}: {first}): pass runs:/<run id>/model "
            f"of a FINISHED run (the UI's run page shows its id), models:/<name>@best after python -m "
            f"depthbench.report --register <name>, and --tracking-uri when the store is not ./mlflow.db."
        ) from None


def model_origin(model_uri: str, uri: str) -> dict:
    """Where a model URI that ``load_model`` resolved comes from: ``model_id`` (its LoggedModel), ``run_id`` (the run
    that logged it), and that run's ``params`` and ``tags`` (empty when unknown). ``runs:/<id>/<name>``,
    ``models:/<model id>``, ``models:/<name>@<alias>`` and ``models:/<name>/<version>`` are understood."""
    client = MlflowClient(uri)
    model_id = run_id = None
    try:
        if model_uri.startswith("runs:/"):
            run_id, _, name = model_uri[len("runs:/"):].partition("/")
            found = client.search_logged_models([client.get_run(run_id).info.experiment_id],
                                                filter_string=f"source_run_id = '{run_id}' AND name = '{name}'")
            model_id = found[0].model_id if found else None
        elif model_uri.startswith("models:/"):
            ref = model_uri[len("models:/"):]
            if "@" in ref:
                version = client.get_model_version_by_alias(*ref.split("@", 1))
            elif "/" in ref:
                version = client.get_model_version(*ref.split("/", 1))
            else:
                version = None
                logged = client.get_logged_model(ref)
                model_id, run_id = logged.model_id, logged.source_run_id
            if version is not None:  # a version made from a LoggedModel has source models:/<model id> (model_id may be unset)
                source = str(version.source or "")
                model_id = getattr(version, "model_id", None) or (source[len("models:/"):] if source.startswith(
                    "models:/m-") else None)
                run_id = version.run_id
        run = client.get_run(run_id) if run_id else None
    except STORE_ERRORS as e:  # the model loaded, so its origin is a record, not a reason to stop
        log.warning("cannot trace %s to the run that logged it (%s: %s)", model_uri, type(e).__name__, str(e)[:200])
        return {"model_id": model_id, "run_id": run_id, "params": {}, "tags": {}}
    return {"model_id": model_id, "run_id": run_id, "params": dict(run.data.params) if run else {},
            "tags": dict(run.data.tags) if run else {}}


def attach(uri: str, run_id: str, paths: list[Path], folder: str, description: str | None = None) -> None:
    """Files or folders uploaded under ``folder/`` of a run's artifacts, after it ended (a sweep's report, Hydra's
    job log and ``.hydra/``); ``description`` replaces the run's. A store that refuses is warned about, not raised:
    the files stay on disk."""
    client = MlflowClient(uri)
    redact_files(paths)
    try:
        for path in paths:
            if Path(path).is_dir():
                client.log_artifacts(run_id, str(path), f"{folder}/{Path(path).name}")
            elif Path(path).is_file():
                client.log_artifact(run_id, str(path), folder)
        if description is not None:
            client.set_tag(run_id, DESCRIPTION_TAG, redact(description))
    except STORE_ERRORS as e:
        if (refused := auth_error(uri, e)) is not None:
            log.error("%s The files stay on disk: %s", refused, ", ".join(map(str, paths)))
            return
        log.warning("could not attach %s to run %s (%s: %s); they stay on disk", ", ".join(map(str, paths)), run_id,
                    type(e).__name__, str(e)[:200])


def git_info() -> dict[str, str]:
    """The commit of the clone this package runs from; none for an installed wheel (site-packages is no clone of
    depthbench, though it may sit inside some other repository)."""
    def git(*args: str) -> str:
        if not (PROJECT_ROOT / "pyproject.toml").is_file():
            return ""
        try:
            return subprocess.run(["git", *args], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=5,
                                  check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {MLFLOW_GIT_COMMIT: commit, "git_dirty": str(dirty).lower()}


def source_tags() -> dict[str, str]:
    """Who ran what from which commit. MLflow's own context providers (``resolve_tags``: what ``mlflow.start_run``
    sets) give ``mlflow.user`` ($MLFLOW_TRACKING_USERNAME, else the login), ``mlflow.source.type``, the git commit,
    branch and remote of the checkout holding ``sys.argv[0]``, and $MLFLOW_RUN_CONTEXT's tags.

    Ours only where MLflow's fall short: ``mlflow.source.name`` (MLflow's is ``sys.argv[0]``, i.e.
    ``depthbench/__main__.py``, or in a joblib or submitit worker the launcher's own module); the commit of this
    package's checkout, which the report prints, where MLflow found none or another repository's (a worker's or
    pytest's ``sys.argv[0]`` lies outside it), dropping that repository's branch and remote; ``git_dirty``, the
    command and torch's version, which MLflow has no tag for."""
    tags = resolve_tags()
    ours = git_info()
    if tags.get(MLFLOW_GIT_COMMIT) != ours[MLFLOW_GIT_COMMIT]:
        for key in (MLFLOW_GIT_BRANCH, MLFLOW_GIT_REPO_URL):
            tags.pop(key, None)
    return {**tags, MLFLOW_SOURCE_NAME: "python -m depthbench", **ours,
            "command": redact(" ".join(["python -m depthbench", *sys.argv[1:]])), "torch_version": torch.__version__,
            "depthbench_version": depthbench.__version__}


class _Reweighted:
    """The ``flavor`` ``Model.log`` saves a snapshot model with: the run's final model as MLflow saved it
    (``saved``: its folder, downloaded), with ``weights`` put into ``program``, the final model's torch.export
    graph, as ``data/model.pt2``, and without the final model's input example. The graph of an exported program
    does not depend on its weights (parameters and buffers are its inputs), so this is what exporting the
    snapshot would write, at the cost of a file write."""

    __name__ = "mlflow.pytorch"  # the flavor the MLmodel names; Model.log reads it

    def __init__(self, saved: str, program, weights: dict[str, torch.Tensor]) -> None:
        self.saved, self.program, self.weights = Path(saved), program, weights
        if set(weights) != set(program.state_dict):  # e.g. tied weights: refused rather than half swapped
            raise ValueError(f"the snapshot's weights ({len(weights)}) are not the exported program's "
                             f"({len(program.state_dict)})")

    def save_model(self, path: str, mlflow_model: mlflow.models.Model) -> None:
        template = mlflow.models.Model.load(self.saved / "MLmodel")
        example = (template.saved_input_example_info or {}).get("artifact_path")
        skip = {"MLmodel", "model.pt2", example, "serving_input_example.json"}
        shutil.copytree(self.saved, path, ignore=lambda _, names: [n for n in names if n in skip])
        state = self.program.state_dict
        for k, v in self.weights.items():
            v = v.detach().to("cpu", torch.float32 if v.is_floating_point() else v.dtype).contiguous()
            state[k] = torch.nn.Parameter(v, requires_grad=False) if isinstance(state[k], torch.nn.Parameter) else v
        torch.export.save(self.program, os.path.join(path, "data", "model.pt2"))
        mlflow_model.flavors, mlflow_model.signature = template.flavors, template.signature
        mlflow_model.model_size_bytes = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
        mlflow_model.save(os.path.join(path, "MLmodel"))


def is_pruned(run) -> bool:
    """A run a search's pruner stopped early (KILLED by design, counted apart from failures)."""
    return run.data.tags.get(PRUNED_TAG) == "true"


class RunTracker:
    """One MLflow run for one job, as a context manager.

    On exit the buffered metrics are written and the run ends FINISHED, FAILED (any exception; the
    error goes into the ``error`` tag and ``error.txt``) or KILLED (Ctrl-C / SIGTERM).

    ``run_id`` reopens an existing run (a resume): metric steps it already holds are not written
    again. With ``spool_dir``, a write the store refuses (server down, SQLite locked) goes to a
    local spool instead of failing the run; the spool is replayed at the end when the store is back.
    """

    def __init__(self, uri: str, experiment: str, run_name: str, tags: dict[str, str] | None = None,
                 flush_seconds: float = 5.0, run_id: str | None = None, spool_dir: Path | None = None,
                 system_metrics: float | None = None, heartbeat: float | None = process.DEFAULT_HEARTBEAT) -> None:
        self.uri, self.experiment, self.run_name = uri, experiment, run_name
        self.extra_tags = dict(tags or {})
        self.flush_seconds = flush_seconds
        self.client = MlflowClient(uri)
        self.run_id: str | None = run_id
        self.resumed = run_id is not None
        self.spool_dir = spool_dir
        self.spool: Spool | None = None
        self._last_step: dict[str, int] = {}  # on resume: per key, the last step the store holds
        self._down_until = 0.0  # the store failed: until then writes go straight to the spool
        self._buffer: list[Metric] = []
        self._last_flush = time.monotonic()
        self.logging_seconds = 0.0  # time spent inside MLflow calls, reported at the end
        self.model_seconds = 0.0  # logging models (after training, outside the loop; not in logging_seconds)
        self.system_metrics = system_metrics  # seconds between MLflow's system/* samples; None: none
        self._monitor = None
        self.heartbeat = heartbeat  # seconds between two process.heartbeat tags; None: none (a run left as killed)
        self._heartbeat: Heartbeat | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> "RunTracker":
        self.experiment_id = exp_id = ensure_experiment(self.uri, self.experiment)
        # who runs it (host, pid, start time, heartbeat): depthbench.stale ends it KILLED once that process is gone
        tags = redact({MLFLOW_RUN_NAME: self.run_name, **source_tags(), **self.extra_tags, **process.identity_tags()})
        parent = os.environ.get(PARENT_ENV)
        if parent:  # a resumed run moves to the sweep that continues it, so that parent lists every job
            tags[MLFLOW_PARENT_RUN_ID] = parent
        try:
            if self.resumed:
                self._reopen(tags)
            else:
                self.run_id = self.client.create_run(exp_id, run_name=self.run_name, tags=tags).info.run_id
        except STORE_ERRORS as e:
            raise _store_error(self.uri, e, self.experiment) from None
        if self.spool_dir is not None:
            self.spool = Spool(self.spool_dir, self.uri, self.run_id)
        log.info("MLflow run %s (%s) in store %s%s", self.run_name, self.run_id, self.uri,
                 " (resumed)" if self.resumed else "")
        if self.system_metrics:
            self._start_system_metrics()
        if self.heartbeat:
            self._heartbeat = Heartbeat(self.uri, self.run_id, self.heartbeat).start()
        return self

    def _start_system_metrics(self) -> None:
        """MLflow's own system-metrics monitor (what ``mlflow.start_run(log_system_metrics=True)`` starts; this class
        writes through a client, not the fluent run): a thread that samples CPU, memory, disk, network and, with
        nvidia-ml-py, NVIDIA GPUs every ``system_metrics`` seconds into ``system/*`` metrics, continuing a resumed
        run's steps. It stops by itself when the store stops answering, so a spooled run goes on without it."""
        try:
            from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor
        except ImportError as e:  # psutil: a dependency of depthbench, not of mlflow
            log.warning("no system metrics for run %s (%s): pip install psutil, or tracking.system_metrics=false",
                        self.run_id, e)
            return
        # MLflow's monitor prefers $MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL to its argument; that variable is already
        # tracking.system_metrics_interval's default, so the config's value (what the run logs as a param) is the one
        env = os.environ.get(SAMPLING_ENV)
        os.environ[SAMPLING_ENV] = str(float(self.system_metrics))
        try:
            self._monitor = SystemMetricsMonitor(self.run_id, sampling_interval=float(self.system_metrics),
                                                 resume_logging=self.resumed, tracking_uri=self.uri)
        finally:
            if env is None:
                del os.environ[SAMPLING_ENV]
            else:
                os.environ[SAMPLING_ENV] = env
        self._monitor.start()

    def _reopen(self, tags: dict[str, str]) -> None:
        try:
            run = self.client.get_run(self.run_id)
        except MlflowException:
            run = None
        if run is None or run.info.lifecycle_stage != "active":
            raise DepthbenchError(f"the checkpoint belongs to MLflow run {self.run_id}, which {self.uri} does not hold "
                                  f"(deleted, or another store): run with resume=false to start a new run.")
        for key in run.data.metrics:  # what was logged after the checkpoint is already there
            self._last_step[key] = max(m.step for m in self.client.get_metric_history(self.run_id, key))
        if "error" in run.data.tags:  # the stop that this resume repairs: kept, but no longer the run's error
            self.client.set_tag(self.run_id, "error.before_resume", run.data.tags["error"])
            self.client.delete_tag(self.run_id, "error")
        for k, v in tags.items():  # this process' identity first: a RUNNING run with a dead pid would be ended as stale
            self.client.set_tag(self.run_id, k, v)
        for k in (STALE_REASON, "stale.ended_by"):  # it was ended as stale (a kill -9 after its checkpoint): it lives
            if k in run.data.tags:
                self.client.delete_tag(self.run_id, k)
        self.client.update_run(self.run_id, status="RUNNING")

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._heartbeat is not None:
            self._heartbeat.stop()
        if self._monitor is not None and (self.spool is None or time.monotonic() >= self._down_until):
            self._monitor.finish()  # its last samples, while the run is RUNNING; with the store down it ends alone
        flush_error = None
        try:
            self.flush(force=True)
        except Exception as e:  # keep the original error visible; report this one too
            log.error("could not write the last metrics to %s: %s", self.uri, e)
            flush_error = e
        error = exc if exc_type is not None else flush_error
        status, tags = "FINISHED", {"logging_seconds": f"{self.logging_seconds:.3f}",
                                    "model_logging_seconds": f"{self.model_seconds:.3f}"}
        message = None
        if isinstance(error, TrialPruned):  # stopped by the search, not broken: KILLED (not a result), tagged why
            status = "KILLED"
            tags.update({PRUNED_TAG: "true", "search.pruned_epoch": str(error.epoch), "search.pruned_step": str(error.step)})
        elif error is not None:
            status = "KILLED" if isinstance(error, KeyboardInterrupt) else "FAILED"
            tags["error"] = redact(f"{type(error).__name__}: {error}")[:5000]
            # the tag is the one-line reason; error.txt adds where it came from
            message = redact(tags["error"] + "\n\n" + "".join(traceback.format_exception(error)))
        kept = self._end(status, tags, message)
        if exc_type is None and flush_error is not None:
            raise flush_error  # a run whose metrics were not all written must not look successful
        if exc_type is None and kept is not None:
            raise kept  # the run trained, but its record is incomplete until the spool is replayed
        return False

    def _end(self, status: str, tags: dict[str, str], message: str | None) -> DepthbenchError | None:
        """Replays the spool if there is one, then ends the run; with the store still down, spools the end too."""
        try:
            if self.spool is not None and self.spool.exists():
                counts = replay(self.spool.path)
                log.info("the store is back: replayed %s", counts)
            if message is not None:
                self.client.log_text(self.run_id, message, "error.txt")
            revive(self.client, self.run_id, reopen=False)  # ended as stale by a heartbeat that came late: not so
            for k, v in tags.items():
                self.client.set_tag(self.run_id, k, v)
            self.client.set_terminated(self.run_id, status)
            return None
        except STORE_ERRORS as e:
            if (refused := auth_error(self.uri, e, self.experiment)) is not None:  # not spooled: it would be refused again
                log.error("run %s could not be marked %s either: the server refuses this user (it stays RUNNING "
                          "until someone with EDIT on the experiment ends it)", self.run_id, status)
                return refused
            if self.spool is None:
                raise
            if message is not None:
                self._spool_text(message, "error.txt")
            self.spool.end(status, tags)
            error = DepthbenchError(
                f"the MLflow store {self.uri} cannot be written ({type(e).__name__}), so run {self.run_id} is not "
                f"marked {status} there yet. Nothing is lost: its unwritten metrics, artifacts and final status are "
                f"kept in {self.spool.path} (with {self.spool.files}/); once the store answers again, run "
                f"`{self.spool.command()}`."
            )
            log.error("%s", error)
            return error

    # -- what a run logs -------------------------------------------------------------------------
    def log_params(self, params: dict[str, str]) -> None:
        items = [Param(k, redact(str(v))[:6000]) for k, v in params.items()]  # MLflow caps a param at 6000 chars
        for i in range(0, len(items), 100):  # and a batch at 100 params
            self._timed(self.client.log_batch, self.run_id, params=items[i : i + 100])

    def set_tags(self, tags: dict[str, str]) -> None:
        for k, v in tags.items():
            self._timed(self.client.set_tag, self.run_id, k, redact(str(v)))

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        ts = int(time.time() * 1000)
        self._buffer.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items()
                            if int(step) > self._last_step.get(k, -1))  # a resume recomputes these: skip them
        if len(self._buffer) >= BATCH_LIMIT:
            self.flush(force=True)

    def flush(self, force: bool = True) -> None:
        if not self._buffer or (not force and time.monotonic() - self._last_flush < self.flush_seconds):
            return
        while self._buffer:
            chunk = self._buffer[:BATCH_LIMIT]
            self._write(lambda: self.client.log_batch(self.run_id, metrics=chunk), lambda: self.spool.metrics(chunk))
            del self._buffer[: len(chunk)]  # only what was written (or spooled) leaves the buffer
        self._last_flush = time.monotonic()

    def log_figure(self, fig, path: str) -> None:
        try:
            self._artifact(path, lambda local: fig.savefig(local))
        finally:
            plt.close(fig)

    def log_dict(self, data, path: str) -> None:
        self._timed(self.client.log_dict, self.run_id, redact(data), path)

    def log_text(self, text: str, path: str) -> None:
        self._artifact(path, lambda local: Path(local).write_text(redact(text), encoding="utf-8"))

    def _spool_text(self, text: str, path: str) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            local = os.path.join(tmp, os.path.basename(path))
            Path(local).write_text(text, encoding="utf-8")
            self.spool.artifact(local, os.path.dirname(path) or None)

    def log_dataset(self, indices: np.ndarray, name: str, source: str, context: str) -> None:
        """Dataset lineage in the run's inputs: which frames (by index) of which source, with a digest."""
        with warnings.catch_warnings():  # a local path matches MLflow's local-artifact source twice; harmless
            warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted")
            ds = mlflow.data.from_numpy(np.asarray(indices), source=source, name=name)
        tags = [InputTag(MLFLOW_DATASET_CONTEXT, context)]
        inputs = [DatasetInput(ds._to_mlflow_entity(), tags)]
        try:
            self._timed(self.client.log_inputs, self.run_id, inputs)
        except MlflowException as e:
            # MLflow's SQL store looks the dataset up, then inserts it: parallel jobs (launcher=joblib) logging the
            # same frames at once can both miss it, and the later insert breaks the datasets' unique key (seen on
            # SQLite). Once more finds the dataset the other job stored and links it to this run.
            if "unique" not in str(e).lower():
                raise
            self._timed(self.client.log_inputs, self.run_id, inputs)

    def log_origin(self, model_id: str | None = None, folder: tuple[str, str, str] | None = None) -> None:
        """What an evaluation scored, in the run's inputs: the LoggedModel ``model_id`` (the UI links the two), or a
        folder of predictions as a dataset ``(name, digest of its files, path)``."""
        models = [LoggedModelInput(model_id)] if model_id else None
        datasets = None
        if folder is not None:
            name, digest, path = folder
            entity = Dataset(name=name, digest=digest, source_type="local", source=json.dumps({"uri": path}))
            datasets = [DatasetInput(entity, [InputTag(MLFLOW_DATASET_CONTEXT, "predictions")])]
        if models or datasets:
            self._timed(self.client.log_inputs, self.run_id, datasets=datasets, models=models)

    def log_models(self, model: torch.nn.Module, example: torch.Tensor, step: int,
                   snapshots: list[tuple[str, int, dict]] = ()) -> str | None:
        """``model`` as the run's MLflow LoggedModel ``model`` at ``step``, and each ``(name, step, weights)`` of
        ``snapshots`` as one more at its step (the run's metrics at a model's step are linked to it, so
        ``search_logged_models`` ranks them); returns the final model's ``models:/`` URI, or None when the store
        refused it (the run goes on: final.pt has the weights).

        The final model goes through ``mlflow.pytorch.log_model`` with torch.export (``pt2``: a graph of aten
        operators and the weights, so loading it needs torch and mlflow but not depthbench), its signature and
        ``example`` (≥ 2 frames, so the batch size stays dynamic) as its input example. A snapshot is the same
        exported graph holding the snapshot's weights, in a copy of the final model's folder (same flavors,
        signature and requirements) without the input example: one export per run instead of one per model, and no
        multi-MB JSON example per snapshot (scripts/model_logging_cost.py measures it). Each is a CPU, fp32 copy, so
        it loads on any machine. MLflow's serving check is skipped: it reloads and reruns the model, doubling the
        cost, and the tests load the models in a fresh process instead.
        """
        self.flush(force=True)  # the metrics at each step must be in the store to be linked to its model
        if self.spool is not None and time.monotonic() < self._down_until:  # a model is not spooled: too large
            log.warning("the store is down: the models of run %s are not logged (checkpoints/final.pt, spooled, keeps "
                        "the final weights)", self.run_id)
            return None
        tic = time.perf_counter()
        model = copy.deepcopy(model).to("cpu", torch.float32, memory_format=torch.contiguous_format).eval()
        example = example.detach().to("cpu", torch.float32)
        name = "model"
        try:
            with torch.no_grad():  # shapes and dtypes only: a forward on the meta device computes nothing
                out = copy.deepcopy(model).to("meta")(example.to("meta"))
            signature = infer_signature(example.numpy(), np.empty(tuple(out.shape), np.float32))
            # every model of the run carries its params (MLflow caps one at 6000 chars)
            params = {k: v[:6000] for k, v in self.client.get_run(self.run_id).data.params.items()}
            final = self._log_model(name, step, params, mlflow.pytorch.log_model, pytorch_model=model,
                                    signature=signature, input_example=example.numpy(), serialization_format="pt2",
                                    validate_serving_input=False, pip_requirements=[
                                        f"torch=={torch.__version__.split('+')[0]}", f"mlflow=={mlflow.__version__}"])
            if snapshots:
                program = torch.export.export(model, (example,), dynamic_shapes=({0: torch.export.Dim.AUTO},))
                with tempfile.TemporaryDirectory() as tmp, global_uri(self.uri):
                    saved = mlflow.artifacts.download_artifacts(artifact_uri=final.artifact_path, dst_path=tmp)
                    for name, snap_step, weights in snapshots:
                        self._log_model(name, snap_step, params, mlflow.models.Model.log, artifact_path=None,
                                        flavor=_Reweighted(saved, program, weights))
        except Exception as e:  # a store that refuses, or a model torch.export cannot trace: the run's results stand
            if (refused := auth_error(self.uri, e, self.experiment)) is not None:
                raise refused from None
            log.warning("could not log model %s of run %s (%s: %s); its weights are in the run's checkpoints/final.pt",
                        name, self.run_id, type(e).__name__, str(e)[:200])
            if not isinstance(e, STORE_ERRORS):  # the store answers: say on the run why it has no model
                self.set_tags({f"model_error.{name}": f"{type(e).__name__}: {e}"[:5000]})
            return None
        finally:
            self.model_seconds += time.perf_counter() - tic
        return final.model_uri

    def _log_model(self, name: str, step: int, params: dict[str, str], log_model, **kwargs):
        """``log_model`` (``mlflow.pytorch.log_model``, or the ``Model.log`` it calls) of one LoggedModel of this run
        at ``step``, with the run's ``params``."""
        # created here: Model.log alone would file it under the global active experiment (Default), not the run's
        logged = self.client.create_logged_model(self.experiment_id, name, source_run_id=self.run_id, params=params)
        with global_uri(self.uri):
            return log_model(name=name, model_id=logged.model_id, run_id=self.run_id, step=int(step), **kwargs)

    def log_state(self, state: dict, path: str) -> None:
        """``torch.save`` to a temp file, then upload as an artifact at ``path`` (e.g. checkpoints/final.pt)."""
        self._artifact(path, lambda local: torch.save(state, local))

    def _artifact(self, path: str, write) -> None:
        """``write(local_file)``, then upload it to ``path`` in the run's artifacts (or spool it)."""
        folder, name = os.path.split(path)
        with tempfile.TemporaryDirectory() as tmp:
            local = os.path.join(tmp, name)
            write(local)
            self._write(lambda: self.client.log_artifact(self.run_id, local, folder or None),
                        lambda: self.spool.artifact(local, folder or None))

    def _write(self, call, spool) -> None:
        """``call()`` against the store; if the store fails (after MLflow's own retries), ``spool()`` instead."""
        if self.spool is not None and time.monotonic() < self._down_until:
            spool()
            return
        try:
            self._timed(call)
        except STORE_ERRORS as e:
            if self.spool is None:
                raise
            if not self.spool.exists():
                log.warning("the MLflow store %s does not take writes (%s: %s); training goes on and what it logs "
                            "is kept in %s until the store is back", self.uri, type(e).__name__, str(e)[:200],
                            self.spool.path)
            self._down_until = time.monotonic() + RETRY_SECONDS
            spool()

    def _timed(self, fn, *args, **kwargs):
        tic = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        except STORE_ERRORS as e:  # a refusal ends the job at once (never spooled): see auth_error
            if (refused := auth_error(self.uri, e, self.experiment)) is not None:
                raise refused from None
            raise
        finally:
            self.logging_seconds += time.perf_counter() - tic
