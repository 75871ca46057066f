"""launcher=joblib: parallel jobs on one machine, into one SQLite store, through ``python -m depthbench -m``."""
import contextlib
import importlib.util
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from depthbench import tracking
from depthbench.config import compose_config, threads_per_job
from depthbench.tracking import ensure_experiment, flatten, process
from tests.conftest import TINY, premade_store
from tests.helpers import depthbench_env


@pytest.fixture(scope="module", autouse=True)
def joblib_launcher():
    if importlib.util.find_spec("hydra_plugins.hydra_joblib_launcher") is None:
        reason = 'hydra-joblib-launcher is not installed: pip install -e ".[launchers]"'
        pytest.fail(reason) if os.environ.get("CI") else pytest.skip(reason)


def test_threads_split_the_cores_between_the_jobs(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    assert [threads_per_job(n) for n in (1, 2, 3, 4, 16, -1, -2, None)] == [8, 4, 2, 2, 1, 1, 1, 1]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert threads_per_job(4) == 1


def expected_steps(key: str) -> list[int]:
    """TINY's steps: 2 epochs of 2 steps, a test evaluation and a checkpoint after each epoch (the last one before
    its evaluation: the tail's), the baseline once at step 0."""
    if key.startswith("baseline"):
        return [0]
    if key.startswith("time/"):  # the run's parts (engine.timed): evaluations, checkpoints, else once at 0
        return {"time/eval_seconds": [2, 4], "time/checkpoint_seconds": [2, 4]}.get(key, [0])
    if key.startswith("test") or key.startswith("train/epoch_"):
        return [2, 4]
    return [1, 2, 3, 4]  # train/loss, train/lr, train/batch_size, train/epoch: every step


@pytest.mark.slow
def test_four_parallel_jobs_into_one_sqlite_store_lose_no_run_and_no_metric(tmp_path, frame_cache):
    # fp32: no precision probe, which four jobs on an empty probe cache would each run at once
    job = [*TINY, "trainer.precision=fp32"]
    proc = subprocess.Popen([sys.executable, "-m", "depthbench", "-m", *job, "launcher=joblib",
                             "hydra.launcher.n_jobs=4", "trainer.seed=0,1,2,3"], cwd=tmp_path,
                            env=depthbench_env(frame_cache), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:  # ~1 min on 2 quiet cores; 5-14 min were seen on 2 cores shared with 5 other test sessions
        out, _ = proc.communicate(timeout=1200)
        rc = proc.returncode
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its loky workers, if a failure left any
    assert rc == 0, out[-3000:]
    # a write SQLite refused would have been spooled and replayed: nothing lost, but the store did not hold up
    assert "does not take writes" not in out and not list(tmp_path.glob("checkpoints/*.spool*")), out[-3000:]
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r is not parent]
    assert len(runs) == 5 and parent.info.status == "FINISHED" and parent.data.tags["n_children"] == "4"
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in children)
    # the jobs ran in loky's workers: the sweep's progress came from their runs in the store (progress.Watcher)
    assert ("sweep: 4 jobs, estimated" in out and "sweep: job 4 of 4 done" in out
            and parent.data.tags["progress"] == "4/4")
    assert sorted(r.data.params["trainer.seed"] for r in children) == ["0", "1", "2", "3"]
    # every key of the job's config logged, in every job; the same tags and the same metrics in each
    expected = flatten(OmegaConf.to_container(compose_config([*job, "trainer.threads=1"]), resolve=True)).keys()
    assert all(expected <= r.data.params.keys() for r in children)
    assert (len({frozenset(r.data.params) for r in children}) == 1
            and len({frozenset(r.data.tags) for r in children}) == 1)
    # MLflow's system/* metrics are sampled by time (every tracking.system_metrics_interval s), not by step
    trained = [sorted(k for k in r.data.metrics if not k.startswith("system/")) for r in children]
    assert len({tuple(keys) for keys in trained}) == 1
    threads = str(threads_per_job(4))  # this machine's cores // 4 jobs, at least 1
    for r in children:
        assert r.info.status == "FINISHED" and r.data.params["trainer.threads"] == threads
        for key in trained[0]:  # every step exactly once: none missing, none twice
            steps = [m.step for m in client.get_metric_history(r.info.run_id, key)]
            assert sorted(steps) == expected_steps(key), f"{r.info.run_name} {key}: {steps}"
    report = tmp_path / "reports" / parent.info.run_name
    assert (report / "README.md").exists() and len((report / "runs.csv").read_text().strip().splitlines()) == 1 + 4


# 12 epochs of 2 steps, no checkpoint: long enough to be killed mid-training, whenever the kill lands
LONG_JOB = [*TINY, "trainer.precision=fp32", "model.channels_last=false",
            "schedule.phases=[{start:0,end:12,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]",
            "trainer.eval_every=4", "trainer.checkpoint_every=0", "tracking.system_metrics=false", "report.auto=false"]


