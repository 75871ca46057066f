"""Hydra callback for ``-m`` sweeps: one MLflow parent run, created before any job starts.

Creating the store and the experiment here, in the launching process, is what keeps a fresh
SQLite store from being migrated by several jobs at once. Before any of it, every job's config is
composed and checked as the sweeper will launch it, and a sweep with a bad job starts nothing. Each job finds the
parent's id in ``DEPTHBENCH_PARENT_RUN_ID`` and nests under it. At the end the parent is FINISHED, or FAILED
when any child failed, the sweep's report is written (``report.auto``), and the process exits
non-zero after listing the failures if there were any. A store that fails at the end, or a report that is not
written and attached, exits non-zero too; the parent's end is then kept in its spool beside its jobs'
(``depthbench.tracking.spool``, replayed like a run's), the jobs whose end is not in the store listed. It also says
how long: the jobs' estimated time on this CPU at the start (``depthbench.sweep.cost``), job k of N with elapsed and
remaining time after each (``depthbench.sweep.progress``), and the measured wall time beside the estimate at the end,
each in the log and on the parent run.
"""
from __future__ import annotations

import atexit
import logging
import os
import sys
import time
from pathlib import Path
from typing import NoReturn

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from depthbench.config import converted
from depthbench.config.schema import Config
from depthbench.errors import DepthbenchError
from depthbench.search.sweeper import parent_tags, settings, trial_count
from depthbench.sweep import slurm
from depthbench.sweep.jobs import check_jobs, is_basic, lost_jobs, sweep_digest

# tracking (MLflow) and the report are imported where a sweep uses them: Hydra instantiates this
# callback for single runs too, and a bad value should be refused in a second, not after their imports.

__all__ = ["SweepCallback", "estimate", "estimate_line"]

log = logging.getLogger("depthbench.sweep")


def estimate(config: DictConfig, cache_dir: str, composed: list | None = None
             ) -> tuple[list, list[float], dict[str, str]] | None:
    """(each job's ``cost.JobCost``, its estimated seconds on this machine, the parent's ``estimate.*`` tags) of the
    sweep ``config``, from ``cost.rates`` (cached in ``cache_dir``: ``trainer.cache_dir``); None, with a warning, when
    it cannot be made (the sweep runs without)."""
    from depthbench.sweep import cost
    from depthbench.precision import cpu_name

    try:
        jobs = cost.job_costs(config, composed=composed)
        found, where = cost.rates(jobs, cache_dir)
    except Exception as e:  # an estimate never stops a sweep
        log.warning("no time estimate for this sweep (%s: %s)", type(e).__name__, e)
        return None
    seconds = [found[j.key] * j.images() for j in jobs]
    tags = {"estimate.jobs": str(len(jobs)), "estimate.seconds": f"{sum(seconds):.1f}",
            "estimate.machine": f"{cpu_name()} · {os.cpu_count()} cores",
            "estimate.source": "; ".join(f"{k}: {found[k]:.3f} s per training image, from {where[k]}" for k in found)}
    return jobs, seconds, tags


def estimate_line(tags: dict[str, str]) -> str:
    """The estimate as the log and the parent's first description say it."""
    from depthbench.console import clock
    from depthbench.sweep.cost import human

    s = float(tags["estimate.seconds"])
    return (f"{tags['estimate.jobs']} jobs, estimated {human(s)} ({clock(s)}) on this CPU ({tags['estimate.machine']}"
            f", one job after another): {tags['estimate.source']}")


