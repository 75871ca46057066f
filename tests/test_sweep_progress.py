"""A sweep says how long: its estimate at the start, job k of N with elapsed and remaining after each job, and the
parent run's description kept current; the estimate and the measured wall time both land on the parent."""
import contextlib
import fcntl
import logging
import os
import pickle
import pty
import struct
import subprocess
import sys
import termios

import pytest
from mlflow.tracking import MlflowClient
from omegaconf import open_dict

from depthbench.sweep import cost
from depthbench.console import bar_disabled, clock
from depthbench.sweep.progress import SweepProgress
from depthbench.sweep.callback import SweepCallback
from depthbench.tracking import DESCRIPTION_TAG, PARENT_ENV, RunTracker, resolve_uri
from tests.conftest import TINY, hydra_app
from tests.helpers import depthbench, runs

JOBS = [*TINY, "trainer.precision=fp32", "model.channels_last=false", "trainer.seed=0,1"]


def test_the_parent_holds_the_estimate_then_each_jobs_progress_then_the_wall_time(make_cfg, tmp_path, caplog):
    cfg = make_cfg(hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.overrides.task = JOBS  # two jobs, as `-m ... trainer.seed=0,1` launches them
        cfg.report.auto = False
        cfg.trainer.cache_dir = str(tmp_path / "cache")
    caplog.set_level(logging.INFO, logger="depthbench.sweep")
    cb = SweepCallback()
    with hydra_app():
        cb.on_multirun_start(config=cfg)
    uri, parent = resolve_uri(cfg.tracking), os.environ[PARENT_ENV]
    client = MlflowClient(uri)
    tags = client.get_run(parent).data.tags
    assert tags["estimate.jobs"] == "2" and float(tags["estimate.seconds"]) > 0
    assert "pure@228x304:" in tags["estimate.source"] and "s per training image, from" in tags["estimate.source"]
    assert "2 jobs, estimated" in tags[DESCRIPTION_TAG] and "on this CPU" in tags[DESCRIPTION_TAG]
    assert "sweep: 2 jobs, estimated" in caplog.text
    copy = pickle.loads(pickle.dumps(cb))  # as joblib and submitit ship it to each job: no bar, no thread, no jobs
    assert copy.progress is None and copy.watcher is None and copy.jobs is None and copy.pid == os.getpid()
    jobs = [j.overrides for j in cb.jobs]
    for k, overrides in enumerate(jobs, 1):  # each job's run, nested under the parent, then Hydra's on_job_end
        with RunTracker(uri, "depthbench", f"job{k}", {"overrides": overrides}):
            pass
        cb.on_job_end(config=cfg, job_return=None)
        assert f"sweep: job {k} of 2 done, elapsed " in caplog.text and ", remaining " in caplog.text
        description = client.get_run(parent).data.tags[DESCRIPTION_TAG]
        assert f"job {k} of 2 done" in description, description
    cb.on_multirun_end(config=cfg)
    run = client.get_run(parent)
    assert [m.step for m in client.get_metric_history(parent, "sweep_remaining_s")] == [0, 1, 2]
    assert client.get_metric_history(parent, "sweep_remaining_s")[-1].value == 0
    assert run.data.metrics["sweep_estimate_s"] == pytest.approx(float(tags["estimate.seconds"]), abs=1)
    wall = run.data.metrics["sweep_wall_s"]
    assert float(run.data.tags["estimate.ratio"]) == pytest.approx(wall / run.data.metrics["sweep_estimate_s"],
                                                                   abs=1e-3)
    assert run.data.tags[DESCRIPTION_TAG].startswith(f"Sweep {run.info.run_name}: 2 jobs in ")
    # TINY's runs are start-up mostly: not taken for this machine's cost per image
    with hydra_app():
        jobs = cost.job_costs(cfg)
    assert cost.rates(jobs, cfg.trainer.cache_dir)[1] == {"pure@228x304": tags["estimate.source"].split(", from ",
                                                                                                        1)[1]}


def test_finished_runs_are_the_next_estimates_cost_per_image(make_cfg, tmp_path):
    cfg = make_cfg(hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.overrides.task = ["schedule=quick", "trainer.seed=0,1"]  # 1,120 training images a job
    with hydra_app():
        jobs = cost.job_costs(cfg)
    assert all(j.images() >= cost.MIN_RECORDED_IMAGES for j in jobs)
    walls = {jobs[0].overrides: 300.0, jobs[1].overrides: 340.0}  # two runs' wall times, as the store has them
    measured = cost.record(jobs, walls, str(tmp_path), "sweep-x")
    assert measured == {"pure@228x304": pytest.approx(640.0 / (jobs[0].images() + jobs[1].images()))}
    found, where = cost.rates(jobs, str(tmp_path))
    assert found == measured and where["pure@228x304"].startswith("2 whole run(s) of sweep sweep-x on this machine (")


def test_an_input_size_measured_nowhere_is_timed_once_and_cached(make_cfg, tmp_path):
    """No cache and no study_cost row for it (those hold for 228x304): one training step is timed, cached, and said to
    be steps only."""
    cfg = make_cfg(hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.overrides.task = [*TINY, "data.input_size=[57,76]", "data.output_size=[14,19]"]
    with hydra_app():
        (job,) = cost.job_costs(cfg)
    found, where = cost.rates([job], str(tmp_path))
    assert job.key == "pure@57x76" and found[job.key] > 0
    assert where[job.key].startswith("a training step (") and "(steps only)" in where[job.key]
    assert cost.rates([job], str(tmp_path)) == (found, where)  # cached: the second estimate times nothing


def test_remaining_time_scales_by_how_the_jobs_done_compared_with_their_estimates(monkeypatch):
    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    progress = SweepProgress([10.0, 10.0, 20.0])
    assert progress.bar.disable  # pytest's stderr is no terminal: no bar
    progress.done = 1
    assert progress.remaining(elapsed=20.0) == pytest.approx(60.0)  # the first job took twice its estimate
    progress.done = 0
    assert progress.remaining(elapsed=5.0) == pytest.approx(40.0)
    assert progress.advance(2).startswith("sweep: job 2 of 3 done, elapsed 0:00, remaining ")
    assert progress.advance(1) is None  # a count never goes back
    progress.close()
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert bar_disabled() is True
    monkeypatch.setenv("TQDM_DISABLE", "0")
    assert bar_disabled() is None
    assert clock(3725) == "1:02:05" and clock(65) == "1:05"


@pytest.mark.slow
def test_a_sweeps_log_has_its_estimate_then_the_remaining_time_after_each_job(tmp_path, frame_cache):
    out = depthbench(tmp_path, "-m", *JOBS, "report.auto=false", cache=frame_cache)
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout + out.stderr
    at = [text.find(s) for s in ("sweep: 2 jobs, estimated", "sweep: job 1 of 2 done, elapsed",
                                 "sweep: job 2 of 2 done, elapsed", "sweep: 2 jobs in ")]
    assert -1 not in at and at == sorted(at), text[-3000:]
    (parent,) = [r for r in runs(tmp_path) if r.data.tags.get("sweep") == "true"]
    assert parent.data.tags["progress"] == "2/2" and "estimate.ratio" in parent.data.tags
    assert parent.data.tags[DESCRIPTION_TAG].startswith(f"Sweep {parent.info.run_name}: 2 jobs in ")


@pytest.mark.parametrize("disable,shown", [(None, True), ("1", False)])
def test_a_terminal_gets_a_bar_unless_tqdm_disable_says_no(disable, shown):
    code = "from depthbench.sweep.progress import SweepProgress; p = SweepProgress([1.0, 1.0]); p.advance(2); p.close()"
    env = {k: v for k, v in os.environ.items() if k != "TQDM_DISABLE"} | ({"TQDM_DISABLE": disable} if disable else {})
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal 100 columns wide
    subprocess.run([sys.executable, "-c", code], stdout=slave, stderr=slave, env=env, timeout=120, check=True)
    os.close(slave)
    out = b""
    with contextlib.suppress(OSError):  # EIO once the child's side is closed and read empty
        while chunk := os.read(master, 4096):
            out += chunk
    os.close(master)
    assert (b"sweep: 100%" in out and b"2/2" in out) is shown, out[-300:]
