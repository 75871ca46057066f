"""The command line as a user meets it: sweeps, parent/child runs, and readable failures."""
import subprocess
import sys

import pytest
from mlflow.tracking import MlflowClient

from tests.conftest import TINY
from tests.helpers import TINY_PURE, depthbench, depthbench_env, runs


def test_bad_value_exits_nonzero_with_one_paragraph_before_any_run(tmp_path, frame_cache):
    out = depthbench(tmp_path, *TINY, "trainer.device=tpu", cache=frame_cache)
    assert out.returncode == 2
    assert "trainer.device='tpu': choose one of auto, cpu, cuda" in out.stderr + out.stdout
    assert "Traceback" not in out.stderr + out.stdout
    assert not (tmp_path / "mlflow.db").exists()  # refused before the store is opened


def test_nyu_without_the_file_says_where_to_get_it(tmp_path, frame_cache):
    tiny = [o for o in TINY if not o.startswith("data.source.")]  # the synthetic source's keys
    out = depthbench(tmp_path, *tiny, "data=nyu", "data.source.path=missing/nyu_depth_v2_labeled.mat",
                     cache=frame_cache)
    assert out.returncode == 2
    text = out.stderr + out.stdout
    assert "NYU Depth v2 labeled file not found at" in text and "data.source.path=" in text
    assert "Traceback" not in text
    (r,) = runs(tmp_path)
    assert r.info.status == "FAILED" and r.data.tags["data_source"] == "nyu"
    # the failed run has Hydra's job log, with the error in it, and its .hydra/ config
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert {f.path for f in client.list_artifacts(r.info.run_id, "hydra")} == {"hydra/.hydra", "hydra/depthbench.log"}
    assert "hydra/.hydra/overrides.yaml" in {f.path for f in client.list_artifacts(r.info.run_id, "hydra/.hydra")}
    with open(client.download_artifacts(r.info.run_id, "hydra/depthbench.log", str(tmp_path))) as f:
        assert "NYU Depth v2 labeled file not found at" in f.read()


@pytest.mark.slow
def test_a_job_outside_the_test_workers_takes_torchs_default_threads(tmp_path, frame_cache):
    """The tests' xdist workers give each torch one core's share (OMP_NUM_THREADS, tests/conftest.py); a user's job has
    no such variable and trainer.threads=null: torch's own default (what a bare torch here takes), as its timing
    says."""
    env = depthbench_env(frame_cache)
    env.pop("OMP_NUM_THREADS", None)
    out = subprocess.run([sys.executable, "-m", "depthbench", *TINY, "trainer.threads=null",
                          "trainer.time_inference=true",
                          *TINY_PURE],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    (run,) = runs(tmp_path)
    default = subprocess.run([sys.executable, "-c", "import torch; print(torch.get_num_threads())"], env=env,
                             capture_output=True, text=True, check=True).stdout.strip()
    assert run.info.status == "FINISHED" and run.data.tags["speed.threads"] == default


@pytest.mark.slow
def test_two_by_two_sweep_nests_four_children_under_one_parent(tmp_path, frame_cache):
    out = depthbench(tmp_path, "-m", "model=pure,transfer", "loss=rmse,rmsle", *TINY, cache=frame_cache)
    assert out.returncode == 0, out.stderr[-3000:]
    all_runs = runs(tmp_path)
    parents = [r for r in all_runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in all_runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == 4 and len(all_runs) == 5
    parent = parents[0]
    assert parent.info.status == "FINISHED" and parent.data.tags["n_children"] == "4"
    assert "-m model=pure,transfer loss=rmse,rmsle" in parent.data.tags["command"]
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parent.info.run_id}
    assert {(r.data.params["model"], r.data.params["loss"]) for r in children} == {
        ("pure", "rmse"), ("pure", "rmsle"), ("transfer", "rmse"), ("transfer", "rmsle")}
    assert all(r.info.status == "FINISHED" for r in children)
    assert {r.data.tags["backbone_weights"] for r in children} == {"none", "random"}
    # the sweep's report, written by itself from the store
    readme = tmp_path / "reports" / parent.info.run_name / "README.md"
    assert f"report: {readme.relative_to(tmp_path)}" in out.stdout
    text = readme.read_text()
    assert "4 runs selected: 4 complete" in text and "RMSLE vs RMSE on Model 2 (transfer): Abs Rel" in text
    assert (readme.parent / "figures" / "fig7_training_error.png").is_file()
    assert (readme.parent / "figures" / "qualitative_epoch_00001.png").is_file()


@pytest.mark.slow
def test_a_failed_job_does_not_stop_the_sweep(tmp_path, frame_cache):
    # both jobs pass the rules; pretrained=imagenet finds no checkpoint in an empty folder and fails when
    # its model is built, inside its run, while the pretrained=none job still runs
    out = depthbench(tmp_path, "-m", *TINY, "model=transfer", "model.net.pretrained=imagenet,none",
                     f"model.net.checkpoint_dir={tmp_path}", cache=frame_cache)
    assert out.returncode != 0
    assert "1 of 2 runs did not finish" in out.stderr + out.stdout
    by_mode = {r.data.params.get("model.net.pretrained"): r for r in runs(tmp_path)
               if "mlflow.parentRunId" in r.data.tags}
    assert by_mode["imagenet"].info.status == "FAILED" and "not found in" in by_mode["imagenet"].data.tags["error"]
    assert by_mode["none"].info.status == "FINISHED"
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    for r in by_mode.values():  # failed or not, each job's run has its Hydra job log and .hydra/
        assert {f.path for f in client.list_artifacts(r.info.run_id, "hydra")} == {"hydra/.hydra",
                                                                                   "hydra/depthbench.log"}
    (parent,) = [r for r in runs(tmp_path) if r.data.tags.get("sweep") == "true"]
    assert parent.info.status == "FAILED"
