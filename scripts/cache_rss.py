"""Peak RSS of one-epoch runs per model × training-subset size, and of a transfer run whose stem cache spills.

    python scripts/cache_rss.py [--models pure,transfer] [--subsets 32,795] [--tiny-budget-gb 0.25]

Each configuration is its own `python -m depthbench` process (synthetic data, one epoch of batch 4, the default
`trainer.precision=auto`), so its peak RSS (wait4's ru_maxrss) is that run's alone; the memory budget each run
used (`trainer.feature_cache_gb`, default half of MemAvailable at its start) and where its stem cache went are
read from the run's log line. Prints a markdown table and the CPU model.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from depthbench import tracking
from depthbench.precision import cpu_name


def one_epoch(model: str, subset: int, budget: float | None, store: str, out: str, extra: tuple[str, ...] = (),
              env: dict[str, str] | None = None) -> dict:
    """One epoch of batch 4 in its own process: peak RSS, wall, the run's tags and its log."""
    cmd = [sys.executable, "-m", "depthbench", f"model={model}", f"subset={subset}", "schedule=constant",
           "schedule.phases=[{start:0,end:1,lr:1.0e-3,batch_size:4}]", "schedule.snapshot_epochs=[]",
           "schedule.eval_every=1", f"tracking.uri={store}", "tracking.log_models=none", "report.auto=false",
           f"hydra.run.dir={out}/{model}-{subset}-{budget}", *extra]
    if budget is not None:
        cmd.append(f"trainer.feature_cache_gb={budget}")
    tic = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True, env={**os.environ, **(env or {})})
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - tic
        log.seek(0)
        text = log.read()
    if status != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{text[-3000:]}")
    cache = next((line.split("features of ", 1)[1] for line in text.splitlines()
                  if "cached frozen-stem features" in line), "none (no frozen stems)")
    run = tracking.search_runs(store, "depthbench", order_by=["attributes.start_time DESC"], max_results=1)[0]
    return {"model": model, "subset": subset, "budget": budget, "rss_gb": usage.ru_maxrss / 2**20, "wall": wall,
            "tags": run.data.tags, "cache": cache, "log": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="pure,transfer")
    ap.add_argument("--subsets", default="32,795")
    ap.add_argument("--tiny-budget-gb", type=float, default=0.25, help="a transfer run at the largest subset with "
                    "this budget shows the spill (0: skip)")
    args = ap.parse_args()
    subsets = [int(s) for s in args.subsets.split(",")]
    jobs = [(m, s, None) for m in args.models.split(",") for s in subsets]
    if args.tiny_budget_gb and "transfer" in args.models:
        jobs.append(("transfer", max(subsets), args.tiny_budget_gb))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        store = f"sqlite:///{tmp}/mlflow.db"
        for model, subset, budget in jobs:
            r = one_epoch(model, subset, budget, store, tmp)
            rows.append(r)
            print(f"{model} subset={subset} budget={budget}: peak RSS {r['rss_gb']:.2f} GB, {r['wall']:.0f} s",
                  flush=True)
    print(f"\nCPU: {cpu_name()}, {os.cpu_count()} cores; load average at end: "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}\n")
    print("| model | subset | precision | cache budget | stem cache | peak RSS | wall "
          "|\n|---|---:|---|---|---|---:|---:|")
    for r in rows:
        t = r["tags"]
        budget = f"{r['budget']} GB" if r["budget"] else "default (½ MemAvailable)"
        print(f"| {r['model']} | {r['subset']} | {t.get('precision.chosen', '?')} | {budget} | {r['cache']} "
              f"| {r['rss_gb']:.2f} GB | {r['wall']:.0f} s |")


if __name__ == "__main__":
    main()
