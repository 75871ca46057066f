"""A store opened to read runs back (``StoreReader``): an experiment, a sweep's parent, the runs a filter selects, their
metric histories and their artifact files. What the report builds from them is ``depthbench.report.query``'s."""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.tracking.history import histories
from depthbench.tracking.store import auth_error, existing_store, local_artifacts, short_retries

__all__ = ["StoreReader", "MAX_RUNS"]

log = logging.getLogger(__name__)
MAX_RUNS = 50000  # runs one selection reads (MLflow pages through them)


class StoreReader:
    """One store, read only: ``uri`` is a ``sqlite:///`` file that must exist (MLflow would silently create an empty
    one) or a server, which then fails in seconds rather than after MLflow's minutes of retries."""

    def __init__(self, uri: str) -> None:
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per file read otherwise
        short_retries()
        existing_store(uri)
        self.uri, self.client = uri, MlflowClient(uri)

    def experiment_id(self, name: str) -> str:
        try:
            exp = self.client.get_experiment_by_name(name)
        except Exception as e:  # MlflowException, or requests' connection errors for a server
            if (refused := auth_error(self.uri, e, name)) is not None:
                raise refused from None
            first = str(e).splitlines()[0][:300] if str(e) else type(e).__name__
            raise DepthbenchError(f"cannot reach the MLflow store at {self.uri} ({first}): check --tracking-uri, start "
                                  f"the server (mlflow server …), or make the file readable.") from None
        if exp is None:
            names = ", ".join(e.name for e in self.client.search_experiments()) or "none"
            raise DepthbenchError(f"no experiment {name!r} in {self.uri} (it has: {names}): pass --experiment NAME.")
        return exp.experiment_id

    def sweep_parent(self, experiment_id: str, sweep: str):
        """A sweep's parent run by its run id, its run name (sweep-YYYYmmdd-HHMMSS), or ``latest``."""
        if sweep == "latest":
            parents = self.client.search_runs([experiment_id], "tags.sweep = 'true'",
                                              order_by=["attributes.start_time DESC"], max_results=1)
        else:
            parents = self.client.search_runs([experiment_id],
                                              f"tags.sweep = 'true' AND attributes.run_name = '{sweep}'")
            parents = parents or [r for r in self.client.search_runs([experiment_id], "tags.sweep = 'true'")
                                  if r.info.run_id == sweep]
        if not parents:
            raise DepthbenchError(f"no sweep {sweep!r} in this experiment: pass a sweep's parent run id or name "
                                  f"(mlflow ui lists them as sweep-…), or --sweep latest.")
        return parents[0]

    def runs(self, experiment_id: str, filters: list[str]) -> list:
        """The runs matching every one of ``filters`` (MLflow's syntax), oldest first."""
        try:
            return list(self.client.search_runs([experiment_id], " AND ".join(filters), max_results=MAX_RUNS,
                                                order_by=["attributes.start_time ASC"]))
        except MlflowException as e:
            raise DepthbenchError(f"MLflow rejected the selection ({str(e).splitlines()[0][:300]}): a filter reads "
                                  f"like \"params.model = 'transfer' AND tags.data_source = 'nyu'\".") from None

    def histories(self, run_ids: list[str], keys: tuple[str, ...], workers: int, sql: bool | None = None) -> list:
        """``tracking.history.histories`` of this store (SQL on a SQLite file whose schema fits, else this client)."""
        return histories(self.uri, run_ids, keys, workers, client=self.client, sql=sql)

    def artifacts(self, run_id: str, artifact_uri: str, folder: str) -> list[str]:
        """The files of a run's artifact ``folder``: listed in place on a local artifact store; [] when unreadable."""
        local = local_artifacts(artifact_uri)
        try:
            if local:
                return sorted(f"{folder}/{p.name}" for p in (local / folder).glob("*") if p.is_file())
            return sorted(a.path for a in self.client.list_artifacts(run_id, folder))
        except Exception as e:  # a lost artifact store must not hide the run: it shows as incomplete
            log.warning("cannot list %s of run %s: %s", folder, run_id, e)
            return []

    def artifact(self, run_id: str, artifact_uri: str, path: str, tmp: str) -> Path:
        """A local path to one artifact file: the file itself on a local store, else a download under ``tmp``."""
        local = local_artifacts(artifact_uri)
        return local / path if local else Path(self.client.download_artifacts(run_id, path, tempfile.mkdtemp(dir=tmp)))
