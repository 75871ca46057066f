"""The sweep callback on its own (Hydra would swallow its exceptions as warnings)."""
import os
import sys

import pytest

from mlflow.tracking import MlflowClient

from depthbench.sweep.callback import SweepCallback
from depthbench.tracking import PARENT_ENV, RunTracker, resolve_uri
from tests.conftest import hydra_app


def test_parent_run_is_created_children_nest_and_it_finishes(make_cfg, tmp_path, capsys):
    cfg = make_cfg(hydra_config=True)
    cb = SweepCallback()
    with hydra_app():
        cb.on_multirun_start(config=cfg)
    parent = os.environ[PARENT_ENV]
    uri = resolve_uri(cfg.tracking)
    with RunTracker(uri, "depthbench", "child") as child:
        pass
    cb.on_multirun_end(config=cfg)
    client = MlflowClient(uri)
    assert PARENT_ENV not in os.environ
    assert client.get_run(child.run_id).data.tags["mlflow.parentRunId"] == parent
    p = client.get_run(parent)
    assert p.info.status == "FINISHED" and p.data.tags["n_children"] == "1" and p.data.tags["sweep"] == "true"
    # then the sweep's report: this child logged nothing, so it is listed, not dropped
    readme = tmp_path / "reports" / p.info.run_name / "README.md"
    assert f"report: {readme}" in capsys.readouterr().out
    assert "finished without final test metrics" in readme.read_text()


@pytest.mark.parametrize("last_error,status", [(KeyboardInterrupt(), "KILLED"), (None, "FAILED")])
def test_a_sweep_that_never_ends_leaves_no_running_parent(make_cfg, monkeypatch, last_error, status):
    cfg = make_cfg(hydra_config=True)
    cb = SweepCallback()
    with hydra_app():
        cb.on_multirun_start(config=cfg)
    parent = os.environ.pop(PARENT_ENV)
    monkeypatch.setattr(sys, "last_value", last_error, raising=False)
    cb.close_if_open()  # what atexit runs when on_multirun_end never comes
    run = MlflowClient(resolve_uri(cfg.tracking)).get_run(parent)
    assert run.info.status == status and "stopped before all its jobs ended" in run.data.tags["error"]
    cb.close_if_open()  # idempotent: the real atexit call after a normal end does nothing


def test_a_report_that_cannot_be_written_exits_1(make_cfg, tmp_path, caplog):
    from omegaconf import open_dict

    cfg = make_cfg(hydra_config=True)
    (tmp_path / "file").write_text("")
    with open_dict(cfg):
        cfg.report.dir = str(tmp_path / "file" / "reports")  # under a file: no folder can be made there
    cb = SweepCallback()
    with hydra_app():
        cb.on_multirun_start(config=cfg)
    parent = os.environ[PARENT_ENV]
    with RunTracker(resolve_uri(cfg.tracking), "depthbench", "child"):
        pass
    with pytest.raises(SystemExit) as e:  # not an Exception: Hydra would only warn, and the sweep would exit 0
        cb.on_multirun_end(config=cfg)
    assert e.value.code == 1 and "the sweep's report failed" in caplog.text
    assert MlflowClient(resolve_uri(cfg.tracking)).get_run(parent).info.status == "FINISHED"  # the runs are safe
