"""Runs left RUNNING by a process that is gone (``kill -9``, a node that died, an OOM kill) are ended KILLED.

Every job, sweep and report that opens a store first calls ``end_stale`` on its experiment: each RUNNING run whose
process is gone (``depthbench.tracking.process`` says how that is told) is ended as KILLED at its last heartbeat, tagged
``stale.reason`` (and ``error``, what the report lists) and ``stale.ended_by``. A run of the same configuration (or
sweep) that comes after it names it ``stale.replaced_by``. ``python -m depthbench.tracking.stale`` does the same across
a whole store on demand, as a dry run unless ``--end`` is given.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time

from depthbench import tracking
from depthbench.tracking import process
from depthbench.errors import DepthbenchError

__all__ = ["review", "end_stale", "end_runs_of", "main"]

log = logging.getLogger(__name__)


def review(uri: str, experiment: str | None = None, stale_after: float = process.DEFAULT_STALE_AFTER,
           me: process.Identity | None = None) -> list[tuple[object, process.Verdict]]:
    """Every RUNNING run of ``experiment`` (all experiments when None) with its verdict; changes nothing."""
    me = me or process.here()
    now = int(time.time() * 1000)
    return [(r, process.judge(r.data.tags, r.info.start_time, stale_after, me, now))
            for r in tracking.running_runs(uri, experiment)]


def _end(uri: str, found: list[tuple[object, process.Verdict]], me: process.Identity, stale_after: float) -> list:
    """Ends the runs judged gone, each judged again on its tags read right before its end (``end_stale_run``)."""
    by = f"process {me.pid} on {me.host} at {time.strftime('%Y-%m-%d %H:%M:%S %Z')}"
    ended = []
    for run, verdict in found:
        if verdict.state != "gone":
            continue
        final = tracking.end_stale_run(uri, run.info.run_id, lambda tags, start_ms: process.judge(
            tags, start_ms, stale_after, me), by)
        if final is not None:
            ended.append((run, final))
    return ended


def end_stale(uri: str, experiment: str, stale_after: float = process.DEFAULT_STALE_AFTER) -> list:
    """Ends the stale runs of ``experiment`` as KILLED, each logged; returns them as ``(run, verdict)``. A store that
    cannot be read or written here is only warned about: the job goes on, and its own writes say what is wrong."""
    me = process.here()
    try:
        ended = _end(uri, review(uri, experiment, stale_after, me), me, stale_after)
    except tracking.STORE_ERRORS as e:
        log.warning("could not look for runs left RUNNING by a killed process in %s (%s: %s); "
                    "python -m depthbench.tracking.stale --tracking-uri %s lists them", tracking.redact(uri),
                    type(e).__name__,
                    str(e)[:200], tracking.redact(uri))
        return []
    for run, verdict in ended:
        log.warning("run %s (%s) was RUNNING, but %s: ended as KILLED (tag %s)", run.info.run_name, run.info.run_id,
                    verdict.reason, tracking.STALE_REASON)
    return ended


def end_runs_of(uri: str, parent_id: str, pid: int, why: str) -> list:
    """Ends now the RUNNING runs of sweep ``parent_id`` whose process ``pid`` (of this host) is gone, each KILLED with
    its ``stale.reason`` plus ``why`` (what the launcher saw: a worker that died); returns them as ``(run, verdict)``.
    The same rules and compare-and-set as every stale end: a pid still alive is left."""
    me = process.here()

    def verdict_of(tags: dict[str, str], start_ms: int) -> process.Verdict:
        verdict = process.judge(tags, start_ms, process.DEFAULT_STALE_AFTER, me)
        return dataclasses.replace(verdict, reason=f"{verdict.reason}: {why}") if verdict.state == "gone" else verdict

    by = f"the sweep's launcher, process {me.pid} on {me.host}, at {time.strftime('%Y-%m-%d %H:%M:%S %Z')}"
    ended = []
    for run in tracking.child_runs(uri, parent_id):
        if run.info.status == "RUNNING" and run.data.tags.get(process.PID) == str(pid):
            final = tracking.end_stale_run(uri, run.info.run_id, verdict_of, by)
            if final is not None:
                ended.append((run, final))
    return ended


def _age(ms: int) -> str:
    seconds = max(0, time.time() - ms / 1000)
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200 else \
        f"{seconds / 3600:.1f} h"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m depthbench.tracking.stale",
        description="Lists the RUNNING runs of an MLflow store and whether the process running each still lives; "
                    "with --end, ends those whose process is gone as KILLED (tag stale.reason). A dry run by default.")
    parser.add_argument("--tracking-uri", help="MLflow store: sqlite:////abs/mlflow.db or http://host:port "
                                               "(default: $MLFLOW_TRACKING_URI when set, else ./mlflow.db)")
    parser.add_argument("--experiment", help="only this experiment (default: every experiment of the store)")
    parser.add_argument("--stale-after", type=float, default=process.DEFAULT_STALE_AFTER, metavar="SECONDS",
                        help="a run judged by its heartbeat (another host) is gone once its heartbeat is older "
                             "than this and than its own limit (the tracking.stale_after it was run with, at "
                             f"least 3 of its heartbeats); default {process.DEFAULT_STALE_AFTER:.0f}")
    parser.add_argument("--end", action="store_true", help="end the runs whose process is gone as KILLED")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    try:
        if args.stale_after <= 0:
            raise DepthbenchError(f"--stale-after {args.stale_after}: give a number of seconds > 0 (a run on another "
                                  "host is gone once its heartbeat is this old; default "
                                  f"{process.DEFAULT_STALE_AFTER:.0f}).")
        uri = tracking.resolve_uri(args.tracking_uri)
        tracking.existing_store(uri)
        me = process.here()
        found = review(uri, args.experiment, args.stale_after, me)
    except DepthbenchError as e:
        logging.error("%s", e)
        return 2
    except tracking.STORE_ERRORS as e:
        refused = tracking.auth_error(uri, e)
        logging.error("%s", refused or f"cannot read the MLflow store {tracking.redact(uri)} ({type(e).__name__}: "
                                       f"{str(e)[:300]}): check --tracking-uri, and that the server runs.")
        return 2
    where = f"experiment {args.experiment!r} of " if args.experiment else ""
    print(f"RUNNING runs in {where}{tracking.redact(uri)}, seen from process {me.pid} on {me.host} "
          f"(a run on another host is gone after its own limit, and at least {args.stale_after:.0f} s, without a "
          f"heartbeat):")
    for run, verdict in found:
        print(f"  {verdict.state.upper():8} {run.info.run_id}  {run.info.run_name}  last seen "
              f"{_age(verdict.last_seen_ms)} ago: {verdict.reason}")
    if not found:
        print("  none")
    counts = {s: sum(v.state == s for _, v in found) for s in ("gone", "alive", "unknown")}
    summary = f"{counts['gone']} gone, {counts['alive']} alive, {counts['unknown']} unknown (left alone)"
    if not args.end:
        print(f"{summary}. Dry run: nothing changed" + (
            "; add --end to end the gone runs as KILLED." if counts["gone"] else "."))
        return 0
    try:
        ended = _end(uri, found, me, args.stale_after)
    except tracking.STORE_ERRORS as e:
        logging.error("%s", tracking.auth_error(uri, e) or f"could not end the runs in {tracking.redact(uri)} "
                                                           f"({type(e).__name__}: {str(e)[:300]}).")
        return 2
    print(f"{summary}. Ended {len(ended)} run(s) as KILLED (tag {tracking.STALE_REASON} says why).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
