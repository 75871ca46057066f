"""Faults as a user meets them, through ``python -m depthbench``: each test says what survived and what the user is
told.

Real processes, real signals, a real MLflow server on a loopback port; no mocks.
"""
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench import tracking
from depthbench.errors import DepthbenchError
from depthbench.tracking import ensure_experiment
from depthbench.tracking.models import FAILED_TAG
from tests.conftest import TINY
from tests.servers import start_mlflow_server, stop_server, wait_for
from tests.helpers import LONG, ONE_EPOCH, depthbench_env, start, finish, checkpoint_files, tiny_disk


def only_run(uri):
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert len(runs) == 1, [r.info.run_name for r in runs]
    return client, runs[0]


def assert_every_step_once(client, r, n_steps):
    for key in r.data.metrics:
        steps = [m.step for m in client.get_metric_history(r.info.run_id, key)]
        assert len(steps) == len(set(steps)), f"{key}: duplicated steps"
    assert sorted(m.step for m in client.get_metric_history(r.info.run_id, "train/loss")) == list(range(1, n_steps + 1))
    assert [m.step for m in client.get_metric_history(r.info.run_id, "test_norm/rmse")] == [8, 16, 24]


@pytest.mark.slow
def test_kill_9_mid_run_then_resume_continues_the_same_run(tmp_path, frame_cache):
    proc = start(tmp_path, *LONG, cache=frame_cache)
    wait_for(lambda: checkpoint_files(tmp_path / "checkpoints") or proc.poll() is not None, what="a checkpoint")
    proc.kill()  # SIGKILL: no handler runs, the run stays RUNNING, the last checkpoint is what is left
    proc.communicate()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client, killed = only_run(uri)
    assert killed.info.status == "RUNNING"
    (ckpt,) = checkpoint_files(tmp_path / "checkpoints")

    rc, out = finish(start(tmp_path, *LONG, "resume=true", cache=frame_cache))
    assert rc == 0, out[-3000:]
    assert "resumed at epoch" in out
    client, r = only_run(uri)  # the same run, continued
    assert r.info.run_id == killed.info.run_id and r.info.status == "FINISHED"
    assert_every_step_once(client, r, 24)
    assert not ckpt.exists()


