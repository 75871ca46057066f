"""The store: where runs go (``resolve_uri``), whether it answers and takes writes (``check_store``), its experiment
(``ensure_experiment``), the errors it raises (``STORE_ERRORS``, ``auth_error``) and the credentials it is given."""
from __future__ import annotations

import logging
import os
import re
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import unquote, urlparse

import mlflow
import numpy as np
import requests
import sqlalchemy.exc
from mlflow.exceptions import MlflowException, RestException
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.safe_io import probe_writable
from depthbench.tracking.redaction import CREDENTIAL_ENV, MOVED_WARNING, credentials_to_env, redact

if TYPE_CHECKING:
    from depthbench.config.schema import Tracking

__all__ = ["STORE_ERRORS", "HTTP_DEFAULTS", "EXPERIMENT_KIND", "CREDENTIAL_ENV", "DB_FILE", "PARAM_LIMIT", "auth_error",
           "sqlite_path", "local_artifacts", "logged_value", "resolve_uri", "user_tags", "short_retries",
           "existing_store", "check_store", "store_error", "ensure_experiment", "global_uri"]

log = logging.getLogger(__name__)
# what a store that is down or locked raises; a write failing so is spooled, not fatal
STORE_ERRORS = (MlflowException, OSError, requests.RequestException, sqlalchemy.exc.SQLAlchemyError)
# MLflow retries a failed HTTP call 7 times over ~2 minutes by default; a run retries itself (runs.RETRY_SECONDS)
HTTP_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                 "MLFLOW_HTTP_REQUEST_TIMEOUT": "10"}
# the experiment tag MLflow 3's UI reads to open an experiment in its model-training view instead of GenAI's
# (the UI's values: genai_development, custom_model_development, ...)
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
DB_FILE = "mlflow.db"  # the SQLite file of a command given no --tracking-uri (tracking=sqlite names its own db_file)
PARAM_LIMIT = 6000  # characters of one param value MLflow keeps: it cuts a longer one, with a warning only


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
    """``redaction.credentials_to_env``, and from the first URI that carried credentials on, every log record of the
    process redacted and a warning saying where they are taken from now."""
    clean = credentials_to_env(uri)
    if clean != uri and not getattr(logging.getLogRecordFactory(), "redacts", False):  # once a process
        _redacting_records()
        log.warning("%s", MOVED_WARNING.format(uri=clean))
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
               "depthbench.tracking.server grant), in the environment rather than in the URI")
    else:
        fix = (f"that user may read but not write {exp}: ask its owner or the server's admin for EDIT (python -m "
               "depthbench.tracking.server grant --experiment NAME --owners USER), or log to an experiment you own "
               f"with tracking.experiment=NAME")
    return DepthbenchError(f"the MLflow tracking server {redact(uri)} refused {_user()} (HTTP {code}{where}): {fix}. "
                           f"Nothing was spooled or retried: a refused login or permission is not an outage.")


def local_artifacts(artifact_uri: str | None) -> Path | None:
    """The folder of a run's artifacts when it is on this machine (``file:`` or a plain path); None for a server's."""
    parsed = urlparse(artifact_uri or "")
    return Path(unquote(parsed.path)) if parsed.scheme in ("file", "") and artifact_uri else None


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


def resolve_uri(tracking: Tracking | str | None) -> str:
    """Where runs go. ``tracking``: a job's typed tracking group (its ``uri``, and ``db_file`` for tracking=sqlite), or
    a command's ``--tracking-uri`` (None: not given; the file is then ``./mlflow.db``). The URI as given, else
    ``$MLFLOW_TRACKING_URI`` when set (what every MLflow user sets), else ``sqlite:///<abs launch dir>/<db_file>``.

    A relative sqlite path would land in each job's working directory; an absolute one keeps every
    run of a sweep in one store that ``mlflow ui`` started in the launch directory finds.
    """
    uri = (tracking if tracking is None or isinstance(tracking, str) else tracking.uri) or \
        os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        uri = _credentials_to_env(uri)
        if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
            uri = "sqlite:///" + str(sqlite_path(uri).resolve())
        return uri
    db_file = getattr(tracking, "db_file", None) or DB_FILE  # tracking=server names no file (its uri is required)
    return "sqlite:///" + str(Path(db_file).resolve())


def user_tags(tracking: Tracking) -> dict[str, str]:
    """``tracking.tags``: the user's own tags of every run and sweep parent (ours win where a key is both)."""
    return {str(k): str(v) for k, v in (tracking.tags or {}).items()}


def short_retries() -> None:
    """MLflow's HTTP retries cut to ``HTTP_DEFAULTS`` for the rest of the process, unless the user set them: a server
    that is down costs seconds, not MLflow's two minutes of retries."""
    for key, value in HTTP_DEFAULTS.items():
        os.environ.setdefault(key, value)


def existing_store(uri: str, purpose: str = "") -> None:
    """Refuses a ``sqlite:///`` store whose file does not exist, where only reading it makes sense: MLflow would
    silently create an empty one. ``purpose``: what the store was wanted for, for the message."""
    if (db := sqlite_path(uri)) is not None and not db.is_file():
        raise DepthbenchError(f"no MLflow store at {uri}{purpose}: run from the directory the runs were made in (it "
                              f"holds {DB_FILE}), or pass --tracking-uri sqlite:////abs/path/mlflow.db (or "
                              f"http://host:port for a server).")


def check_store(uri: str) -> None:
    """Fails within seconds, saying what to do, when the store cannot be reached or written.

    Runs before a job opens its run. For a server it also sets short HTTP retries for the rest
    of the process (unless the user set them): a mid-run outage then costs seconds, not minutes.
    """
    if uri.startswith(("http://", "https://")):
        short_retries()
        saved = {k: os.environ.get(k) for k in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT")}
        os.environ.update(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT="5")
        try:
            MlflowClient(uri).search_experiments(max_results=1)
        except RestException as e:
            if e.get_http_status_code() < 500:
                raise store_error(uri, e) from None
            # it answered, with its own failure: most often its backend database is down or gone
            raise DepthbenchError(
                f"the MLflow tracking server {uri} answers but cannot read its store "
                f"({' '.join(str(e).split())[:300]}): check the database its --backend-store-uri names (is it running, "
                f"does it exist?) and the server's log, restart the server, or use a local store: tracking=sqlite."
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


def store_error(uri: str, e: Exception, experiment: str | None = None) -> DepthbenchError:
    """The one-paragraph error for a store that cannot be opened or written (``auth_error``'s for a refusal)."""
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
        raise store_error(uri, e, name) from None
    if exp.lifecycle_stage != "active":
        raise DepthbenchError(f"MLflow experiment {name!r} in {uri} is deleted: restore it (mlflow experiments restore "
                              f"--experiment-id {exp.experiment_id}) or choose another name with "
                              "tracking.experiment=….")
    if EXPERIMENT_KIND[0] not in exp.tags:  # made before the tag was set (or by hand): the UI would open GenAI's view
        try:
            client.set_experiment_tag(exp.experiment_id, *EXPERIMENT_KIND)
        except STORE_ERRORS as e:
            raise store_error(uri, e, name) from None
    return exp.experiment_id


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

