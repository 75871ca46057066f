"""The MLflow UI as a user opens it after a sweep: ``mlflow server`` on 127.0.0.1 over the sweep's store, read in
headless Chromium (tests/mlflow_ui.py). Screenshots of each page land in the test's tmp dir for debugging."""
import os
import subprocess
import sys

import pytest

from depthbench import tracking
from tests.conftest import TINY
from tests.mlflow_ui import (browser, expand_run, open_training_view, playwright_missing, show_metric_columns,
                             sweep_runs, table_cell)
from tests.servers import engine_missing, mlflow_server

METRIC = "test_norm/abs_rel"


def run_link(page, run):
    """The run's name in the table, a link to its page."""
    return table_cell(page, run.info.run_id, "attributes.`Run Name`").get_by_role("link")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, frame_cache):
    """A finished 2×1 sweep (two seeds) at TINY size, its final models logged: the store and what it holds."""
    if why := playwright_missing():  # before training: a machine without the browser learns it at once
        engine_missing(why)
    tmp = tmp_path_factory.mktemp("ui")
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop(tracking.PARENT_ENV, None)
    env.pop("MLFLOW_TRACKING_URI", None)
    out = subprocess.run([sys.executable, "-m", "depthbench", "-m", *TINY, "trainer.seed=0,1", "trainer.threads=1",
                          "tracking.log_models=final", "report.auto=false",  # the UI, not the report
                          f"data.source.cache_dir={frame_cache}",
                          f"trainer.cache_dir={frame_cache}"],
                         cwd=tmp, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    client, exp, parent, children = sweep_runs(uri)
    assert len(children) == 2 and all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in children)
    models = {m.source_run_id: m for m in client.search_logged_models([exp.experiment_id])}
    assert sorted(models) == sorted(r.info.run_id for r in children)
    return uri, tmp, exp, parent, children, models


@pytest.mark.slow
def test_the_ui_lists_the_sweeps_runs_with_their_metrics_and_each_runs_model(sweep, tmp_path):
    uri, store, exp, parent, children, models = sweep
    with mlflow_server(uri, store / "served-artifacts") as server, browser() as page:
        open_training_view(page, server.url, exp.experiment_id)
        expand_run(page, parent.info.run_id, [r.info.run_id for r in children])
        show_metric_columns(page, METRIC)
        page.screenshot(path=tmp_path / "runs-table.png")
        for r in children:
            assert run_link(page, r).inner_text() == r.info.run_name
            value = table_cell(page, r.info.run_id, f"metrics.`{METRIC}`")
            assert float(value.inner_text()) == pytest.approx(r.data.metrics[METRIC], rel=1e-3)
            assert table_cell(page, r.info.run_id, "attributes.`Models`").inner_text().strip() == "model"
        assert run_link(page, parent).inner_text() == parent.info.run_name
        # the model page, as a user reaches it: the "model" link in the run's row (it opens a new tab)
        first = children[0]
        model = models[first.info.run_id]
        link = table_cell(page, first.info.run_id, "attributes.`Models`").get_by_role("link", name="model")
        assert link.get_attribute("href") == f"#/experiments/{exp.experiment_id}/models/{model.model_id}"
        page.goto(f"{server.url}/{link.get_attribute('href')}")
        page.get_by_text(model.model_id, exact=True).wait_for()
        page.get_by_role("link", name=first.info.run_name).first.wait_for()  # its source run
        page.get_by_text(f"Metrics ({len(model.metrics)})", exact=True).wait_for()  # the metrics linked to it
        page.screenshot(path=tmp_path / "model-page.png")
        # the run's metric charts (what docs/ui-metric-charts.png shows)
        page.goto(f"{server.url}/#/experiments/{exp.experiment_id}/runs/{first.info.run_id}/model-metrics")
        for section in ("test_norm", "train"):
            page.get_by_text(section, exact=True).first.wait_for()
        page.screenshot(path=tmp_path / "metric-charts.png")
