"""A sweep's progress: job k of N, elapsed and remaining time, as a log line, a tqdm bar and the parent run's record.

The remaining time is the start's estimate of the jobs left (``depthbench.sweep.cost``), scaled by how the jobs done so
far compared with their own estimates: a machine slower or busier than its measurement is caught after the first job.
Jobs that run in the launching process (Hydra's basic launcher) report as each ends (``SweepProgress.advance``); those
of joblib, submitit or Slurm run elsewhere, and a ``Watcher`` thread counts their ended runs in the store instead.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from tqdm.auto import tqdm

from depthbench.console import bar_disabled, clock

__all__ = ["SweepProgress", "Watcher", "WATCH_SECONDS"]

log = logging.getLogger("depthbench.sweep")
WATCH_SECONDS = 10.0  # at most this long between two looks at the store for jobs of other processes (one query)


class SweepProgress:
    """``estimates``: each job's estimated seconds, in launch order. ``report(done, elapsed, remaining, line)`` is
    called after each job ends (the parent run's metrics and description)."""

    def __init__(self, estimates: list[float], report: Callable[[int, float, float, str], None] | None = None) -> None:
        self.estimates, self.n, self.done = list(estimates), len(estimates), 0
        self.started = time.perf_counter()
        self.report = report
        self._lock = threading.Lock()
        self.bar = tqdm(total=self.n, desc="sweep", unit="job", disable=bar_disabled(), dynamic_ncols=True)

    def remaining(self, elapsed: float) -> float:
        """Seconds left: the estimate of the jobs not done, times measured / estimated of those done."""
        done, left = sum(self.estimates[:self.done]), sum(self.estimates[self.done:])
        return left * (elapsed / done) if done > 0 else left

    def advance(self, done: int) -> str | None:
        """``done`` jobs have ended (a count, never less than before): logs the progress line; returns it."""
        with self._lock:
            if done <= self.done:
                return None
            self.bar.update(min(done, self.n) - self.done)
            self.done = min(done, self.n)
            elapsed = time.perf_counter() - self.started
            remaining = self.remaining(elapsed)
            line = f"sweep: job {self.done} of {self.n} done, elapsed {clock(elapsed)}, remaining {clock(remaining)}"
            self.bar.set_postfix_str(f"{clock(remaining)} left", refresh=True)
        log.info("%s", line)
        if self.report is not None:
            try:  # a store that does not answer costs the progress record, never the sweep
                self.report(self.done, elapsed, remaining, line)
            except Exception as e:
                log.warning("the sweep's progress was not recorded on its parent run (%s: %s)", type(e).__name__, e)
        return line

    def close(self) -> float:
        """Closes the bar; returns the seconds since the start."""
        self.bar.close()
        return time.perf_counter() - self.started


class Watcher:
    """A daemon thread that calls ``progress.advance(count())`` every ``interval`` seconds: ``count`` says how many of
    the sweep's jobs have ended (its children in the store), for jobs that run in other processes."""

    def __init__(self, progress: SweepProgress, count: Callable[[], int], interval: float) -> None:
        self.progress, self.count, self.interval = progress, count, float(interval)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="sweep-progress", daemon=True)

    def start(self) -> "Watcher":
        self._thread.start()
        return self

    def _watch(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.progress.advance(self.count())
            except Exception as e:  # the store is down: the next look may answer
                log.debug("sweep progress not read: %s", e)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=15)
