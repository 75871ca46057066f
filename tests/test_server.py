"""``tracking=server``: a sweep against ``mlflow server`` on a real PostgreSQL with proxied artifacts.

The jobs write nothing to a local store (no shared disk needed), and the report is rebuilt from the
server alone in a folder that never held a store; a server that is down or has lost its database is
named within seconds, and no parent run is made.
"""
import subprocess
import sys
import time

import pytest
from mlflow.tracking import MlflowClient

from tests.conftest import TINY
from tests.servers import free_port, mlflow_server
from tests.helpers import ONE_EPOCH, assert_report_lists, assert_steps_once, depthbench_env, finish, start

SEEDS = ["0", "1", "2"]
# one epoch with its snapshot (TINY's snapshot_epochs=[1]): the report draws it from artifacts read through the proxy
SWEEP = ["-m", *TINY, ONE_EPOCH[0], f"trainer.seed={','.join(SEEDS)}", "trainer.threads=1", "tracking=server"]


def local_stores(folder):
    """What a job would leave if it wrote to a local store instead of the server."""
    return [p for pat in ("mlflow.db", "mlruns", "mlartifacts") for p in folder.rglob(pat)]


@pytest.mark.slow
def test_a_sweep_on_the_postgres_server_is_reported_from_the_server_alone(tmp_path, frame_cache, postgres_db):
    launch, fresh, artifacts = tmp_path / "launch", tmp_path / "fresh", tmp_path / "server-artifacts"
    launch.mkdir(), fresh.mkdir()
    with mlflow_server(postgres_db, artifacts) as server:
        rc, out = finish(start(launch, *SWEEP, f"tracking.uri={server.url}", cache=frame_cache))
        assert rc == 0, out[-3000:]
        client = MlflowClient(server.url)
        runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
        (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
        children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
        assert len(runs) == 1 + len(SEEDS) and len(children) == len(SEEDS)
        assert parent.info.status == "FINISHED" and parent.data.tags["n_children"] == str(len(SEEDS))
        assert sorted(r.data.params["trainer.seed"] for r in children) == SEEDS
        for r in children:
            assert r.info.status == "FINISHED"
            assert r.info.artifact_uri.startswith("mlflow-artifacts:/")  # proxied: the server holds the files
            assert_steps_once(client, r, 2)
        assert list(artifacts.rglob("*.csv"))  # the per-image metrics the report reads, on the server's disk
        assert local_stores(launch) == []

        # the sweep's own report, then one rebuilt where there never was a store, from the server alone
        auto = launch / "reports" / parent.info.run_name / "README.md"
        assert f"report: {auto.relative_to(launch)}" in out or f"report: {auto}" in out, out[-2000:]
        assert "README.md" in {a.path.split("/")[-1] for a in client.list_artifacts(parent.info.run_id, "report")}
        rebuilt = subprocess.run([sys.executable, "-m", "depthbench.report", "--tracking-uri", server.url,
                                  "--sweep", parent.info.run_id, "--out", "rebuilt"], cwd=fresh,
                                 env=depthbench_env(frame_cache), capture_output=True, text=True, timeout=300)
        assert rebuilt.returncode == 0, rebuilt.stdout + rebuilt.stderr
    for readme in (auto, fresh / "rebuilt" / "README.md"):
        assert_report_lists(readme, children)
    assert local_stores(launch) == [] and local_stores(fresh) == []


def test_a_server_that_is_down_is_named_in_seconds(tmp_path, frame_cache):
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    tic = time.monotonic()
    rc, out = finish(start(tmp_path, *SWEEP, f"tracking.uri={url}", cache=frame_cache), timeout=300)
    seconds = time.monotonic() - tic
    assert rc == 2 and "Traceback" not in out, out[-3000:]
    assert f"the MLflow tracking server {url} does not answer" in out and "mlflow server --backend-store-uri" in out
    # MLflow's own retries take ~2 min; ~8 s on 2 idle cores, most of it imports
    assert seconds < 60, f"{seconds:.1f} s"
    assert local_stores(tmp_path) == [] and "sweep parent run" not in out


@pytest.mark.slow
def test_a_server_whose_database_is_gone_is_named_and_no_parent_is_made(tmp_path, frame_cache, postgres_cluster):
    uri = postgres_cluster.create_database("gone")
    try:
        with mlflow_server(uri, tmp_path / "server-artifacts") as server:
            client = MlflowClient(server.url)
            client.create_experiment("depthbench")
            postgres_cluster.drop_database("gone")  # the server runs on; its backend store does not
            tic = time.monotonic()
            rc, out = finish(start(tmp_path, *SWEEP, f"tracking.uri={server.url}", cache=frame_cache), timeout=300)
            seconds = time.monotonic() - tic
            assert rc == 2 and "Traceback" not in out, out[-3000:]
            assert f"the MLflow tracking server {server.url} answers but cannot read its store" in out, out[-3000:]
            assert seconds < 60, f"{seconds:.1f} s"  # as above: seconds, not MLflow's minutes of retries
            assert "sweep parent run" not in out and local_stores(tmp_path) == []
    finally:
        postgres_cluster.drop_database("gone")
