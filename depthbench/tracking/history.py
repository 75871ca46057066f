"""Metric histories read back: the report's curves (``histories``) and one run's series (``series``).

MLflow's public API reads one history per call (``MlflowClient.get_metric_history``). The report's curves of 200
runs shaped like ``python -m benchmarks report``'s (1750 epochs) are 1200 calls: 13–32 s through the client
(serial, 4 or 8 threads; two runs of ``python scripts/curve_read_cost.py 200`` on this loaded 2-core machine,
December 2026) against 0.8–1.0 s for SQL on the SQLite store's ``metrics`` table, and the report's whole budget for
200 runs is 15 s. So a SQLite store is read by SQL when its ``metrics`` table has the columns read here
(``METRICS_COLUMNS``, MLflow's schema since 1.x); a store whose schema differs (a later MLflow) and every server go
through the client, which the tests compare the SQL against.
"""
from __future__ import annotations

import logging
import sqlite3
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from pathlib import Path

from mlflow.tracking import MlflowClient

from depthbench.tracking.store import logged_value, sqlite_path

__all__ = ["METRICS_COLUMNS", "sql_schema_problem", "histories", "series"]

log = logging.getLogger(__name__)
# what the SQL reads of MLflow's metrics table: NaN is kept as 0 with is_nan set (see store.logged_value)
METRICS_COLUMNS = ("run_uuid", "key", "step", "value", "timestamp", "is_nan")


def sql_schema_problem(db: Path) -> str | None:
    """None when the SQLite file ``db`` holds MLflow's ``metrics`` table with ``METRICS_COLUMNS``; else what differs."""
    try:
        with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
            columns = {row[1] for row in con.execute("PRAGMA table_info(metrics)")}
    except sqlite3.Error as e:
        return f"it cannot be read ({e})"
    missing = [c for c in METRICS_COLUMNS if c not in columns]
    if not columns:
        return "it has no metrics table"
    return f"its metrics table has no column {', '.join(missing)}" if missing else None


def _sql(db: Path, run_ids: list[str], keys: tuple[str, ...]) -> list[tuple]:
    rows = []
    with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        for i in range(0, len(run_ids), 500):  # SQLite caps the variables of one statement
            chunk = run_ids[i : i + 500]
            found = con.execute(f"SELECT run_uuid, key, step, value, timestamp, is_nan FROM metrics WHERE key IN "
                                f"({','.join('?' * len(keys))}) AND run_uuid IN ({','.join('?' * len(chunk))})",
                                [*keys, *chunk])
            rows += [(r, k, step, logged_value(v, bool(nan)), t) for r, k, step, v, t, nan in found]
    return rows


def histories(uri: str, run_ids: list[str], keys: tuple[str, ...], workers: int = 8,
              client: MlflowClient | None = None, sql: bool | None = None) -> list[tuple[str, str, int, float, int]]:
    """``(run_id, key, step, value, timestamp)`` of each of ``keys``' histories of ``run_ids``, NaN and ±inf as
    logged (a step written twice is there twice). ``sql``: None picks SQL for a SQLite store whose schema fits and
    the client otherwise; True or False forces one (the tests compare the two)."""
    db = sqlite_path(uri)
    if sql is None and db is not None:
        problem = sql_schema_problem(db)
        sql = problem is None
        if problem:
            log.warning("the SQLite store %s is read through MLflow's client, slower (about 12 ms per run and key "
                        "here): %s (this depthbench reads %s)", db, problem, ", ".join(METRICS_COLUMNS))
    if sql:
        return _sql(db, list(run_ids), tuple(keys))
    client = client or MlflowClient(uri)

    def history(job):
        run_id, key = job
        return [(run_id, key, m.step, logged_value(m.value), m.timestamp)
                for m in client.get_metric_history(run_id, key)]

    with ThreadPoolExecutor(workers) as pool:
        return [row for rows in pool.map(history, [(r, k) for r in run_ids for k in keys]) for row in rows]


def series(uri: str, run_id: str, key: str) -> list[float]:
    """The values of one run's metric ``key`` in step order (through the client: one call)."""
    return [logged_value(m.value) for m in sorted(MlflowClient(uri).get_metric_history(run_id, key),
                                                 key=lambda m: (m.step, m.timestamp))]
