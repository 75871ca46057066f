"""Sweeps on a real one-node SLURM (tests/slurm_cluster.py) through ``launcher=slurm`` (hydra-submitit-launcher).

Each test runs ``python -m depthbench -m ... launcher=slurm`` as a user does, against slurmctld/slurmd on
127.0.0.1, and counts what the MLflow store holds afterwards: runs, their parent, every metric step once.
"""
import os
import shutil
import subprocess
import sys
import time

import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench.runner import run
from tests.conftest import TINY
from tests.pairings import SMOKED, pairing_server, smoke_sweep  # noqa: F401  (pairing_server: a fixture)
from tests.slurm_cluster import SlurmCluster, skip_or_fail, slurm_cluster  # noqa: F401  (the session fixture)
from tests.helpers import LONG, checkpoint_files, history, uninterrupted
from tests.servers import wait_for

# one CPU and one torch thread per job: two jobs at once on a 2-core machine, as the profile splits a node
SMALL_JOBS = ["launcher=slurm", "trainer.threads=1", "hydra.launcher.mem_gb=1",
              "hydra.launcher.timeout_min=10"]
FP32 = ["trainer.precision=fp32"]  # the same arithmetic in the SLURM job and in the reference run


STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_sweep_left_running():
    """A failed test leaves no launching process behind (its jobs end with the cluster's teardown)."""
    yield
    while STARTED:
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _sweep(tmp_path, *overrides, env=None):
    cmd = [sys.executable, "-m", "depthbench", "-m", *overrides, f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
           f"hydra.sweep.dir={tmp_path / 'multirun'}", f"report.dir={tmp_path / 'reports'}"]
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true", **(env or {})}
    env.pop("DEPTHBENCH_PARENT_RUN_ID", None)
    STARTED.append(subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True))
    return STARTED[-1]


def _finish(proc, timeout=300):
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def runs_of(tmp_path):
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.get_experiment_by_name("depthbench")
    return client, (client.search_runs([exp.experiment_id]) if exp else [])


def _family(tmp_path):
    """(client, the one parent run, its children); fails unless every run of the store is one of them."""
    client, runs = runs_of(tmp_path)
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(children) == len(runs) - 1, [(r.info.run_name, r.data.tags.get("mlflow.parentRunId")) for r in runs]
    return client, parent, children


def _slurm_jobs(cluster, state: str) -> list[str]:
    return [line.split()[0] for line in cluster.sh("squeue", "--noheader", "--format=%i %T").splitlines()
            if line.split()[1] == state]


def _slurm_job(cluster) -> str:
    """The one running job's id."""
    (job,) = _slurm_jobs(cluster, "RUNNING")
    return job


@pytest.mark.slow
def test_a_sweep_on_slurm_nests_its_jobs_under_the_parent_and_writes_its_report(tmp_path, slurm_cluster):
    rc, out = _finish(_sweep(tmp_path, *TINY, *SMALL_JOBS, "trainer.seed=0,1"))
    assert rc == 0, out[-4000:]
    client, parent, children = _family(tmp_path)
    assert parent.info.status == "FINISHED" and parent.data.tags["n_children"] == "2"
    assert sorted(r.data.params["trainer.seed"] for r in children) == ["0", "1"]
    assert len({r.data.tags["slurm_job_id"] for r in children}) == 2  # one SLURM (array) job each
    for r in children:
        assert r.info.status == "FINISHED"
        assert r.data.params["trainer.threads"] == "1"
        assert [s for s, _ in history(client, r.info.run_id, "train/loss")] == [1, 2, 3, 4]
        assert [s for s, _ in history(client, r.info.run_id, "test_norm/rmse")] == [2, 4]
    assert (tmp_path / "reports" / parent.info.run_name / "README.md").is_file()
    started = [(r.info.start_time - parent.info.start_time) / 1000 for r in children]
    print(f"jobs' runs opened {', '.join(f'{s:.1f}' for s in sorted(started))} s after the sweep's parent; "
          f"sweep {parent.data.tags['sweep_seconds']} s")


ON_SLURM = [p for p in SMOKED if p[0] == "slurm"]


@pytest.mark.slow
@pytest.mark.parametrize("launcher,sweeper,tracking", ON_SLURM, ids=["-".join(p) for p in ON_SLURM])
def test_a_smoke_sweep_of_a_pairing_on_slurm(tmp_path, frame_cache, slurm_cluster, request, launcher, sweeper,
                                             tracking):
    """The SLURM pairings no test above sweeps (docs/pairings.md): experiment=search_schedule on SLURM, one FINISHED
    child per trial (two trials asked at once: one array of two tasks), and both sweepers into the server."""
    server = request.getfixturevalue("pairing_server") if tracking == "server" else None
    smoke_sweep(tmp_path, frame_cache, launcher, sweeper, server)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, frame_cache):
    """LONG on CPU in fp32 in this process, uninterrupted: the curves a requeued SLURM job must end with."""
    return uninterrupted(tmp_path_factory.mktemp("reference"), frame_cache, [*LONG, *FP32])[1]


def _checkpoint_step(folder) -> int:
    """The step of the configuration's checkpoint (written atomically: always a whole file), 0 when there is none."""
    files = checkpoint_files(folder)
    return torch.load(files[0], weights_only=True)["loop"]["step"] if files else 0