class SweepCallback(Callback):
    def __init__(self) -> None:
        self.uri: str | None = None
        self.settings: Config | None = None  # the sweep's own config, typed (config.converted) by on_multirun_start
        self.parent_id: str | None = None
        self.name = ""  # the parent run's name (sweep-YYYYmmdd-HHMMSS): the report's folder
        self.started = 0.0
        self.heartbeat = None  # the parent's tracking.Heartbeat while the sweep runs
        self.progress = None  # the sweep's progress.SweepProgress, and its Watcher where jobs run in other processes
        self.watcher = None
        self.jobs = None  # each job's cost.JobCost, for the measured seconds per image at the end
        self.ended = 0  # jobs ended in this process (the basic launcher)
        self.seen: list = []  # the children at the last look after a job ended here: listed if the store fails
        self.pid = os.getpid()

    def __getstate__(self) -> dict:
        # joblib and submitit pickle the callbacks with every job: the heartbeat's thread, the progress bar and its
        # watcher stay in this process
        return {**self.__dict__, "heartbeat": None, "progress": None, "watcher": None, "jobs": None, "seen": []}

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        try:  # Hydra turns a callback's Exception into a warning: stop the sweep with the message instead
            composed = check_jobs(config)  # each job composed once: checked here, estimated below
            slurm.check_launcher(config)  # before the parent run: a cluster that does not answer leaves nothing behind
            if not is_basic(config):
                settings(config)  # a hydra.sweeper key the search does not take: refused before any store is made
            self.settings = s = converted(config)  # the sweep's own config, typed once: what this callback reads
        except DepthbenchError as e:
            log.error("%s", e)
            raise SystemExit(2) from None
        except Exception:  # a warning would let the jobs start with no parent and no store made for them
            log.exception("the sweep's jobs could not be composed and checked, so none was started")
            raise SystemExit(2) from None
        from depthbench import tracking
        from depthbench.tracking import stale

        self.uri = tracking.resolve_uri(s.tracking)
        try:
            tracking.check_store(self.uri)
            exp_id = tracking.ensure_experiment(self.uri, s.tracking.experiment)
            stale.end_stale(self.uri, s.tracking.experiment, s.tracking.stale_after)
            self.name = name = f"sweep-{time.strftime('%Y%m%d-%H%M%S')}"
            digest = sweep_digest(config, s.tracking.experiment)
            search = {} if is_basic(config) else parent_tags(config, s.search)
            found = estimate(config, s.trainer.cache_dir, composed)
            timing = {} if found is None else {**found[2],
                                               tracking.DESCRIPTION_TAG: f"Sweep {name}: {estimate_line(found[2])}"}
            self.parent_id = tracking.start_parent_run(self.uri, exp_id, name, {  # a READ user is refused here
                **tracking.user_tags(s.tracking), "overrides": " ".join(config.hydra.overrides.task),
                "sweep": "true", "sweep_digest": digest, **search, **timing}, s.tracking.experiment,
                s.tracking.heartbeat_interval, s.tracking.stale_after)
            for old in tracking.mark_replaced(self.uri, exp_id, "sweep_digest", digest, self.parent_id):
                log.info("sweep %s reruns the stale sweep %s (tagged %s)", self.parent_id, old, tracking.REPLACED_BY)
        except DepthbenchError as e:
            log.error("%s", e)
            raise SystemExit(2) from None
        self.heartbeat = tracking.Heartbeat(self.uri, self.parent_id, s.tracking.heartbeat_interval).start()
        os.environ[tracking.PARENT_ENV] = self.parent_id
        self.started = time.perf_counter()
        atexit.register(self.close_if_open)  # Ctrl-C / SIGTERM mid-sweep skips on_multirun_end
        log.info("sweep parent run %s (%s) in %s", name, self.parent_id, self.uri)
        if found is not None:
            self._start_progress(config, name, *found)

    def _start_progress(self, config: DictConfig, name: str, jobs: list, seconds: list[float], tags: dict) -> None:
        """The estimate in the log and as the parent's metric at step 0, then a progress line after each job."""
        from depthbench import tracking
        from depthbench.sweep import progress

        from depthbench.console import clock

        log.info("sweep: %s", estimate_line(tags))
        uri, parent_id, total = self.uri, self.parent_id, sum(seconds)
        try:
            tracking.sweep_progress(uri, parent_id, {"sweep_estimate_s": total, "sweep_remaining_s": total,
                                                     "sweep_elapsed_s": 0.0}, step=0)
        except Exception as e:  # the estimate is in the parent's tags already; a store that fails here fails the jobs
            log.warning("the sweep's estimate was not logged as a metric (%s: %s)", type(e).__name__, e)

        def report(done: int, elapsed: float, remaining: float, line: str) -> None:
            tracking.sweep_progress(uri, parent_id, {"sweep_elapsed_s": elapsed, "sweep_remaining_s": remaining}, done,
                                    description=f"Sweep {name}: {line[len('sweep: '):]} (estimated {clock(total)} "
                                                f"at the start)",
                                    tags={"progress": f"{done}/{len(seconds)}"})

        self.jobs, self.ended = jobs, 0
        self.progress = progress.SweepProgress(seconds, report)
        if not str(config.hydra.launcher.get("_target_", "")).endswith("BasicLauncher"):  # jobs in other processes
            every = min(self.settings.tracking.heartbeat_interval, progress.WATCH_SECONDS)
            self.watcher = progress.Watcher(self.progress, lambda: tracking.ended_children(uri, parent_id),
                                            every).start()

    def on_job_end(self, config: DictConfig, job_return, **kwargs) -> None:
        if os.getpid() != self.pid or self.parent_id is None:  # a worker's copy (joblib, submitit): nothing to tell
            return
        from depthbench import tracking

        try:  # one query a job: which jobs failed, should the store be down at the sweep's end
            self.seen = tracking.child_runs(self.uri, self.parent_id)
        except Exception as e:
            log.debug("the sweep's jobs were not read (%s: %s)", type(e).__name__, e)
        if self.progress is not None:
            self.ended += 1
            self.progress.advance(self.ended)

    def _finish_progress(self, parent_id: str, name: str, runs) -> None:
        """The last progress line, this machine's measured seconds per image cached for the next sweep's estimate, and
        the measured wall time beside the estimate on the parent."""
        from depthbench import tracking
        from depthbench.console import clock
        from depthbench.sweep import cost

        if self.watcher is not None:
            self.watcher.stop()
            self.progress.advance(sum(r.info.status != "RUNNING" for r in runs))
        self.watcher = None
        wall, estimated = self.progress.close(), sum(self.progress.estimates)
        self.progress = None
        walls = {r.data.tags.get("overrides", ""): (r.info.end_time - r.info.start_time) / 1000 for r in runs
                 if r.info.status == "FINISHED" and r.info.end_time}
        try:
            measured = cost.record(self.jobs or [], walls, self.settings.trainer.cache_dir, name)
        except OSError as e:
            log.warning("the measured seconds per image were not cached (%s)", e)
            measured = {}
        line = f"{len(runs)} jobs in {clock(wall)}" + (
            f" (estimated {clock(estimated)} at the start, measured/estimated {wall / estimated:.2f})"
            if estimated > 0 else "")
        log.info("sweep: %s%s", line, "".join(f"; {k} measured {s:.3f} s per training image"
                                             for k, s in measured.items()))
        try:
            # the report's summary stays the description where there is one; else the last line is it
            tracking.sweep_progress(self.uri, parent_id, {"sweep_wall_s": wall}, step=len(runs),
                                    description=None if self.settings.report.auto else f"Sweep {name}: {line}", tags={
                "estimate.measured_seconds": f"{wall:.1f}",
                **({"estimate.ratio": f"{wall / estimated:.3f}"} if estimated > 0 else {})})
        except Exception as e:
            log.warning("the sweep's wall time was not recorded on its parent run (%s: %s)", type(e).__name__, e)

    def _stop_progress(self) -> None:
        if self.watcher is not None:
            self.watcher.stop()
            self.watcher = None
        if self.progress is not None:
            self.progress.close()
            self.progress = None

    def close_if_open(self) -> None:
        """At exit, a parent still open means on_multirun_end never came: Ctrl-C/SIGTERM (KILLED), or a
        job's config that failed to compose after the sweep had started (FAILED)."""
        if self.parent_id is None:
            return
        from depthbench import tracking

        if self.heartbeat:
            self.heartbeat.stop()
        self._stop_progress()
        interrupted = isinstance(getattr(sys, "last_value", None), KeyboardInterrupt)
        error = "the sweep stopped before all its jobs ended" + (
            " (interrupted)" if interrupted else " (see the launching process' output)")
        parent_id, self.parent_id = self.parent_id, None
        status, end_ms = "KILLED" if interrupted else "FAILED", int(time.time() * 1000)
        try:
            tracking.end_parent_run(self.uri, parent_id, status, {"error": error}, end_time=end_ms)
        except tracking.STORE_ERRORS as e:  # at exit: kept like a run's end, or left to the review of stale runs
            from depthbench.checkpoint import checkpoint_dir

            spool = tracking.Spool(checkpoint_dir(self.settings.trainer, self.uri), self.uri, parent_id)
            try:
                spool.end(status, {"error": error}, end_ms)
                kept = f"its end is kept in {spool.path}: once the store answers, run `{spool.command()}`"
            except OSError as full:
                kept = f"nor can its spool be written ({full.strerror or full}): the next sweep ends it KILLED"
            log.error("the sweep's parent run %s could not be marked %s in %s (%s: %s); %s", parent_id, status,
                      tracking.redact(self.uri), type(e).__name__, str(e)[:200], kept)

    def _report(self, config: DictConfig, parent_id: str, name: str) -> bool:
        """The sweep's report in ``<report.dir>/<experiment choice or sweep name>/``, attached to the parent (and its
        best run registered when asked); False, after the error is logged, when any of it failed: the runs are safe
        in the store and ``python -m depthbench.report`` can be rerun, but the sweep exits 1."""
        from depthbench import report, tracking
        from depthbench.report.register import register_best

        settings = self.settings.report
        study = config.hydra.runtime.choices.get("experiment") or name
        try:
            path = report.build(self.uri, Path(settings.dir) / study, self.settings.tracking.experiment, parent_id)
        except Exception as e:
            log.error("the sweep's report failed (%s: %s); rebuild it with: python -m depthbench.report --tracking-uri "
                      "%s --sweep %s", type(e).__name__, e, self.uri, parent_id)
            return False
        print(f"report: {path}")
        summary = (f"Sweep {name} (`python -m depthbench -m {' '.join(config.hydra.overrides.task)}`): its report "
                   "is in this run's artifacts (report/README.md, report/figures/, report/runs.csv) and at "
                   f"{path.resolve()}.")
        attached = tracking.attach(self.uri, parent_id, [path, path.parent / "runs.csv", path.parent / "figures"],
                                   "report", description=summary)
        if settings.register:
            try:
                run_id, version = register_best(self.uri, path, settings.register, settings.register_metric)
            except DepthbenchError as e:
                log.error("%s", e)
                return False
            print(f"registered run {run_id} as {settings.register} version {version}: models:/{settings.register}@best")
        if not attached:
            log.error("the sweep's report is at %s, but not attached to its parent run %s (the warning above says why)",
                      path, parent_id)
        return attached

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        if self.parent_id is None:
            return
        from depthbench import tracking

        parent_id, self.parent_id = self.parent_id, None
        if self.heartbeat:
            self.heartbeat.stop()
        os.environ.pop(tracking.PARENT_ENV, None)
        seconds, end_ms = time.perf_counter() - self.started, int(time.time() * 1000)
        trials = None if is_basic(config) else trial_count(config)
        lost = lost_jobs()  # jobs that died before their run opened (launcher=joblib: a killed worker)
        try:
            runs = tracking.child_runs(self.uri, parent_id)
            # a search's trial refused by the rules (its values only known as it starts) leaves no run: count them
            refused = 0 if trials is None else max(0, trials - len(runs) - len(lost))
            status, failed, counts = tracking.sweep_outcome(runs, refused)
            name = tracking.end_parent_run(self.uri, parent_id, "FAILED" if lost else status,
                                           {"sweep_seconds": f"{seconds:.1f}", **counts}, end_time=end_ms)
        except tracking.STORE_ERRORS as e:  # not a warning (Hydra's way with a callback's Exception): exit 1
            self._spool_end(config, parent_id, {"sweep_seconds": f"{seconds:.1f}"}, end_ms, trials, e)
        log.info("sweep done: %d runs in %.1f s, store %s", len(runs), seconds, self.uri)
        reported = self._report(config, parent_id, name) if self.settings.report.auto else True
        if self.progress is not None:  # after the report: the wall time is the whole wait
            self._finish_progress(parent_id, name, runs)
        if refused:
            log.error("%d of the search's %d trials were refused before a run opened (each job's error above says why; "
                      "Optuna was told FAIL): narrow the search space or the fixed values that clash.", refused,
                      trial_count(config))
        if failed:
            lines = "\n".join(f"  {r.info.run_name} ({r.info.run_id}): {r.info.status} {r.data.tags.get('error', '')}"
                              for r in failed)
            log.error("%d of %d runs did not finish:\n%s", len(failed), len(runs), lines)
        if lost:
            log.error("jobs that left no run (%d):\n%s", len(lost), "\n".join(f"  {line}" for line in lost))
        if failed or refused or lost or not reported:
            raise SystemExit(1)  # not an Exception: Hydra would turn that into a warning

    def _spool_end(self, config: DictConfig, parent_id: str, tags: dict[str, str], end_ms: int, trials: int | None,
                   error: Exception) -> NoReturn:
        """The store failed at the sweep's end: the parent's end goes into its spool beside its jobs' spools (its
        status is decided when it is replayed, from its jobs' ends), the jobs known not to be done are listed, and
        the sweep exits 1."""
        from depthbench import tracking
        from depthbench.checkpoint import checkpoint_dir

        self._stop_progress()
        if (refused := tracking.auth_error(self.uri, error, self.settings.tracking.experiment)) is not None:
            log.error("%s The sweep's parent run %s stays RUNNING until someone with EDIT on the experiment ends it.",
                      refused, parent_id)
            raise SystemExit(1)
        folder = checkpoint_dir(self.settings.trainer, self.uri)
        children = tracking.spooled_children(folder, parent_id)
        spool = tracking.Spool(folder, self.uri, parent_id)
        report = None
        if self.settings.report.auto:
            study = config.hydra.runtime.choices.get("experiment") or self.name
            report = (f"python -m depthbench.report --tracking-uri {tracking.redact(self.uri)} --sweep {parent_id} "
                      f"--out {Path(self.settings.report.dir) / study}")
        what = f"the MLflow store {tracking.redact(self.uri)} failed at the sweep's end ({type(error).__name__}: " \
               f"{str(error)[:200]})"
        try:
            spool.sweep_end(tags, end_ms, trials, [p for p, _ in children], report)
        except OSError as full:
            log.error("%s, and its end cannot be kept in %s either (%s): the parent run %s stays RUNNING until the "
                      "next sweep or `python -m depthbench.tracking.stale --end` ends it KILLED.", what, spool.path,
                      full.strerror or full, parent_id)
            raise SystemExit(1) from None
        known = [f"  {r.info.run_name} ({r.info.run_id}): {r.info.status} {r.data.tags.get('error', '')}".rstrip()
                 for r in self.seen if r.info.status not in ("FINISHED", "RUNNING") and not tracking.is_pruned(r)]
        spooled = [f"  {end.get('name', '') if end else ''} ({path.name.split('.')[0]}): " + (
            " ".join([end["status"], *([end["tags"]["error"]] if "error" in end["tags"] else [])])
            + f", its end kept in {path}" if end else f"no end (killed?), its records kept in {path}")
            for path, end in children]
        log.error("%s, so its parent run %s is not ended there and its report is not written. Nothing is lost: the "
                  "sweep's end is kept in %s. Once the store answers, run `%s`: it replays the spools of the jobs "
                  "below first, then ends the parent FINISHED or FAILED from its jobs and lists those that did not "
                  "finish.%s%s",
                  what, parent_id, spool.path, spool.command(),
                  "\nJobs whose end is not in the store yet:\n" + "\n".join(spooled) if spooled else "",
                  "\nJobs that did not finish before the store failed:\n" + "\n".join(known) if known else "")
        raise SystemExit(1)
