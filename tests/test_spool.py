"""A tracking store that goes away: checked before training, spooled during it, replayed after it; a spool that is
itself damaged (a line cut by a kill or a full disk, a foreign line) replays what is whole."""
import errno
import json
import os
import socket
import time

import pytest
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from depthbench.tracking import spool
from depthbench.errors import DepthbenchError
from depthbench.tracking import RunTracker, check_store
from tests.conftest import premade_store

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
    assert spool.replay(s.path) == spool.Replayed(metrics=1, skipped=1)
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


# -- a spool that is itself damaged --------------------------------------------------------------------------------

def _open_run(uri):
    """A RUNNING run, as a job leaves it when its end could only be spooled."""
    from depthbench.tracking import ensure_experiment

    return MlflowClient(uri).create_run(ensure_experiment(uri, "depthbench"), run_name="x").info.run_id


def _write_on_a_full_disk(folder, uri, run_id, end_ms) -> None:
    """A forked process appends to a run's spool until its disk is full mid-line, then once there is room again (a
    file size limit: a write past it fails with EFBIG, as one on a full disk fails with ENOSPC)."""
    import resource
    import signal

    from mlflow.entities import Metric

    pid = os.fork()
    if pid == 0:  # the child: only os._exit leaves it, whatever happens
        code = 3
        try:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            s = spool.Spool(folder, uri, run_id)
            s.metrics([Metric("a", 1.0, 0, 1)])
            soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
            resource.setrlimit(resource.RLIMIT_FSIZE, (s.path.stat().st_size + 100, hard))  # 100 bytes of room
            try:
                s.metrics([Metric("a", float(i), 0, i) for i in range(2, 400)])  # ~10 kB
            except OSError as e:
                code = 0 if e.errno == errno.EFBIG else 5
            resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))  # room again
            s.metrics([Metric("a", 4.0, 0, 400)])
            s.end("FINISHED", {"logging_seconds": "0.1"}, end_ms)
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, "the write past the limit did not fail with EFBIG"


def test_a_line_cut_by_a_full_disk_is_skipped_and_named_and_the_rest_replayed(tmp_path, capsys):
    uri = premade_store(tmp_path)
    run_id = _open_run(uri)
    ended = int(time.time() * 1000) - 60_000  # the run really ended a minute before the store came back
    _write_on_a_full_disk(tmp_path, uri, run_id, ended)
    path = tmp_path / f"{run_id}.spool.jsonl"
    lines = path.read_bytes().split(b"\n")
    assert len(lines[1]) == 100 and lines[2].startswith(b'{"uri"')  # the next record starts a line of its own
    with open(path, "a") as f:
        f.write('{"hello": "a line some other tool wrote"}\n')

    assert spool.main([str(path)]) == 0
    told = capsys.readouterr().out
    assert "2 metrics written (0 already there), 0 artifacts, 1 final status set" in told
    assert "2 line(s) could not be replayed and were skipped" in told
    assert "line 2: not a whole JSON line" in told and "line 5: not a spool record" in told
    r = MlflowClient(uri).get_run(run_id)
    assert r.info.status == "FINISHED" and r.info.end_time == ended  # when it ended, not when it was replayed
    assert _steps(uri, run_id, "a") == [1, 400]
    kept = tmp_path / f"{run_id}.spool.skipped.jsonl"
    assert "line 2, 5" in r.data.tags[spool.SKIPPED_TAG] and str(kept) in r.data.tags[spool.SKIPPED_TAG]
    assert [json.loads(line)["line"] for line in kept.read_text().splitlines()] == [2, 5]
    assert not path.exists()


