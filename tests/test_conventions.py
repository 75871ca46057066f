"""What MLflow users expect: $MLFLOW_EXPERIMENT_NAME picks the experiment, tracking.tags land on every run and sweep
parent, and MLflow's system-metrics variables are the defaults of tracking.system_metrics*, the config's value the one
the monitor uses."""
import os
import subprocess
import sys
import time

import pytest
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.config.rules import check
from depthbench.runner import run
from depthbench.sweep.callback import SweepCallback
from depthbench.tracking import PARENT_ENV, RunTracker, resolve_uri
from tests.conftest import hydra_app, premade_store

TAGS = ["+tracking.tags.team=vision", "+tracking.tags.ticket=DB-12"]


def test_runs_and_parents_land_in_mlflow_experiment_name_with_the_users_tags(make_cfg, monkeypatch):
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "team-depth")
    cfg = make_cfg(*TAGS, hydra_config=True)
    assert cfg.tracking.experiment == "team-depth"
    cb = SweepCallback()
    with hydra_app():
        cb.on_multirun_start(config=cfg)
    parent = os.environ[PARENT_ENV]
    job = make_cfg(*TAGS, "trainer.precision=fp32", "model.channels_last=false")
    result = run(job, overrides=TAGS)
    cb.on_multirun_end(config=cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    for run_id in (parent, result["run_id"]):
        r = client.get_run(run_id)
        assert client.get_experiment(r.info.experiment_id).name == "team-depth"
        assert (r.data.tags["team"], r.data.tags["ticket"]) == ("vision", "DB-12")
    assert client.get_run(result["run_id"]).data.tags["mlflow.parentRunId"] == parent
    assert client.get_experiment_by_name("depthbench") is None, "nothing was written to the default experiment"


def test_mlflows_system_metrics_variables_are_the_defaults(make_cfg, monkeypatch):
    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "false")
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "2.5")
    cfg = make_cfg()
    assert (cfg.tracking.system_metrics, cfg.tracking.system_metrics_interval) == (False, 2.5)
    cfg = make_cfg("tracking.system_metrics=true", "tracking.system_metrics_interval=4")
    assert (cfg.tracking.system_metrics, cfg.tracking.system_metrics_interval) == (True, 4.0)


def test_a_wrong_mlflow_variable_is_refused_naming_the_variable_and_its_fix(make_cfg, monkeypatch):
    """A value of $MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING / $MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL of the wrong type is
    a DepthbenchError naming the variable, its value, the key and what works (it was Hydra's interpolation error);
    the command line still wins over the variable."""
    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "maybe")
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "ten")
    with pytest.raises(DepthbenchError) as refused:
        check(make_cfg())
    message = str(refused.value)
    assert "$MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING='maybe' is not true or false" in message
    assert "tracking.system_metrics takes its value from it" in message and "its default is true" in message
    assert "$MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL='ten' is not a number" in message and "(e.g. 10)" in message
    check(make_cfg("tracking.system_metrics=false", "tracking.system_metrics_interval=5"))


def test_showing_the_config_with_a_wrong_mlflow_variable_says_the_same_paragraph(tmp_path):
    """``--cfg job --resolve`` resolves the config in Hydra before any job or rule runs: the variable's resolver
    refuses it there with the same sentence (no traceback), and the command exits non-zero."""
    env = {**os.environ, "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL": "ten"}
    shown = subprocess.run([sys.executable, "-m", "depthbench", "--cfg", "job", "--resolve"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    assert shown.returncode != 0 and "Traceback" not in shown.stderr, shown.stderr
    assert "$MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL='ten' is not a number, and tracking.system_metrics_interval " \
           "takes its value from it" in shown.stderr


def test_the_configs_interval_is_the_one_mlflows_monitor_samples_at(tmp_path, monkeypatch):
    """MLflow's monitor prefers its variable to its argument: with the variable at 60 s and the config at 0.25 s, a
    1.5 s run still gets several samples, and the variable is left as it was."""
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "60")
    uri = premade_store(tmp_path)
    with RunTracker(uri, "depthbench", "sampled", system_metrics=0.25) as tracker:
        time.sleep(1.5)
    assert os.environ["MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL"] == "60"
    history = MlflowClient(uri).get_metric_history(tracker.run_id, "system/cpu_utilization_percentage")
    assert len(history) >= 2, history


def test_a_resumed_runs_system_metrics_continue_its_steps(tmp_path):
    """SystemMetricsMonitor(resume_logging=True) (docs/dependencies.md): the resumed run's samples come after the
    first run's, none written twice at one step."""
    uri = premade_store(tmp_path)
    with RunTracker(uri, "depthbench", "first", system_metrics=0.25) as tracker:
        time.sleep(1.0)
    client, key = MlflowClient(uri), "system/cpu_utilization_percentage"
    first = [m.step for m in client.get_metric_history(tracker.run_id, key)]
    with RunTracker(uri, "depthbench", "first", run_id=tracker.run_id, system_metrics=0.25):
        time.sleep(1.0)
    steps = [m.step for m in client.get_metric_history(tracker.run_id, key)]
    assert first and len(steps) > len(first)
    assert len(steps) == len(set(steps)) and min(set(steps) - set(first)) > max(first)
