"""What a run, or a sweep's parent, could not write to its tracking store, kept locally until the store is back.

One JSON line per record in ``<checkpoint dir>/<run id>.spool.jsonl``, artifact files beside it in ``<run id>.spool/``:
a batch of metrics, an artifact, a run's end (status, tags and the time it really ended), or a sweep's end (its
status is decided when it is replayed, from its children's). ``python -m depthbench.tracking.spool FILE [URI]``
replays it, as does the run's own end (or its resume's). Replaying twice writes nothing twice: metrics already in the
store (same key and step) are skipped, artifacts are overwritten.

A spool survives its own damage. A line cut short (``kill -9`` or a full disk mid-append) or not a record of this
spool's run is skipped and named; the other records are replayed, the skipped lines kept in
``<run id>.spool.skipped.jsonl`` and counted in the run's tag ``spool.skipped``. An append after a torn line starts a
line of its own. A replayed end keeps the time the run really ended (the report's wall times and the cost model read
it), undoes an end that the review of stale runs wrote meanwhile, and leaves alone an end from a later time (the run
was resumed and ended since).
"""
from __future__ import annotations

import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.entities import Metric
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.tracking.heartbeat import STALE_REASON, revive
from depthbench.tracking.parent import child_runs, sweep_outcome
from depthbench.tracking.store import STORE_ERRORS, auth_error

__all__ = ["Spool", "Replayed", "replay", "read", "spooled_children", "BATCH_LIMIT", "SUFFIX", "SKIPPED_TAG",
           "SPOOL_ERROR", "main"]

log = logging.getLogger(__name__)
BATCH_LIMIT = 1000  # MLflow's log_batch cap on metrics per call
SUFFIX = ".spool.jsonl"
SKIPPED_TAG = "spool.skipped"  # on a run whose spool had lines that could not be replayed: how many, and where
SPOOL_ERROR = "spool: "  # starts the error of a run ended FAILED because its spool could not be replayed (yet)
STATUSES = ("FINISHED", "FAILED", "KILLED")