def test_a_torn_spool_line_does_not_leave_the_run_running(tmp_path):
    """A job killed (kill -9) mid-append while its store was down, resumed once the store is back: the spool that its
    first process left ends in a torn line, which the resumed run's end skips, replaying the rest."""
    from mlflow.entities import Metric

    uri = premade_store(tmp_path)
    run_id = _open_run(uri)
    left = spool.Spool(tmp_path / "checkpoints", uri, run_id)  # what the killed process wrote
    left.metrics([Metric("train/loss", 1.0, 0, 1)])
    left.metrics([Metric("train/loss", 0.9, 0, 2)])
    whole = left.path.read_bytes()
    left.path.write_bytes(whole[: len(whole) - 20])  # the kill came 20 bytes before the end of the second line
    with RunTracker(uri, "depthbench", "x", run_id=run_id, spool_dir=tmp_path / "checkpoints") as t:
        t.log_metrics({"train/loss": 0.8}, step=3)
    r = MlflowClient(uri).get_run(run_id)
    assert r.info.status == "FINISHED"
    assert _steps(uri, run_id, "train/loss") == [1, 3]  # step 2 died with the kill; step 1 was replayed
    assert "line 2" in r.data.tags[spool.SKIPPED_TAG]
    assert not t.spool.exists()


def test_a_spool_that_cannot_be_read_ends_the_run_failed_and_says_what_to_do(tmp_path):
    uri = premade_store(tmp_path)
    with pytest.raises(DepthbenchError) as e:
        with RunTracker(uri, "depthbench", "x", spool_dir=tmp_path / "checkpoints") as t:
            t.spool.path.mkdir(parents=True)  # something else where the spool file should be
    r = MlflowClient(uri).get_run(t.run_id)
    assert r.info.status == "FAILED" and r.data.tags["error"].startswith(spool.SPOOL_ERROR)
    assert f"{t.spool.path} cannot be read" in r.data.tags["error"]
    assert "ended FINISHED, but" in str(e.value) and t.spool.command() in str(e.value)


def test_a_replayed_end_keeps_its_time_and_undoes_a_stale_end(tmp_path, capsys):
    from depthbench import tracking
    from depthbench.tracking import process

    uri = premade_store(tmp_path)
    run_id = _open_run(uri)
    ended = int(time.time() * 1000) - 120_000
    spool.Spool(tmp_path, uri, run_id).end("FINISHED", {"logging_seconds": "0.2"}, ended)
    # the store came back; the next job's review found the run RUNNING and its process gone
    gone = process.Verdict("gone", "its process 1 on vm no longer exists", ended - 30_000)
    tracking.end_stale_run(uri, run_id, lambda tags, start_ms: gone, "the next job")
    assert spool.main([str(tmp_path / f"{run_id}.spool.jsonl")]) == 0
    r = MlflowClient(uri).get_run(run_id)
    assert r.info.status == "FINISHED" and r.info.end_time == ended
    assert tracking.STALE_REASON not in r.data.tags and "error" not in r.data.tags
    assert "kept in a spool, was replayed" in r.data.tags["stale.mistaken"]

    # an end the store holds from a later time (the run was resumed and ended since) stands
    later = MlflowClient(uri).create_run(r.info.experiment_id).info.run_id
    spool.Spool(tmp_path, uri, later).end("FAILED", {"error": "an old failure"}, ended)
    MlflowClient(uri).set_terminated(later, "FINISHED", end_time=ended + 60_000)
    assert spool.main([str(tmp_path / f"{later}.spool.jsonl")]) == 0
    assert f"not set: run {later}'s spooled end (FAILED): the store holds a later end" in capsys.readouterr().out
    r = MlflowClient(uri).get_run(later)
    assert r.info.status == "FINISHED" and r.info.end_time == ended + 60_000 and "error" not in r.data.tags


def test_a_spool_replayed_into_a_store_without_its_run_is_kept(tmp_path, capsys):
    uri = premade_store(tmp_path)
    run_id = _open_run(uri)
    s = spool.Spool(tmp_path, uri, run_id)
    s.end("FINISHED", {})
    (tmp_path / "other").mkdir()
    other = premade_store(tmp_path / "other")
    _open_run(other)
    assert spool.main([str(s.path), other]) == 2
    assert f"the store {other} holds no run {run_id}" in capsys.readouterr().out and s.exists()
