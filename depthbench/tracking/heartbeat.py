"""Whether a run's process still lives: its ``process.heartbeat`` tag (``Heartbeat``), what
``depthbench.tracking.stale`` writes when it is gone (``running_runs``, ``end_stale_run``, ``mark_replaced``) or was
judged gone by mistake (``revive``), and how a process ends its own run so that a stale end coming at the same moment
does not stand (``end_own_run``)."""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from mlflow.tracking import MlflowClient

from depthbench.tracking import process
from depthbench.tracking.redaction import redact
from depthbench.tracking.store import STORE_ERRORS, short_retries, sqlite_path

__all__ = ["STALE_REASON", "REPLACED_BY", "ENDING", "Heartbeat", "revive", "running_runs", "end_stale_run",
           "end_own_run", "mark_replaced"]

log = logging.getLogger(__name__)
STALE_REASON = "stale.reason"  # on a run ended KILLED because its process was gone: why (depthbench.tracking.stale)
REPLACED_BY = "stale.replaced_by"  # ... and the run of the same configuration (or sweep) that came after it
ENDING = "process.ending"  # the status a run's own process is ending it with, written right before it (end_own_run)
ENDED = ("FINISHED", "FAILED", "KILLED")


class Heartbeat:
    """A daemon thread that rewrites a run's ``process.heartbeat`` tag (epoch ms) every ``interval`` seconds while its
    process lives: how a process on another host tells that this run is still being run
    (``depthbench.tracking.process``). One tag write a beat (milliseconds); a store that does not answer costs a missed
    beat, never the run."""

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


def revive(client: MlflowClient, run_id: str, reopen: bool = True, why: str = "while its process still ran") -> None:
    """A run that was ended as stale by mistake takes its own end back: its process lived on (another host judged it
    by a heartbeat that a long store outage held back), or its real end was kept in a spool and is replayed now
    (``why`` says which). The mistake is kept as ``stale.mistaken``, ``stale.reason`` and its ``error`` go, and
    (``reopen``) it is RUNNING again."""
    run = client.get_run(run_id)
    reason = run.data.tags.get(STALE_REASON)
    if reason is None:
        return
    client.set_tag(run_id, "stale.mistaken", f"ended as stale ({reason}) {why}")
    client.delete_tag(run_id, STALE_REASON)
    if run.data.tags.get("error", "").startswith("stale: "):
        client.delete_tag(run_id, "error")
    if reopen and run.info.status == "KILLED":
        client.update_run(run_id, status="RUNNING")
    log.warning("run %s had been ended as stale (%s) %s: %s", run_id, reason, why,
                "reopened as RUNNING" if reopen else "its own end stands")


def running_runs(uri: str, experiment: str | None = None) -> list:
    """The RUNNING runs of ``experiment`` (every experiment when None) in the store; none when the store or the
    experiment does not exist yet (a SQLite file is never created here)."""
    db = sqlite_path(uri)
    if db is not None and not db.is_file():
        return []
    short_retries()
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


def end_stale_run(uri: str, run_id: str, verdict_of: Callable[[dict[str, str], int], process.Verdict],
                  by: str) -> process.Verdict | None:
    """Ends a RUNNING run whose process is gone as KILLED, at its last sign of life, tagged why (``stale.reason``, and
    ``error`` when it has none: what the report lists) and by whom (``stale.ended_by``); returns the verdict it was
    ended on, or None when it was left as it is.

    A compare-and-set, as near as MLflow's API comes to one (it has no conditional update, so each step is one call):

    1. the run is read again right before it is ended, and ``verdict_of(tags, start_ms)`` judges it again on those
       fresh tags (a heartbeat may have come since the listing): a run no longer RUNNING, or no longer gone, is left;
    2. a run whose process had begun to end it itself (the ``ENDING`` tag, written right before its own status) is
       ended with the status that process chose, not KILLED: that process died between the two writes;
    3. else the status KILLED is the first write, the tags follow, and the run is read once more: when its process
       began its own end meanwhile, that end is put back and the stale tags go. Its process, in ``end_own_run``, reads
       its run back after its own end and likewise undoes a stale end that landed after it.

    What remains: this process dying between its KILLED and its read-back (milliseconds) while the run's process
    ended its run (and read it back) just before that KILLED: the run then stays KILLED, with ``stale.reason``. Only
    a run judged by heartbeat can meet it; a process judged gone by its pid cannot write any more."""
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    if run.info.status != "RUNNING":
        return None
    verdict = verdict_of(run.data.tags, run.info.start_time)
    if verdict.state != "gone":
        return None
    ending = run.data.tags.get(ENDING)
    if ending in ENDED:  # its process died while it ended its run: the end it chose, its record complete
        client.set_terminated(run_id, ending, end_time=int(verdict.last_seen_ms))
        client.set_tag(run_id, "stale.ended_by", redact(f"{by}, as {ending}: the end its process had begun"))
        return verdict
    client.set_terminated(run_id, "KILLED", end_time=int(verdict.last_seen_ms))
    tags = {STALE_REASON: verdict.reason, "stale.ended_by": by}
    if "error" not in run.data.tags:
        tags["error"] = f"stale: {verdict.reason}"
    for k, v in redact(tags).items():
        client.set_tag(run_id, k, v)
    if (own := client.get_run(run_id).data.tags.get(ENDING)) in ENDED:  # its process ended it meanwhile: that stands
        for k in tags:
            client.delete_tag(run_id, k)
        client.set_terminated(run_id, own)
        return None
    return verdict


def end_own_run(client: MlflowClient, run_id: str, status: str, end_time: int | None = None) -> None:
    """Ends this process' own run with ``status`` (at ``end_time`` ms, when it ended earlier than now: a replayed
    end): the ``ENDING`` tag first (what ``end_stale_run`` honours when it ends the run meanwhile), then the status,
    then a read-back that undoes a stale end landed in between."""
    client.set_tag(run_id, ENDING, status)
    client.set_terminated(run_id, status, end_time=end_time)
    run = client.get_run(run_id)
    if run.info.status != status or STALE_REASON in run.data.tags:
        revive(client, run_id, reopen=False)
        client.set_terminated(run_id, status, end_time=end_time)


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

