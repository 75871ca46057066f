"""A run's params as MLflow keeps them: in log_batch calls of 100, and a value longer than MLflow's cap kept whole
(MLflow itself would cut it with a warning only)."""
import json
import logging
from pathlib import Path

from mlflow.tracking import MlflowClient

from depthbench.tracking import LONG_PARAMS, PARAM_LIMIT, RunTracker
from tests.conftest import premade_store


def test_params_go_in_batches_and_a_long_value_is_kept_whole_and_said_to_be_cut(tmp_path, monkeypatch, caplog):
    uri = premade_store(tmp_path)
    batches = []
    real = MlflowClient.log_batch
    monkeypatch.setattr(MlflowClient, "log_batch", lambda self, run_id,
                        **k: (batches.append(k), real(self, run_id, **k))[1])
    long = "[" + ", ".join(f"{{start:{i},end:{i + 1},lr:0.001,batch_size:4}}" for i in range(300)) + "]"
    assert len(long) > PARAM_LIMIT
    params = {f"p{i:03d}": str(i) for i in range(150)} | {"schedule.phases": long}
    with caplog.at_level(logging.WARNING, logger="depthbench.tracking"), RunTracker(uri, "depthbench", "x",
                                                                                    heartbeat=None) as t:
        t.log_params(params)
    assert [len(b["params"]) for b in batches if b.get("params")] == [100, 51]  # MLflow's cap: 100 per call
    client = MlflowClient(uri)
    run = client.get_run(t.run_id)
    kept = run.data.params["schedule.phases"]
    assert len(kept) <= PARAM_LIMIT and kept.startswith(long[:1000]) and f"cut: {len(long)} characters" in kept
    assert LONG_PARAMS in kept and run.data.tags["params_cut"] == "schedule.phases"
    whole = json.loads(Path(client.download_artifacts(t.run_id, LONG_PARAMS, str(tmp_path))).read_text())
    assert whole == {"schedule.phases": long}
    assert all(run.data.params[k] == v for k, v in params.items() if k != "schedule.phases")
    assert "schedule.phases" in caplog.text and LONG_PARAMS in caplog.text