@pytest.mark.slow
def test_the_same_configuration_started_twice_at_once_runs_once(tmp_path, frame_cache):
    """Two processes of one configuration (a double submission, a sweep re-run over a live one): the first to lock it
    runs it; the other is refused at once, naming the first's host and pid, and touches neither checkpoint nor run."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    ensure_experiment(uri, "depthbench")  # an initialised store (a fresh one must not be created by two at once)
    procs = [start(tmp_path, *LONG, "resume=true", cache=frame_cache) for _ in range(2)]
    ended = [(proc, *finish(proc)) for proc in procs]
    (winner, _, _), = [e for e in ended if e[1] == 0] or pytest.fail("\n\n".join(out[-3000:] for _, _, out in ended))
    (_, rc, refused), = [e for e in ended if e[0] is not winner]
    assert rc == 2 and "Traceback" not in refused, refused[-3000:]
    assert f"is being run by process {winner.pid} on host {socket.gethostname()}" in refused, refused[-3000:]
    client, r = only_run(uri)  # the refused process opened no run
    assert r.info.status == "FINISHED"
    assert_every_step_once(client, r, 24)
    assert not list((tmp_path / "checkpoints").iterdir())  # no checkpoint, no lock file left


def _not_ready_models(uri):
    """The LoggedModels of the store's runs that are not READY yet (an empty list while there is none or no store)."""
    try:
        client = MlflowClient(uri)
        exp = client.get_experiment_by_name("depthbench")
        return [m for m in client.search_logged_models([exp.experiment_id]) if str(m.status) != "READY"]
    except Exception:  # the job holds the SQLite file for a moment: ask again
        return []


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_job_stopped_while_logging_its_model_resumes_without_training(tmp_path, frame_cache, sig):
    """The tail checkpoint (after the last step) is there when a job is killed while MLflow exports its model; the
    cut-off model is never registered or loaded, and the resume trains nothing and ends with one READY model."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    ensure_experiment(uri, "depthbench")
    tail = [*TINY, "tracking.log_models=final", "trainer.threads=1"]  # 2 epochs of 2 steps, a checkpoint each
    proc = start(tmp_path, *tail, cache=frame_cache)
    wait_for(lambda: _not_ready_models(uri) or proc.poll() is not None, timeout=300, what="a model being logged")
    proc.send_signal(sig)
    rc, out = finish(proc)
    assert rc != 0, out[-3000:]
    client, killed = only_run(uri)
    run_id = killed.info.run_id
    (cut,) = client.search_logged_models([killed.info.experiment_id])
    if sig == signal.SIGKILL:  # nothing ran after the kill: the run and its model are as the process left them
        assert killed.info.status == "RUNNING" and str(cut.status) == "PENDING"
    else:
        assert (killed.info.status == "KILLED" and str(cut.status) == "FAILED"
                and "KeyboardInterrupt" in cut.tags[FAILED_TAG])
    with pytest.raises(DepthbenchError, match="no READY logged model"):
        tracking.register_model(uri, run_id, "depth", "a model cut off while it was logged")
    with pytest.raises(DepthbenchError, match="rather than READY"):
        tracking.ready_model_uri(f"runs:/{run_id}/model", uri)
    (path,) = checkpoint_files(tmp_path / "checkpoints")
    ckpt = torch.load(path, weights_only=True)
    assert {k: ckpt["loop"][k] for k in ("epoch", "batch", "step")} == {"epoch": 1, "batch": 2, "step": 4}

    rc, out = finish(start(tmp_path, *tail, "resume=true", cache=frame_cache))
    assert rc == 0, out[-3000:]
    assert "resumed at epoch 1, batch 2, step 4" in out
    client, r = only_run(uri)
    assert r.info.run_id == run_id and r.info.status == "FINISHED"
    for key in r.data.metrics:
        steps = [m.step for m in client.get_metric_history(run_id, key)]
        assert len(steps) == len(set(steps)), f"{key}: duplicated steps"
    assert sorted(m.step for m in client.get_metric_history(run_id, "train/loss")) == [1, 2, 3, 4]
    final = torch.load(client.download_artifacts(run_id, "checkpoints/final.pt", str(tmp_path)), weights_only=True)
    assert all(torch.equal(final["model"][k], v) for k, v in ckpt["model"].items())  # not trained any further
    models = client.search_logged_models([r.info.experiment_id])
    (ready,) = [m for m in models if str(m.status) == "READY"]
    assert ready.name == "model" and [str(m.status) for m in models if m is not ready] == ["FAILED"]
    assert tracking.ready_model_uri(f"runs:/{run_id}/model", uri) == f"models:/{ready.model_id}"
    version = tracking.register_model(uri, run_id, "depth", "the resumed run's model")
    assert client.get_model_version("depth", str(version)).source == f"models:/{ready.model_id}"
    assert not list((tmp_path / "checkpoints").iterdir())


@pytest.mark.slow
def test_a_server_killed_mid_run_loses_no_metric(tmp_path, frame_cache):
    store, artifacts = f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "server-artifacts"
    server = start_mlflow_server(store, artifacts)
    uri = server.url
    try:
        proc = start(tmp_path, *LONG, "tracking=server", f"tracking.uri={uri}", cache=frame_cache)
        wait_for(lambda: checkpoint_files(tmp_path / "checkpoints") or proc.poll() is not None, what="a checkpoint")
        stop_server(server, signal.SIGKILL)  # a crash: no handler runs
        rc, out = finish(proc)
        # training finished; the store could not be told: exit 2 with what was kept and the command
        assert rc == 2, out[-3000:]
        assert "training goes on" in out and "Traceback" not in out
        (spool_file,) = (tmp_path / "checkpoints").glob("*.spool.jsonl")
        assert f"python -m depthbench.tracking.spool {spool_file}" in out
        assert "kept in" in out and "is not marked FINISHED" in out

        server = start_mlflow_server(store, artifacts, port=server.port)
        replay = subprocess.run([sys.executable, "-m", "depthbench.tracking.spool", str(spool_file)],
                                capture_output=True, text=True, timeout=120, env=depthbench_env(frame_cache))
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert "1 final status set" in replay.stdout
        client, r = only_run(uri)
        assert r.info.status == "FINISHED"
        assert_every_step_once(client, r, 24)
        assert "final.pt" in {f.path.split("/")[-1] for f in client.list_artifacts(r.info.run_id, "checkpoints")}
        assert not spool_file.exists()
    finally:
        stop_server(server)


@pytest.mark.slow
def test_a_server_killed_in_a_sweeps_last_job_exits_1_and_the_sweeps_end_is_replayed(tmp_path, frame_cache):
    store, artifacts = f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "server-artifacts"
    server = start_mlflow_server(store, artifacts)
    backend = MlflowClient(store)  # the server's own database: readable while the server is dead

    def runs():
        exp = backend.get_experiment_by_name("depthbench")
        return backend.search_runs([exp.experiment_id]) if exp is not None else []

    try:
        # a first job of one epoch, then the last one of 12 (LONG's)
        phases = [o for o in LONG if o.startswith("schedule.phases=")][-1].split("=", 1)[1]
        proc = start(tmp_path, "-m", *LONG, f"schedule.phases=[{{start:0,end:1,lr:1e-3,batch_size:2}}],{phases}",
                     "tracking=server", f"tracking.uri={server.url}", cache=frame_cache)
        # the last job has its run and its first checkpoint (the first job's was removed as it finished)
        wait_for(lambda: proc.poll() is not None or (len(runs()) == 3 and checkpoint_files(tmp_path / "checkpoints")),
                 timeout=600, what="the sweep's last job")
        stop_server(server, signal.SIGKILL)  # a crash: no handler runs
        rc, out = finish(proc)
        assert rc == 1, out[-3000:]  # not 0: Hydra would have turned the callback's exception into a warning
        assert "Traceback" not in out, out[-3000:]
        (parent,) = [r for r in runs() if r.data.tags.get("sweep") == "true"]
        (last,) = [r for r in runs() if r.data.tags.get("sweep") != "true" and r.info.status != "FINISHED"]
        assert parent.info.status == last.info.status == "RUNNING"
        parent_spool = tmp_path / "checkpoints" / f"{parent.info.run_id}.spool.jsonl"
        last_spool = tmp_path / "checkpoints" / f"{last.info.run_id}.spool.jsonl"
        assert "failed at the sweep's end" in out and f"python -m depthbench.tracking.spool {parent_spool}" in out
        assert "Jobs whose end is not in the store yet:" in out
        assert f"{last.info.run_name} ({last.info.run_id}): FINISHED, its end kept in {last_spool}" in out, out[-3000:]

        server = start_mlflow_server(store, artifacts, port=server.port)
        replayed_at = int(time.time() * 1000)
        replay = subprocess.run([sys.executable, "-m", "depthbench.tracking.spool", str(parent_spool)],
                                capture_output=True, text=True, timeout=300, env=depthbench_env(frame_cache))
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert "2 final status set" in replay.stdout and "did not finish" not in replay.stdout  # the job's, the sweep's
        assert "rebuild the sweep's report: python -m depthbench.report" in replay.stdout
        client = MlflowClient(server.url)
        p, job = client.get_run(parent.info.run_id), client.get_run(last.info.run_id)
        assert p.info.status == job.info.status == "FINISHED"
        assert job.info.end_time <= p.info.end_time < replayed_at  # when the sweep ended, not when it was replayed
        assert p.data.tags["n_children"] == "2" and "sweep_seconds" in p.data.tags
        assert_every_step_once(client, job, 24)
        assert not parent_spool.exists() and not last_spool.exists()
    finally:
        stop_server(server)


@pytest.mark.slow
def test_two_sweeps_at_once_on_one_store(tmp_path, frame_cache):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    ensure_experiment(uri, "depthbench")  # an initialised store (a fresh one must not be created by two at once)
    seeds = {"a": "0,1", "b": "2,3"}
    procs = {k: start(tmp_path, "-m", *TINY, *ONE_EPOCH, f"trainer.seed={v}", "trainer.threads=1",
                      f"hydra.sweep.dir=multirun/{k}", cache=frame_cache) for k, v in seeds.items()}
    for k, p in procs.items():
        rc, out = finish(p)
        assert rc == 0, out[-3000:]
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    parents = {r.data.tags["overrides"]: r for r in runs if r.data.tags.get("sweep") == "true"}
    assert len(runs) == 6 and len(parents) == 2
    for k, v in seeds.items():
        (parent,) = [p for o, p in parents.items() if f"trainer.seed={v}" in o]
        children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
        assert parent.info.status == "FINISHED" and parent.data.tags["n_children"] == "2"
        assert sorted(r.data.params["trainer.seed"] for r in children) == v.split(",")
        assert all(r.info.status == "FINISHED" for r in children)


def _read_only_prefix():
    """Root ignores permission bits: run the job without the capability that lets it."""
    if os.geteuid() != 0:
        return ()
    if not shutil.which("setpriv"):
        pytest.skip("running as root without setpriv: a read-only folder cannot be made")
    return ("setpriv", "--bounding-set=-dac_override,-dac_read_search")


@pytest.mark.slow
@pytest.mark.parametrize("where", ["checkpoints", "store"])
def test_a_read_only_folder_is_named_before_training(tmp_path, frame_cache, where):
    prefix = _read_only_prefix()
    ro = tmp_path / "read-only"
    ro.mkdir()
    ro.chmod(0o555)
    store = (ro if where == "store" else tmp_path) / "mlflow.db"
    try:
        rc, out = finish(start(tmp_path, *TINY, *ONE_EPOCH, f"tracking.uri=sqlite:///{store}",
                               f"trainer.checkpoint_dir={ro}", cache=frame_cache, prefix=prefix))
    finally:
        ro.chmod(0o755)
    assert rc == 2 and "Traceback" not in out, out[-3000:]
    if where == "checkpoints":
        assert f"cannot write checkpoints to {ro}" in out and "trainer.checkpoint_dir=" in out
        _, r = only_run(f"sqlite:///{store}")
        assert r.info.status == "FAILED" and "cannot write checkpoints" in r.data.tags["error"]
        assert not r.data.metrics  # stopped before the first step
    else:
        assert f"the SQLite store {store} cannot be written (Permission denied)" in out and "tracking.db_file=" in out
        assert list(ro.iterdir()) == []  # nothing half-written


@pytest.mark.slow
@pytest.mark.parametrize("where", ["artifacts", "checkpoints"])
def test_a_full_disk_is_named_as_one_in_the_failed_run(tmp_path, frame_cache, where):
    """A real full disk (a 64 KB tmpfs) under the store's artifacts, or under the checkpoints: the run is FAILED with
    the full disk as its error and tag ``error.cause``, nothing is spooled as if the store were down, exit 2."""
    store, ckpt = tmp_path / "mlflow.db", tmp_path / "checkpoints"
    with tiny_disk(tmp_path / "disk") as disk:
        uri = f"sqlite:///{store}"
        client = MlflowClient(uri)
        if where == "artifacts":  # the database has room, the experiment's artifact folder none
            client.create_experiment("depthbench", artifact_location=str(disk))
        else:
            ckpt = disk
        run = (*TINY, *ONE_EPOCH) if where == "artifacts" else (*LONG,)
        rc, out = finish(start(tmp_path, *run, f"tracking.uri={uri}", f"trainer.checkpoint_dir={ckpt}",
                               cache=frame_cache))
        left = sorted(p.name for p in disk.iterdir())
    assert rc == 2 and "Traceback" not in out, out[-3000:]
    assert "could not be written: the disk under it is full (" in out and "not an outage" in out, out[-3000:]
    _, r = only_run(uri)
    assert r.info.status == "FAILED" and r.data.tags["error.cause"] == "disk full"
    assert "the disk under it is full" in r.data.tags["error"]
    assert "does not take writes" not in out and not list(tmp_path.rglob("*.spool.jsonl"))  # not taken for an outage
    assert not [n for n in left if n.endswith(".tmp")]


@pytest.mark.parametrize("override,told", [
    ("trainer.learning_rate=0.1",
     ["Could not override 'trainer.learning_rate'", "Key 'learning_rate' not in 'Trainer'"]),
    ("model=resnet", ["Could not find 'model/resnet'", "Available options in 'model'", "pure", "transfer"]),
])
def test_an_unknown_option_is_rejected_before_anything_runs(tmp_path, frame_cache, override, told):
    rc, out = finish(start(tmp_path, *TINY, override, cache=frame_cache))
    assert rc != 0
    for part in told:
        assert part in out
    assert not (tmp_path / "mlflow.db").exists()  # Hydra refuses the config before a job starts
