"""What a launcher writes holds no credential: a ``tracking.uri`` with a password in it on the command line has the
password moved to the environment before Hydra reads the command line (``redaction.command_line_without_credentials``),
so ``.hydra/``, ``multirun.yaml``, the job logs and submitit's pickles of each job (overrides and whole config) never
see it, while the jobs still reach the store."""
import subprocess
import sys

import pytest
from mlflow.tracking import MlflowClient

from depthbench.tracking.redaction import CREDENTIAL_ENV
from tests.conftest import TINY
from tests.helpers import ONE_EPOCH, depthbench_env, finish, start
from tests.servers import mlflow_server

SECRET = "s3cr3t-in-the-uri"


@pytest.mark.slow
def test_a_submitit_sweep_writes_no_password_anywhere(tmp_path, frame_cache, monkeypatch):
    for name in CREDENTIAL_ENV:
        monkeypatch.delenv(name, raising=False)
    with mlflow_server(f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "artifacts") as server:
        uri = server.url.replace("http://", f"http://alice:{SECRET}@")  # a server without auth ignores them
        sweep = tmp_path / "multirun"
        rc, out = finish(start(tmp_path, "-m", "hydra/launcher=submitit_local", *TINY, *ONE_EPOCH, "trainer.seed=0,1",
                               "trainer.threads=1", "tracking=server", f"tracking.uri={uri}", "report.auto=false",
                               f"hydra.sweep.dir={sweep}", cache=frame_cache), timeout=900)
        assert rc == 0, out[-3000:]
        runs = MlflowClient(server.url).search_runs(
            [MlflowClient(server.url).get_experiment_by_name("depthbench").experiment_id])
    assert sorted(r.info.status for r in runs) == ["FINISHED"] * 3  # the parent and its two jobs
    pickles = list(sweep.rglob("*.pkl"))
    assert len(pickles) >= 4, pickles  # submitit's: each job's submission and its result
    written = [p for p in tmp_path.rglob("*") if p.is_file() and "server.db" not in p.name]
    assert [p for p in written if SECRET.encode() in p.read_bytes()] == []
    assert SECRET not in out and "tracking URI carried credentials" in out


def test_a_uri_whose_password_differs_from_the_environments_is_refused_before_hydra(tmp_path, frame_cache):
    """Which one would the client use? One paragraph, exit 2, before Hydra has written anything; no password shown."""
    done = subprocess.run([sys.executable, "-m", "depthbench", "tracking=server",
                           f"tracking.uri=http://alice:{SECRET}@127.0.0.1:9", f"hydra.run.dir={tmp_path / 'out'}"],
                          cwd=tmp_path, env=depthbench_env(frame_cache, MLFLOW_TRACKING_USERNAME="alice",
                                                           MLFLOW_TRACKING_PASSWORD="another"),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert done.stderr.startswith("error: the tracking URI http://127.0.0.1:9 carries a user name or password in it "
                                  "that differs from $MLFLOW_TRACKING_PASSWORD")
    assert SECRET not in done.stdout + done.stderr and not (tmp_path / "out").exists()
