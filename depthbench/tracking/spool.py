"""What a run could not write to its tracking store, kept locally until the store is back.

One JSON line per record (a batch of metrics, an artifact, the run's end) in
``<checkpoint dir>/<run id>.spool.jsonl``; artifact files beside it in ``<run id>.spool/``.
``python -m depthbench.tracking.spool FILE [URI]`` replays it. Replaying twice writes nothing twice:
metrics already in the store (same key and step) are skipped, artifacts are overwritten.
"""
from __future__ import annotations

import json
import logging
import shutil
import sys
from pathlib import Path

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from depthbench.tracking.store import auth_error

__all__ = ["Spool", "replay", "BATCH_LIMIT", "main"]

log = logging.getLogger(__name__)
BATCH_LIMIT = 1000  # MLflow's log_batch cap on metrics per call


class Spool:
    def __init__(self, folder: Path, uri: str, run_id: str) -> None:
        self.path = Path(folder) / f"{run_id}.spool.jsonl"
        self.files = Path(folder) / f"{run_id}.spool"
        self.uri, self.run_id = uri, run_id
        self.counts = {"metrics": 0, "artifacts": 0}

    def exists(self) -> bool:
        return self.path.exists()

    def _append(self, record: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:  # one line per write: a kill loses at most the line being written
            f.write(json.dumps({"uri": self.uri, "run_id": self.run_id, **record}) + "\n")

    def metrics(self, metrics: list[Metric]) -> None:
        self._append({"kind": "metrics", "metrics": [[m.key, m.value, m.timestamp, m.step] for m in metrics]})
        self.counts["metrics"] += len(metrics)

    def artifact(self, local: str, folder: str | None) -> None:
        dest = self.files / (folder or "") / Path(local).name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(local, dest)
        self._append({"kind": "artifact", "file": str(dest.relative_to(self.files)), "folder": folder})
        self.counts["artifacts"] += 1

    def end(self, status: str, tags: dict[str, str]) -> None:
        self._append({"kind": "end", "status": status, "tags": tags})

    def command(self) -> str:
        return f"python -m depthbench.tracking.spool {self.path}"


def replay(path: str | Path, uri: str | None = None) -> dict[str, int]:
    """Writes a spool file into its store (or ``uri``); deletes it once everything is in. Raises if the store is down."""
    path = Path(path)
    files = path.with_suffix("")  # <run id>.spool/
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    written = {"metrics": 0, "skipped": 0, "artifacts": 0, "ends": 0}
    seen: dict[tuple[str, str], set[int]] = {}  # (run, key) → steps already in the store
    for rec in records:
        client, run_id = MlflowClient(uri or rec["uri"]), rec["run_id"]
        if rec["kind"] == "metrics":
            new = []
            for key, value, ts, step in rec["metrics"]:
                steps = seen.get((run_id, key))
                if steps is None:
                    steps = seen[(run_id, key)] = {m.step for m in client.get_metric_history(run_id, key)}
                if step in steps:
                    written["skipped"] += 1
                    continue
                steps.add(step)
                new.append(Metric(key, value, ts, step))
            for i in range(0, len(new), BATCH_LIMIT):
                client.log_batch(run_id, metrics=new[i : i + BATCH_LIMIT])
            written["metrics"] += len(new)
        elif rec["kind"] == "artifact":
            client.log_artifact(run_id, str(files / rec["file"]), rec["folder"])
            written["artifacts"] += 1
        elif rec["kind"] == "end":
            for k, v in rec["tags"].items():
                client.set_tag(run_id, k, v)
            client.set_terminated(run_id, rec["status"])
            written["ends"] += 1
    path.unlink()
    shutil.rmtree(files, ignore_errors=True)
    return written


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or len(argv) > 2:
        print(__doc__.strip() + "\n\nusage: python -m depthbench.tracking.spool FILE [URI]")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        counts = replay(argv[0], argv[1] if len(argv) > 1 else None)
    except FileNotFoundError as e:
        print(f"{e.filename} does not exist: nothing to replay (a replay that succeeded deletes its file).")
        return 2
    except Exception as e:  # the store is still down, most likely: say so, keep the file
        if (refused := auth_error(argv[1] if len(argv) > 1 else f"named in {argv[0]}", e)) is not None:
            print(f"replay of {argv[0]} stopped: {refused} The spool file is kept.")
            return 1
        print(f"replay of {argv[0]} stopped: {type(e).__name__}: {e}\nThe spool file is kept; run the same "
              f"command again once the store answers (pass its URI as a second argument if it moved).")
        return 1
    print(f"replayed {argv[0]}: {counts['metrics']} metrics written ({counts['skipped']} already there), "
          f"{counts['artifacts']} artifacts, {counts['ends']} final status set.")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
