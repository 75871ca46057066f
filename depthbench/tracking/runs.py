"""One job's MLflow run (``RunTracker``), and what is read or added to a run after it ended.

Runs are written through ``MlflowClient`` only, never through ``mlflow.start_run``'s global "active run", so a
failed job cannot leak an active run into the next job of a sweep. Per-step metrics are buffered and written with
``log_batch``; the buffer is flushed at the end of each epoch (at most every few seconds) and always before the run
is closed, success or not.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import mlflow.data
import numpy as np
import torch
from mlflow.entities import Dataset, DatasetInput, InputTag, LoggedModelInput, Metric, Param
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT, MLFLOW_RUN_NAME

from depthbench.tracking import process
from depthbench.errors import DepthbenchError, TrialPruned
from depthbench.safe_io import disk_full, disk_full_error
from depthbench.tracking.redaction import redact, redact_files
from depthbench.tracking import models
from depthbench.tracking.heartbeat import ENDING, STALE_REASON, Heartbeat, end_own_run, revive
from depthbench.tracking.parent import PARENT_TAG, PRUNED_TAG, parent_from_env
from depthbench.tracking.provenance import source_tags
from depthbench.tracking.spool import BATCH_LIMIT, SPOOL_ERROR, Spool, replay
from depthbench.tracking.store import (PARAM_LIMIT, STORE_ERRORS, auth_error, ensure_experiment, local_artifacts,
                                       store_error)

__all__ = ["KIND_TAG", "DESCRIPTION_TAG", "LONG_PARAMS", "search_runs", "only_run", "find_finished_run", "finished_run",
           "attach", "RunTracker"]

log = logging.getLogger(__name__)
KIND_TAG = "depthbench.kind"  # "evaluation" on a run of python -m depthbench.evaluate (a training run has none)
DESCRIPTION_TAG = "mlflow.note.content"  # what the UI shows as a run's (or a model version's) description
RETRY_SECONDS = 30.0  # after a failed write, later writes go straight to the spool this long
CAUSE_TAG = "error.cause"  # "disk full" on a run that failed because a disk was: queryable beside the error itself
# what a run stopped by a full store disk can do once there is room
ROOM = ("point tracking.uri (or tracking.db_file) at a store on a disk with room, or run the same command with "
        "resume=true once there is room (it continues from the last checkpoint)")
LONG_PARAMS = "params_whole.json"  # the whole value of each param longer than MLflow keeps (RunTracker.log_params)
SAMPLING_ENV = "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL"  # tracking.system_metrics_interval's default (conf/tracking)


def search_runs(uri: str, experiment: str, filter_string: str = "", order_by: list[str] | None = None,
                max_results: int = 1000) -> list:
    """The runs of ``experiment`` that match ``filter_string`` (MLflow's syntax); none when it does not exist."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    return list(client.search_runs([exp.experiment_id], filter_string, max_results=max_results, order_by=order_by))


def only_run(uri: str):
    """The one run of a store that holds one (a benchmark's fresh store)."""
    client = MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    if len(runs) != 1:
        raise DepthbenchError(f"expected one run in {uri}, found {len(runs)}")
    return runs[0]


def find_finished_run(uri: str, experiment: str, digest: str):
    """The latest FINISHED run of this configuration (tag ``config_digest``) in the store, or None."""
    runs = search_runs(uri, experiment, f"tags.config_digest = '{digest}' and attributes.status = 'FINISHED'",
                       order_by=["attributes.end_time DESC"], max_results=1)
    return runs[0] if runs else None


def finished_run(uri: str, run_id: str):
    """Run ``run_id`` if the store holds it FINISHED (a checkpoint of it is left over, not work to do), else None."""
    try:
        run = MlflowClient(uri).get_run(run_id)
    except MlflowException as e:
        if e.error_code == "RESOURCE_DOES_NOT_EXIST":
            return None  # resuming names it: see RunTracker._reopen
        raise store_error(uri, e) from None
    except STORE_ERRORS as e:
        raise store_error(uri, e) from None
    return run if run.info.status == "FINISHED" and run.info.lifecycle_stage == "active" else None


def attach(uri: str, run_id: str, paths: list[Path], folder: str, description: str | None = None) -> bool:
    """Files or folders uploaded under ``folder/`` of a run's artifacts, after it ended (a sweep's report, Hydra's
    job log and ``.hydra/``); ``description`` replaces the run's. A store that refuses is warned about, not raised:
    the files stay on disk (False)."""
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
            return False
        log.warning("could not attach %s to run %s (%s: %s); they stay on disk", ", ".join(map(str, paths)), run_id,
                    type(e).__name__, str(e)[:200])
        return False
    return True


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
                 system_metrics: float | None = None, heartbeat: float | None = process.DEFAULT_HEARTBEAT,
                 stale_after: float | None = None) -> None:
        self.uri, self.experiment, self.run_name = uri, experiment, run_name
        self.extra_tags = dict(tags or {})
        self.flush_seconds = flush_seconds
        self.client = MlflowClient(uri)
        self.run_id: str | None = run_id
        self.artifact_uri: str | None = None  # where the run's artifacts go: named when its disk is full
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
        self.stale_after = stale_after  # the limit readers judge this run by (tag process.stale_after); None: theirs
        self._heartbeat: Heartbeat | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> "RunTracker":
        self.experiment_id = exp_id = ensure_experiment(self.uri, self.experiment)
        # who runs it (host, pid, start time, heartbeat): depthbench.tracking.stale ends it KILLED once that process
        # is gone
        tags = redact({MLFLOW_RUN_NAME: self.run_name, **source_tags(), **self.extra_tags,
                      **process.identity_tags(self.heartbeat, self.stale_after)})
        tags.update(parent_from_env())  # a resumed run moves to the sweep that continues it: it lists every job
        try:
            if self.resumed:
                self._reopen(tags)
            else:
                info = self.client.create_run(exp_id, run_name=self.run_name, tags=tags).info
                self.run_id, self.artifact_uri = info.run_id, info.artifact_uri
        except STORE_ERRORS as e:
            raise store_error(self.uri, e, self.experiment) from None
        if self.spool_dir is not None:
            self.spool = Spool(self.spool_dir, self.uri, self.run_id, tags.get(PARENT_TAG), self.run_name)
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
        self.artifact_uri = run.info.artifact_uri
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
        if ENDING in run.data.tags:  # its last end is over: a stale review must not complete this run with it
            self.client.delete_tag(self.run_id, ENDING)
        self.client.update_run(self.run_id, status="RUNNING")
        for model_id in models.fail_pending(self.client, run.info.experiment_id, self.run_id):
            log.warning("logged model %s of run %s was left PENDING by the process killed while logging it: marked "
                        "FAILED (this run logs it again)", model_id, self.run_id)

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._heartbeat is not None:
            self._heartbeat.stop()
        if self._monitor is not None and not self.store_down():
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
            tags.update({PRUNED_TAG: "true", "search.pruned_epoch": str(error.epoch),
                         "search.pruned_step": str(error.step)})
        elif error is not None:
            status = "KILLED" if isinstance(error, KeyboardInterrupt) else "FAILED"
            tags["error"] = redact(f"{type(error).__name__}: {error}")[:5000]
            if disk_full(error):
                tags[CAUSE_TAG] = "disk full"
            # the tag is the one-line reason; error.txt adds where it came from
            message = redact(tags["error"] + "\n\n" + "".join(traceback.format_exception(error)))
        kept = self._end(status, tags, message)
        if exc_type is None and flush_error is not None:
            raise flush_error  # a run whose metrics were not all written must not look successful
        if exc_type is None and kept is not None:
            raise kept  # the run trained, but its record is incomplete until the spool is replayed
        return False

    def _end(self, status: str, tags: dict[str, str], message: str | None) -> DepthbenchError | None:
        """Replays the spool if there is one, then ends the run; with the store still down, spools the end too. The
        end keeps this moment as its time, however late the spool's replay sets it."""
        end_ms = int(time.time() * 1000)
        try:
            if self.spool is not None and self.spool.exists():
                try:
                    done = replay(self.spool.path)
                except STORE_ERRORS:
                    raise
                except Exception as e:  # a spool that cannot be replayed is no outage: the run still ends
                    return self._end_unreplayed(status, tags, message, end_ms, e)
                log.info("the store is back: %s", done.summary(self.spool.path))
                if done.damaged:
                    log.warning("run %s: %d line(s) of its spool could not be replayed (kept in %s): %s", self.run_id,
                                len(done.damaged), ", ".join(map(str, done.kept)), "; ".join(done.damaged))
            if message is not None:
                try:
                    self.client.log_text(self.run_id, message, "error.txt")
                except STORE_ERRORS as e:
                    if not disk_full(e):
                        raise
                    # the artifacts' disk is full, perhaps not the database's: the status and the error tag still go
                    log.warning("run %s: no error.txt (the disk under the store's artifacts is full); its error tag "
                                "says why it ended", self.run_id)
            revive(self.client, self.run_id, reopen=False)  # ended as stale by a heartbeat that came late: not so
            for k, v in tags.items():
                self.client.set_tag(self.run_id, k, v)
            end_own_run(self.client, self.run_id, status, end_ms)  # a stale end landing meanwhile is undone
            return None
        except STORE_ERRORS as e:
            # not spooled: it would be refused again
            if (refused := auth_error(self.uri, e, self.experiment)) is not None:
                log.error("run %s could not be marked %s either: the server refuses this user (it stays RUNNING "
                          "until someone with EDIT on the experiment ends it)", self.run_id, status)
                return refused
            if self.spool is None:
                raise
            full = disk_full(e)
            try:
                if message is not None:
                    self._spool_text(message, "error.txt")
                self.spool.end(status, tags, end_ms)
            # nowhere left to write: the review of stale runs ends it KILLED once we are gone
            except OSError as spooling:
                why = f"the disk is full: {spooling}" if disk_full(spooling) else spooling.strerror or str(spooling)
                error = DepthbenchError(
                    f"run {self.run_id} cannot be marked {status}: neither the MLflow store {self.uri} nor its spool "
                    f"{self.spool.path} can be written ({why}). The run stays RUNNING until the next job or "
                    f"`python -m depthbench.tracking.stale --end` ends it KILLED; what its spool holds so far can be "
                    f"replayed with `{self.spool.command()}` once the store answers and the disk has room.")
                log.error("%s", error)
                return error
            error = DepthbenchError(
                f"the MLflow store {self.uri} cannot be written ("
                + (f"the disk under it is full: {str(e).splitlines()[0][:200]}" if full else type(e).__name__)
                + f"), so run {self.run_id} is not marked {status} there yet. Nothing is lost: its unwritten metrics, "
                f"artifacts and final status are kept in {self.spool.path} (with {self.spool.files}/); once "
                + ("there is room on that disk" if full else "the store answers again")
                + f", run `{self.spool.command()}`."
            )
            log.error("%s", error)
            return error

    def _end_unreplayed(self, status: str, tags: dict[str, str], message: str | None, end_ms: int,
                        problem: Exception) -> DepthbenchError:
        """Ends the run FAILED (``spool: ...``) when its spool cannot be replayed, so that it never stays RUNNING; its
        own end goes into the spool, and the replay that follows the fix sets it (and clears the ``spool:`` error)."""
        why = f"its spool {self.spool.path} could not be replayed ({type(problem).__name__}: {str(problem)[:300]})"
        try:
            self.spool.end(status, tags, end_ms)
        except OSError as e:
            log.error("run %s: its own end (%s) could not be added to its spool either (%s)", self.run_id, status, e)
        if message is not None:
            self.client.log_text(self.run_id, message, "error.txt")
        ended = {**tags, "spool.error": why[:5000]}
        if "error" not in ended:
            ended["error"] = (SPOOL_ERROR + why)[:5000]
        for k, v in ended.items():
            self.client.set_tag(self.run_id, k, v)
        self.client.set_terminated(self.run_id, "FAILED", end_time=end_ms)
        error = DepthbenchError(
            f"run {self.run_id} ended {status}, but {why}, so the store marks it FAILED until the spool is in: fix "
            f"what the error says, then run `{self.spool.command()}`, which writes what the spool holds and the run's "
            f"own end.")
        log.error("%s", error)
        return error

    # -- what a run logs -------------------------------------------------------------------------
    def log_params(self, params: dict[str, str]) -> None:
        """``params`` in ``log_batch`` calls of 100 (MLflow's cap per call). MLflow would cut a value longer than
        ``PARAM_LIMIT`` with only a warning; here such a value is kept whole in the artifact ``LONG_PARAMS``, its
        param says that it was cut and where the whole is, the run's tag ``params_cut`` lists the keys, and the log
        says so."""
        values = {k: redact(str(v)) for k, v in params.items()}
        long = {k: v for k, v in values.items() if len(v) > PARAM_LIMIT}
        if long:
            for k, v in long.items():
                note = f" … [cut: {len(v)} characters; the whole value is in the run's artifact {LONG_PARAMS}]"
                values[k] = v[: PARAM_LIMIT - len(note)] + note
            self.log_dict(long, LONG_PARAMS)
            self.set_tags({"params_cut": ",".join(sorted(long))})
            log.warning("params %s of run %s are longer than MLflow's %d characters: each param holds its start, "
                        "the artifact %s the whole value", ", ".join(sorted(long)), self.run_id, PARAM_LIMIT,
                        LONG_PARAMS)
        items = [Param(k, v) for k, v in values.items()]
        for i in range(0, len(items), 100):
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
        """The run's final model and its ``snapshots`` as MLflow LoggedModels: ``tracking.models.log_models``."""
        return models.log_models(self, model, example, step, snapshots)

    def store_down(self) -> bool:
        """True while writes go straight to the spool (the store failed less than ``RETRY_SECONDS`` ago)."""
        return self.spool is not None and time.monotonic() < self._down_until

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
        if self.store_down():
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
            if disk_full(e):  # no outage either: a spool would wait for room nobody makes, and the record must say why
                local = local_artifacts(self.artifact_uri)
                raise disk_full_error(f"run {self.run_id}'s record in the MLflow store {self.uri} (its artifacts in "
                                      f"{self.artifact_uri})", e, ROOM, local) from e
            raise
        finally:
            self.logging_seconds += time.perf_counter() - tic
