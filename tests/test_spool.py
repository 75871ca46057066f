"""A tracking store that goes away: checked before training, spooled during it, replayed after it."""
import socket

import pytest
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from depthbench.tracking import spool
from depthbench.errors import DepthbenchError
from depthbench.tracking import RunTracker, check_store

WRITES = ("log_batch", "log_artifact", "set_tag", "set_terminated", "get_metric_history")


class Outage:
    """Every MLflow client in this process fails its writes while ``down`` (what a dead server looks like)."""

    def __init__(self, monkeypatch):
        self.down = False
        for name in WRITES:
            real = getattr(MlflowClient, name)

            def call(client, *a, _real=real, **k):
                if self.down:
                    raise MlflowException("API request failed: Connection refused")
                return _real(client, *a, **k)

            monkeypatch.setattr(MlflowClient, name, call)


def _steps(uri, run_id, key):
    return sorted(m.step for m in MlflowClient(uri).get_metric_history(run_id, key))


def _files(uri, run_id, path):
    return {f.path for f in MlflowClient(uri).list_artifacts(run_id, path)}


def test_an_outage_mid_run_is_spooled_and_replayed_when_the_run_ends(tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    outage = Outage(monkeypatch)
    with RunTracker(uri, "depthbench", "x", spool_dir=tmp_path / "checkpoints") as t:
        t.log_metrics({"train/loss": 1.0}, step=1)
        t.flush()
        outage.down = True
        t.log_metrics({"train/loss": 0.5}, step=2)
        t.flush()  # refused: spooled, training goes on
        t.log_text("index,abs_rel\n0,0.1\n", "metrics/per_image_epoch_00001.csv")
        assert t.spool.exists() and t.spool.counts == {"metrics": 1, "artifacts": 1}
        outage.down = False
        t.log_metrics({"train/loss": 0.25}, step=3)  # the store is back, but the run waits RETRY_SECONDS
        t.flush()
        assert t.spool.counts["metrics"] == 2
    r = MlflowClient(uri).get_run(t.run_id)
    assert r.info.status == "FINISHED"
    assert _steps(uri, t.run_id, "train/loss") == [1, 2, 3]
    assert _files(uri, t.run_id, "metrics") == {"metrics/per_image_epoch_00001.csv"}
    assert not t.spool.exists() and not t.spool.files.exists()  # replayed, then removed


def test_a_store_still_down_at_the_end_says_what_was_kept_and_how_to_replay_it(tmp_path, monkeypatch, capsys):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    outage = Outage(monkeypatch)
    with pytest.raises(DepthbenchError) as e:
        with RunTracker(uri, "depthbench", "x", spool_dir=tmp_path / "checkpoints") as t:
            t.log_metrics({"train/loss": 1.0}, step=1)
            t.flush()
            outage.down = True
            t.log_metrics({"train/loss": 0.5}, step=2)
            t.log_state({"model": {}}, "checkpoints/final.pt")
    message = str(e.value)
    assert f"run {t.run_id} is not marked FINISHED" in message and str(t.spool.path) in message
    assert f"python -m depthbench.tracking.spool {t.spool.path}" in message
    assert MlflowClient(uri).get_run(t.run_id).info.status == "RUNNING"

    assert spool.main([str(t.spool.path)]) == 1  # still down: says so, keeps the file
    assert "the spool file is kept" in capsys.readouterr().out.lower() and t.spool.exists()
    outage.down = False
    assert spool.main([str(t.spool.path)]) == 0
    assert "1 metrics written (0 already there), 1 artifacts, 1 final status set" in capsys.readouterr().out
    r = MlflowClient(uri).get_run(t.run_id)
    assert r.info.status == "FINISHED" and "logging_seconds" in r.data.tags
    assert _steps(uri, t.run_id, "train/loss") == [1, 2]
    assert _files(uri, t.run_id, "checkpoints") == {"checkpoints/final.pt"}
    assert spool.main([str(t.spool.path)]) == 2  # replayed files are gone; a second replay explains


def test_replay_writes_nothing_twice(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with RunTracker(uri, "depthbench", "x") as t:
        t.log_metrics({"a": 1.0}, step=1)
    s = spool.Spool(tmp_path, uri, t.run_id)
    from mlflow.entities import Metric

    s.metrics([Metric("a", 1.0, 0, 1), Metric("a", 2.0, 0, 2)])  # step 1 reached the store before a timeout
    assert spool.replay(s.path) == {"metrics": 1, "skipped": 1, "artifacts": 0, "ends": 0}
    assert _steps(uri, t.run_id, "a") == [1, 2]


def test_an_unreachable_server_fails_before_the_run_with_what_to_do():
    with socket.socket() as sock:  # a loopback port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    uri = f"http://127.0.0.1:{port}"
    with pytest.raises(DepthbenchError) as e:
        check_store(uri)
    for part in (f"tracking server {uri} does not answer", "mlflow server", "tracking=sqlite"):
        assert part in str(e.value)


def test_a_sqlite_store_that_cannot_be_written_is_named(tmp_path):
    check_store(f"sqlite:///{tmp_path / 'new' / 'mlflow.db'}")  # a missing folder is made, as MLflow would
    (tmp_path / "file").write_text("")
    with pytest.raises(DepthbenchError, match="SQLite store .*file/mlflow.db cannot be written .*tracking.db_file="):
        check_store(f"sqlite:///{tmp_path / 'file' / 'mlflow.db'}")


def test_a_sweep_on_an_unreachable_server_stops_before_any_job(make_cfg, caplog):
    from omegaconf import open_dict

    from depthbench.sweep.callback import SweepCallback
    from tests.conftest import hydra_app

    cfg = make_cfg(hydra_config=True)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with open_dict(cfg):
        cfg.tracking.uri = f"http://127.0.0.1:{port}"
    with pytest.raises(SystemExit) as e:  # not an Exception: Hydra would only warn and start the jobs
        with hydra_app():
            SweepCallback().on_multirun_start(config=cfg)
    assert e.value.code == 2 and f"tracking server http://127.0.0.1:{port} does not answer" in caplog.text
