"""What reading the report's curves costs: SQL on MLflow's ``metrics`` table vs ``MlflowClient.get_metric_history``.

    python scripts/curve_read_cost.py [RUNS] [STORE]     # default 200 runs into a temporary store

Fills a SQLite store with RUNS runs shaped like ``python -m benchmarks report``'s (1750 epochs, the epoch
loss and train loss every epoch, an evaluation of 19 metrics every 50), then times ``tracking.history.histories``
for the report's ``CURVE_KEYS`` both ways (the client serially and with 4 and 8 threads). A STORE that exists is
reused. Its numbers are quoted in ``depthbench/tracking/history.py``.

It measures MLflow itself, so it calls MLflow's client directly (not ``depthbench.tracking``): to fill the store as
fast as ``log_batch`` can, and as the client path it times.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from depthbench.metrics import METRICS
from depthbench.report.query import CURVE_KEYS
from depthbench.tracking import search_runs
from depthbench.tracking.history import histories


def fill(client: MlflowClient, runs: int) -> None:
    exp = client.create_experiment("curves")
    for _ in range(runs):
        run = client.create_run(exp).info.run_id
        rows = []
        for epoch in range(1, 1751):
            rows += [Metric("train/epoch_loss", 0.5, epoch, 8 * epoch), Metric("train/loss", 0.4, epoch, 8 * epoch)]
            if epoch % 50 == 0:
                rows += [Metric("test/epoch", epoch, epoch, 8 * epoch)]
                rows += [Metric(f"test_{u}/{m}", 0.2, epoch, 8 * epoch) for u in ("norm", "m") for m in METRICS]
        for i in range(0, len(rows), 1000):
            client.log_batch(run, metrics=rows[i : i + 1000])


def main(argv: list[str]) -> None:
    runs = int(argv[0]) if argv else 200
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(argv[1] if len(argv) > 1 else Path(tmp) / "mlflow.db").resolve()
        fresh, uri = not db.exists(), f"sqlite:///{db}"
        client = MlflowClient(uri)
        tic = time.perf_counter()
        if fresh:
            fill(client, runs)
        print(f"{runs} runs: store {'filled in %.0f s' % (time.perf_counter() - tic) if fresh else 'reused'}")
        ids = [r.info.run_id for r in search_runs(uri, "curves", max_results=50000)]
        for label, kwargs in (("SQL", {"sql": True}), ("client, serial", {"sql": False, "workers": 1}),
                              ("client, 4 threads", {"sql": False, "workers": 4}),
                              ("client, 8 threads", {"sql": False, "workers": 8})):
            tic = time.perf_counter()
            rows = histories(uri, ids, CURVE_KEYS, **kwargs)
            print(f"{label}: {len(rows)} values of {len(ids) * len(CURVE_KEYS)} histories in "
                  f"{time.perf_counter() - tic:.2f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
