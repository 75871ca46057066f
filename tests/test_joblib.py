"""launcher=joblib: parallel jobs on one machine, into one SQLite store, through ``python -m depthbench -m``."""
import contextlib
import importlib.util
import multiprocessing as mp
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from depthbench.config import compose_config, threads_per_job
from depthbench.tracking import ensure_experiment, flatten
from tests.conftest import TINY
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
    proc = subprocess.Popen([sys.executable, "-m", "depthbench", "-m", *job, "launcher=joblib", "hydra.launcher.n_jobs=4",
                             "trainer.seed=0,1,2,3"], cwd=tmp_path, env=depthbench_env(frame_cache), stdout=subprocess.PIPE,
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
    assert "sweep: 4 jobs, estimated" in out and "sweep: job 4 of 4 done" in out and parent.data.tags["progress"] == "4/4"
    assert sorted(r.data.params["trainer.seed"] for r in children) == ["0", "1", "2", "3"]
    # every key of the job's config logged, in every job; the same tags and the same metrics in each
    expected = flatten(OmegaConf.to_container(compose_config([*job, "trainer.threads=1"]), resolve=True)).keys()
    assert all(expected <= r.data.params.keys() for r in children)
    assert len({frozenset(r.data.params) for r in children}) == 1 and len({frozenset(r.data.tags) for r in children}) == 1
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
    ctx = mp.get_context("spawn")  # as loky starts its workers; a forked child would share this one's SQLite connections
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