@pytest.mark.slow
def test_a_job_stopped_twice_by_slurm_is_requeued_and_ends_as_one_finished_run_like_an_uninterrupted_one(
        tmp_path, slurm_cluster, reference):
    """First USR2, submitit's warning before a time limit or a preemption (after the checkpoint its handler
    requeues the job); then ``scontrol requeue`` (SIGTERM, SIGKILL after KillWait), as a preemption does."""
    proc = _sweep(tmp_path, *LONG, *FP32, *SMALL_JOBS, "trainer.seed=0")
    ckpts = tmp_path / "checkpoints"
    wait_for(lambda: checkpoint_files(ckpts) or proc.poll() is not None, timeout=300, what="the job's first checkpoint")
    slurm_cluster.sh("scancel", "--signal=USR2", _slurm_job(slurm_cluster))
    wait_for(lambda: not _slurm_jobs(slurm_cluster, "RUNNING") or proc.poll() is not None, timeout=60,
             what="the job to stop")
    first = _checkpoint_step(ckpts)  # where the warning stopped it
    wait_for(lambda: _checkpoint_step(ckpts) > first or proc.poll() is not None, timeout=300,
             what="the requeued job's next checkpoint")
    slurm_cluster.sh("scontrol", "requeue", _slurm_job(slurm_cluster))
    rc, out = _finish(proc, timeout=600)
    assert rc == 0, out[-4000:]
    client, parent, (r,) = _family(tmp_path)  # one run: each requeued job continued it
    assert parent.info.status == "FINISHED" and r.info.status == "FINISHED"
    assert r.data.tags["slurm_restarts"] == "2", r.data.tags  # both stops requeued the job
    assert 0 < first < 24 and r.data.tags["resumed"].startswith("epoch "), (first, r.data.tags["resumed"])
    for key, hist in reference.items():
        got = history(client, r.info.run_id, key)
        steps = [s for s, _ in got]
        assert len(steps) == len(set(steps)), f"{key}: repeated steps {steps}"
        assert steps == [s for s, _ in hist], key  # every step there, the partial epochs' too
        assert [v for _, v in got] == pytest.approx([v for _, v in hist], rel=1e-6, abs=1e-9), key
    assert [s for s, _ in history(client, r.info.run_id, "train/loss")] == list(range(1, 25))
    assert not checkpoint_files(ckpts)  # the finished run left no checkpoint behind


@pytest.mark.parametrize("broken", ["no controller", "no sbatch"])
def test_an_unreachable_slurm_is_named_in_seconds_and_creates_no_run(tmp_path, broken):
    if broken == "no controller" and shutil.which("sbatch") is None:  # without SLURM's commands it is "no sbatch"
        skip_or_fail("sbatch is not on PATH: a controller that does not answer cannot be told apart from no SLURM")
    cluster = SlurmCluster(tmp_path / "cluster")  # a slurm.conf whose daemons never start
    cluster.write_conf()
    env = {"SLURM_CONF": str(cluster.conf)}
    if broken == "no sbatch":
        env["PATH"] = os.path.dirname(sys.executable)  # the venv only: no SLURM commands
    tic = time.monotonic()
    rc, out = _finish(_sweep(tmp_path, *TINY, *SMALL_JOBS, "trainer.seed=0,1", env=env), timeout=120)
    seconds = time.monotonic() - tic
    assert rc != 0 and "nothing was started and no run was created" in out, out[-3000:]
    assert ("sbatch" in out and "not on PATH" in out) if broken == "no sbatch" else "does not answer" in out, out
    assert "Traceback" not in out, out[-3000:]
    assert seconds < 60, seconds  # Python and Hydra start-up (most of it on a loaded machine) plus sinfo (~9 s)
    assert not (tmp_path / "mlflow.db").exists()  # no store, no parent run: nothing half-made


def test_a_fresh_job_does_not_take_another_jobs_checkpoint_for_its_own(make_cfg, monkeypatch):
    """SLURM_RESTART_COUNT is inherited from a submitting shell that is itself a requeued job: only a checkpoint
    stamped with this very SLURM_JOB_ID makes a job continue it (tests/test_slurm.py's SLURM runs show that)."""
    from tests.helpers import LONGER, runs_of, signal_at

    cfg = make_cfg(*LONGER)
    monkeypatch.setenv("SLURM_JOB_ID", "7")
    signal_at(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)  # job 7's checkpoint, at step 3
    monkeypatch.undo()
    monkeypatch.setenv("SLURM_JOB_ID", "8")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "1")  # inherited, not job 8's own
    result = run(cfg)
    client, runs = runs_of(cfg)
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED"]  # a new run: job 7's was left alone
    (new,) = [r for r in runs if r.info.status == "FINISHED"]
    assert new.info.run_id == result["run_id"] and "resumed" not in new.data.tags
    assert new.data.tags["slurm_job_id"] == "8"
    assert [m.step for m in client.get_metric_history(new.info.run_id, "train/loss")] == [1, 2, 3, 4, 5, 6]


@pytest.mark.slow
def test_resources_slurm_would_refuse_are_named_before_any_run_exists(tmp_path, slurm_cluster):
    rc, out = _finish(_sweep(tmp_path, *TINY, *SMALL_JOBS, "hydra.launcher.mem_gb=100000", "trainer.seed=0,1"))
    assert rc != 0 and "SLURM would refuse the sweep's jobs (" in out, out[-3000:]
    assert "Requested node configuration is not available" in out and "hydra.launcher.partition, mem_gb" in out
    assert "Traceback" not in out and not (tmp_path / "mlflow.db").exists()
    assert not slurm_cluster.sh("squeue", "--noheader").strip()  # and no job was queued