class Spool:
    """The spool of run ``run_id`` in ``folder``; ``parent``: the sweep's parent run it is nested under, written in
    each record (and ``name``, the run's, in its end) so that a sweep that ends while its store is down finds and
    names its children's spools from the disk alone."""

    def __init__(self, folder: Path, uri: str, run_id: str, parent: str | None = None, name: str | None = None) -> None:
        self.path = Path(folder) / f"{run_id}{SUFFIX}"
        self.files = Path(folder) / f"{run_id}.spool"
        self.uri, self.run_id, self.parent, self.name = uri, run_id, parent, name
        self.counts = {"metrics": 0, "artifacts": 0}

    def exists(self) -> bool:
        return self.path.exists()

    def _append(self, record: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps({"uri": self.uri, "run_id": self.run_id, **({"parent": self.parent} if self.parent else {}),
                           **record}).encode() + b"\n"
        with open(self.path, "ab") as f:  # one line per write: a kill loses at most the line being written
            if f.tell() > 0 and not _ends_a_line(self.path):
                line = b"\n" + line  # the last write was cut short (a full disk): this record starts a line
            f.write(line)

    def metrics(self, metrics: list[Metric]) -> None:
        self._append({"kind": "metrics", "metrics": [[m.key, m.value, m.timestamp, m.step] for m in metrics]})
        self.counts["metrics"] += len(metrics)

    def artifact(self, local: str, folder: str | None) -> None:
        dest = self.files / (folder or "") / Path(local).name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(local, dest)
        self._append({"kind": "artifact", "file": str(dest.relative_to(self.files)), "folder": folder})
        self.counts["artifacts"] += 1

    def end(self, status: str, tags: dict[str, str], end_time: int | None = None) -> None:
        """The run's end, at ``end_time`` (epoch ms; now by default): what the replay sets, not the replay's time."""
        self._append({"kind": "end", "status": status, "tags": tags, "end_time": end_time or _now(),
                      **({"name": self.name} if self.name else {})})

    def sweep_end(self, tags: dict[str, str], end_time: int, trials: int | None, spools: list[Path],
                  report: str | None = None) -> None:
        """A sweep's end: ``trials`` its search launched (those that opened no run were refused; None for a grid,
        whose every job opens one); ``spools`` are its children's spools, replayed first. The replay ends the parent
        FINISHED or FAILED from its children then, and prints ``report`` (the command that rebuilds its report)."""
        self._append({"kind": "sweep_end", "tags": tags, "end_time": end_time, "trials": trials,
                      "spools": [str(p) for p in spools], **({"report": report} if report else {})})

    def command(self) -> str:
        return f"python -m depthbench.tracking.spool {self.path}"


def _now() -> int:
    return int(time.time() * 1000)


def _ends_a_line(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, 2)
        return f.read(1) == b"\n"


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _strings(d) -> bool:
    return isinstance(d, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in d.items())


def _problem(rec, run_id: str | None) -> str | None:
    """Why ``rec`` is not a record of the spool of ``run_id`` (None: it is one)."""
    if not isinstance(rec, dict) or not isinstance(rec.get("kind"), str):
        return "not a spool record (a JSON object with a kind)"
    if not isinstance(rec.get("uri"), str) or not isinstance(rec.get("run_id"), str):
        return "a record that names no store and run"
    if run_id is not None and rec["run_id"] != run_id:
        return f"a record of run {rec['run_id']}, not of run {run_id} whose spool this is"
    kind = rec["kind"]
    if kind == "metrics":
        ok = isinstance(rec.get("metrics"), list) and all(
            isinstance(m, list) and len(m) == 4 and isinstance(m[0], str) and _number(m[1])
            and isinstance(m[2], int) and isinstance(m[3], int) for m in rec["metrics"])
        return None if ok else "a metrics record whose metrics are not [key, value, timestamp, step]"
    if kind == "artifact":
        name, folder = rec.get("file"), rec.get("folder")
        if not isinstance(name, str) or not (folder is None or isinstance(folder, str)):
            return "an artifact record without its file"
        if Path(name).is_absolute() or ".." in Path(name).parts:  # only files of its own folder are uploaded
            return f"an artifact record whose file {name!r} lies outside its spool folder"
        return None
    if kind == "end":
        ok = rec.get("status") in STATUSES and _strings(rec.get("tags")) and isinstance(rec.get("end_time", 0), int)
        return None if ok else "an end record without a status and tags"
    if kind == "sweep_end":
        ok = (_strings(rec.get("tags")) and isinstance(rec.get("end_time"), int)
              and (rec.get("trials") is None or isinstance(rec["trials"], int))
              and isinstance(rec.get("spools"), list) and all(isinstance(p, str) for p in rec["spools"]))
        return None if ok else "a sweep's end record without its tags, end time and children"
    return f"a record of an unknown kind {kind!r}"


def read(path: Path) -> tuple[list[tuple[int, dict]], list[tuple[int, str, bytes]]]:
    """The records of a spool file as (line number, record), and its lines that are none as (line number, why, line).
    Each record is of the run the file is named after (``<run id>.spool.jsonl``)."""
    path = Path(path)
    run_id = path.name[: -len(SUFFIX)] if path.name.endswith(SUFFIX) else None  # a renamed file: its first record's
    records, damaged = [], []
    for n, raw in enumerate(path.read_bytes().split(b"\n"), 1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except ValueError as e:  # JSON or UTF-8
            damaged.append((n, f"not a whole JSON line ({type(e).__name__}): cut short by a kill or a full disk "
                               f"mid-write, or not written by depthbench", raw))
            continue
        if (why := _problem(rec, run_id)) is not None:
            damaged.append((n, why, raw))
            continue
        run_id = rec["run_id"]
        records.append((n, rec))
    return records, damaged


@dataclass
class Replayed:
    """What a replay wrote: metrics written and ``skipped`` (already in the store), artifacts and ends; the lines it
    could not replay (``damaged``: "line N: why") and where they are ``kept``; ends it left to a later one the store
    holds (``superseded``); a sweep's children that did not finish (``failed``) and its report's command."""
    metrics: int = 0
    skipped: int = 0
    artifacts: int = 0
    ends: int = 0
    damaged: list[str] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    superseded: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    reports: list[str] = field(default_factory=list)

    def add(self, other: "Replayed") -> None:
        for k, v in vars(other).items():
            setattr(self, k, getattr(self, k) + v)

    def summary(self, path) -> str:
        lines = [f"replayed {path}: {self.metrics} metrics written ({self.skipped} already there), {self.artifacts} "
                 f"artifacts, {self.ends} final status set."]
        if self.damaged:
            lines.append(f"{len(self.damaged)} line(s) could not be replayed and were skipped (kept in "
                         f"{', '.join(map(str, self.kept))}):" + "".join(f"\n  {d}" for d in self.damaged))
        lines += [f"not set: {s}" for s in self.superseded]
        if self.failed:
            lines.append(f"{len(self.failed)} of the sweep's jobs did not finish:"
                         + "".join(f"\n  {f}" for f in self.failed))
        lines += [f"rebuild the sweep's report: {r}" for r in self.reports]
        return "\n".join(lines)


def _apply_end(client: MlflowClient, run_id: str, status: str, tags: dict[str, str], end_time: int | None) -> bool:
    """Ends the run as its spool says, unless the store holds an end of its own from a later time (False)."""
    run = client.get_run(run_id)
    stale = STALE_REASON in run.data.tags
    if (run.info.status != "RUNNING" and not stale and end_time is not None and run.info.end_time
            and run.info.end_time > end_time):
        return False
    revive(client, run_id, reopen=False, why="before its own end, kept in a spool, was replayed")
    if run.data.tags.get("error", "").startswith(SPOOL_ERROR) and "error" not in tags:
        client.delete_tag(run_id, "error")  # its spool is in now: the run's own end says whether it failed
    if "spool.error" in run.data.tags:
        client.delete_tag(run_id, "spool.error")
    for k, v in tags.items():
        client.set_tag(run_id, k, v)
    client.set_terminated(run_id, status, end_time=end_time)
    return True


def _open_run(client: MlflowClient, run_id: str, uri: str, path: Path) -> None:
    try:
        client.get_run(run_id)
    except MlflowException as e:
        if e.error_code != "RESOURCE_DOES_NOT_EXIST":
            raise
        raise DepthbenchError(f"the store {uri} holds no run {run_id}, so its spool {path} cannot be replayed there: "
                              f"pass the URI of the store the run was made in as a second argument (python -m "
                              f"depthbench.tracking.spool {path} URI). The spool file is kept.") from None


def replay(path: str | Path, uri: str | None = None) -> Replayed:
    """Writes a spool file into its store (or ``uri``); deletes it once every record is in. A damaged line is skipped
    and named (``Replayed.damaged``). Raises a store error while the store is down (the file is kept) and
    ``DepthbenchError`` when the store does not hold the run or the file cannot be read."""
    path = Path(path)
    try:
        records, damaged = read(path)
    except FileNotFoundError:
        raise
    except OSError as e:  # not the store's fault: say so (a store error would be spooled again)
        raise DepthbenchError(f"the spool file {path} cannot be read ({e.strerror or e}): make it readable and run "
                              f"python -m depthbench.tracking.spool {path} again.") from None
    files = path.with_suffix("")  # <run id>.spool/
    done = Replayed()
    seen: dict[tuple[str, str], set[int]] = {}  # (run, key) → steps already in the store
    opened: set[str] = set()
    for n, rec in records:
        store = uri or rec["uri"]
        client, run_id, kind = MlflowClient(store), rec["run_id"], rec["kind"]
        if run_id not in opened:
            _open_run(client, run_id, store, path)
            opened.add(run_id)
        try:
            if kind == "metrics":
                new = []
                for key, value, ts, step in rec["metrics"]:
                    steps = seen.get((run_id, key))
                    if steps is None:
                        steps = seen[(run_id, key)] = {m.step for m in client.get_metric_history(run_id, key)}
                    if step in steps:
                        done.skipped += 1
                        continue
                    steps.add(step)
                    new.append(Metric(key, value, ts, step))
                for i in range(0, len(new), BATCH_LIMIT):
                    client.log_batch(run_id, metrics=new[i : i + BATCH_LIMIT])
                done.metrics += len(new)
            elif kind == "artifact":
                local = files / rec["file"]
                if not local.is_file():  # an OSError here would read as the store being down
                    damaged.append((n, f"its file {local} is missing", json.dumps(rec).encode()))
                    continue
                client.log_artifact(run_id, str(local), rec["folder"])
                done.artifacts += 1
            elif kind == "end":
                if _apply_end(client, run_id, rec["status"], rec["tags"], rec.get("end_time")):
                    done.ends += 1
                else:
                    done.superseded.append(f"run {run_id}'s spooled end ({rec['status']}): the store holds a later end")
            elif kind == "sweep_end":
                done.add(_replay_sweep_end(client, store, run_id, rec))
        except MlflowException as e:
            if e.error_code != "INVALID_PARAMETER_VALUE":  # an outage or a refusal: the file is kept for later
                raise
            damaged.append((n, f"the store refused it ({str(e)[:200]})", json.dumps(rec).encode()))
    if damaged:
        done.add(_keep_damaged(path, damaged, uri or next((r["uri"] for _, r in records), None)))
    path.unlink()
    shutil.rmtree(files, ignore_errors=True)
    return done


def _replay_sweep_end(client: MlflowClient, uri: str, parent_id: str, rec: dict) -> Replayed:
    """The children's spools first (their ends decide the sweep's), then the parent's end from its children."""
    done = Replayed()
    for child in rec["spools"]:
        if Path(child).exists():
            done.add(replay(child, uri))
    runs = child_runs(uri, parent_id)
    refused = 0 if rec.get("trials") is None else max(0, rec["trials"] - len(runs))
    status, failed, counts = sweep_outcome(runs, refused)
    if _apply_end(client, parent_id, status, {**rec["tags"], **counts}, rec["end_time"]):
        done.ends += 1
    else:
        done.superseded.append(f"sweep {parent_id}'s spooled end: the store holds a later end")
    done.failed = [f"{r.info.run_name} ({r.info.run_id}): {r.info.status} {r.data.tags.get('error', '')}".rstrip()
                   for r in failed] + ([f"{refused} trial(s) refused before a run opened"] if refused else [])
    done.reports = [rec["report"]] if isinstance(rec.get("report"), str) else []
    return done


def _keep_damaged(path: Path, damaged: list[tuple[int, str, bytes]], uri: str | None) -> Replayed:
    """The lines that were not replayed, counted in the run's tag ``spool.skipped`` and kept beside the spool (appended
    last, once the store took the tag: a replay that stops before it does not keep them twice)."""
    kept = path.with_suffix(".skipped.jsonl")
    run_id = path.name[: -len(SUFFIX)] if path.name.endswith(SUFFIX) else None
    if uri and run_id:
        numbers = ", ".join(str(n) for n, _, _ in damaged)
        MlflowClient(uri).set_tag(run_id, SKIPPED_TAG, f"{len(damaged)} line(s) of its spool could not be replayed "
                                                       f"(line {numbers}); kept in {kept}")
    try:
        with open(kept, "a", encoding="utf-8") as f:
            f.write("".join(json.dumps({"spool": str(path), "line": n, "why": why,
                                        "text": raw.decode("utf-8", "replace")}) + "\n" for n, why, raw in damaged))
    except OSError as e:
        raise DepthbenchError(f"{len(damaged)} line(s) of the spool {path} cannot be replayed, and {kept} cannot be "
                              f"written to keep them ({e.strerror or e}): free the disk or make the folder writable, "
                              f"then run python -m depthbench.tracking.spool {path} again.") from None
    return Replayed(damaged=[f"line {n}: {why}" for n, why, _ in damaged], kept=[kept])


def spooled_children(folder: Path, parent_id: str) -> list[tuple[Path, dict | None]]:
    """The spools in ``folder`` of the runs nested under the sweep ``parent_id``, each with its end record (None: the
    run's end is not in it), read from the disk alone (for a sweep that ends while its store is down)."""
    found = []
    for path in sorted(Path(folder).glob(f"*{SUFFIX}")) if Path(folder).is_dir() else []:
        try:
            records = [rec for _, rec in read(path)[0]]
        except OSError:
            continue
        if any(rec.get("parent") == parent_id for rec in records):
            found.append((path, next((rec for rec in reversed(records) if rec["kind"] == "end"), None)))
    return found


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or len(argv) > 2:
        print(__doc__.strip() + "\n\nusage: python -m depthbench.tracking.spool FILE [URI]")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    uri = argv[1] if len(argv) > 1 else None
    try:
        done = replay(argv[0], uri)
    except FileNotFoundError as e:
        print(f"{e.filename} does not exist: nothing to replay (a replay that succeeded deletes its file).")
        return 2
    except DepthbenchError as e:
        print(f"replay of {argv[0]} stopped: {e}")
        return 2
    except STORE_ERRORS as e:  # the store is still down: say so, keep the file
        if (refused := auth_error(uri or f"named in {argv[0]}", e)) is not None:
            print(f"replay of {argv[0]} stopped: {refused} The spool file is kept.")
            return 1
        print(f"replay of {argv[0]} stopped: the store does not answer ({type(e).__name__}: {str(e)[:300]})\nThe "
              f"spool file is kept; run the same command again once the store answers (pass its URI as a second "
              f"argument if it moved).")
        return 1
    print(done.summary(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