@pytest.mark.slow
def test_a_worker_killed_with_sigkill_ends_its_job_killed_and_the_other_jobs_run_to_the_end(tmp_path, frame_cache):
    """Three jobs on two workers: the worker of seed 0 is killed (SIGKILL) while it trains. Its run ends KILLED with
    why, the job in flight beside it and the queued one (on a fresh worker) end FINISHED, and the sweep exits 1
    naming the killed one. Before, loky killed every worker with the broken pool and the queued job never ran."""
    uri = premade_store(tmp_path)  # made before the sweep: this test reads it while the sweep writes it
    ensure_experiment(uri, "depthbench")
    proc = subprocess.Popen([sys.executable, "-m", "depthbench", "-m", *LONG_JOB, "launcher=joblib",
                             "hydra.launcher.n_jobs=2", "trainer.seed=0,1,2"], cwd=tmp_path,
                            env=depthbench_env(frame_cache), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    client = MlflowClient(uri)
    exp_id = client.get_experiment_by_name("depthbench").experiment_id
    try:
        victim, end = None, time.monotonic() + 900
        while victim is None:  # seed 0's run, once it has logged a training step: its worker is then mid-job
            assert proc.poll() is None and time.monotonic() < end, proc.communicate()[0][-3000:]
            time.sleep(0.5)
            found = client.search_runs([exp_id], "params.`trainer.seed` = '0'")
            victim = found[0] if found and "train/loss" in found[0].data.metrics else None
        os.kill(int(victim.data.tags[process.PID]), signal.SIGKILL)
        out, _ = proc.communicate(timeout=1200)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, out[-3000:]
    runs = client.search_runs([exp_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = {r.data.params["trainer.seed"]: r for r in runs if r is not parent}
    assert sorted(children) == ["0", "1", "2"] and parent.info.status == "FAILED", [r.info.status for r in runs]
    assert children["1"].info.status == children["2"].info.status == "FINISHED"
    killed = children["0"]
    assert killed.info.status == "KILLED" and killed.info.run_id == victim.info.run_id
    reason = killed.data.tags[tracking.STALE_REASON]
    assert f"its process {victim.data.tags[process.PID]} on" in reason and "no longer exists" in reason
    assert "its joblib worker died while it ran job #0" in reason and "SIGKILL" in reason, reason
    assert "the sweep's launcher" in killed.data.tags["stale.ended_by"]  # at once, not at the next review
    assert f"1 of 3 runs did not finish:\n  {killed.info.run_name} ({killed.info.run_id}): KILLED stale: " in out, \
        out[-3000:]


@pytest.mark.slow
def test_a_worker_killed_before_its_run_opened_is_listed_and_the_next_job_runs(tmp_path, frame_cache):
    """One worker, two jobs: the worker is killed once job #0 has started in it (Hydra made its folder) but before its
    run opened. The sweep names the job in its error list and exits 1; a fresh worker runs job #1 to FINISHED."""
    uri = premade_store(tmp_path)
    ensure_experiment(uri, "depthbench")
    proc = subprocess.Popen([sys.executable, "-m", "depthbench", "-m", *TINY, "trainer.precision=fp32",
                             "model.channels_last=false", "tracking.system_metrics=false", "report.auto=false",
                             "launcher=joblib", "hydra.launcher.n_jobs=1", "trainer.seed=0,1"], cwd=tmp_path,
                            env=depthbench_env(frame_cache), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    client = MlflowClient(uri)
    exp_id = client.get_experiment_by_name("depthbench").experiment_id
    try:
        end = time.monotonic() + 600
        while not list(tmp_path.glob("multirun/*/*/0/.hydra")):  # job #0 began in the worker; its run opens later
            assert proc.poll() is None and time.monotonic() < end, proc.communicate()[0][-3000:]
            time.sleep(0.1)
        (worker,) = [p for p in psutil.Process(proc.pid).children() if "popen_loky_posix" in " ".join(p.cmdline())]
        assert not client.search_runs([exp_id], "tags.sweep != 'true'"), "job #0's run opened first: nothing to show"
        worker.kill()
        out, _ = proc.communicate(timeout=900)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, out[-3000:]
    assert "jobs that left no run (1):\n  job #0 (" in out and "trainer.seed=0): its joblib worker died while it ran " \
        "job #0 (The exit codes of the workers are {SIGKILL(-9)}), before its run opened" in out, out[-3000:]
    runs = client.search_runs([exp_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    (child,) = [r for r in runs if r is not parent]
    assert parent.info.status == "FAILED" and child.info.status == "FINISHED"
    assert child.data.params["trainer.seed"] == "1"


def _log_same_datasets(uri, barrier, rounds, failures):
    from depthbench.tracking import RunTracker

    try:
        with RunTracker(uri, "depthbench", "writer") as tracker:
            for i in range(rounds):
                barrier.wait(timeout=60)  # every writer logs the same new dataset at the same moment
                tracker.log_dataset(np.arange(4) + i, f"frames-{i}", "/data/frames", "train")
    except Exception as e:  # noqa: BLE001  reported to the test
        failures.put(f"{type(e).__name__}: {e}")


@pytest.mark.slow
def test_parallel_jobs_logging_the_same_dataset_all_get_it(tmp_path):
    uri, rounds, writers = f"sqlite:///{tmp_path / 'mlflow.db'}", 8, 4
    ensure_experiment(uri, "depthbench")  # the store made once, as the sweep callback does
    # as loky starts its workers; a forked child would share this one's SQLite connections
    ctx = mp.get_context("spawn")
    barrier, failures = ctx.Barrier(writers), ctx.Queue()
    procs = [ctx.Process(target=_log_same_datasets, args=(uri, barrier, rounds, failures)) for _ in range(writers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert failures.empty(), failures.get()
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert len(runs) == writers and all(r.info.status == "FINISHED" for r in runs)
    assert all(sorted(d.dataset.name for d in r.inputs.dataset_inputs) == sorted(f"frames-{i}" for i in range(rounds))
               for r in runs)
