"""How many parallel writers one SQLite MLflow store takes: the evidence behind launcher=joblib on SQLite.

    python scripts/sqlite_parallel_writers.py --writers 8 --batches 200 --datasets 8

Each writer is a process (as a loky worker is) that opens a run in one initialised store, logs params and tags,
then ``--batches`` log_batch calls of 4 metrics with no pause (a harder load than a training job's buffered
flush every 5 s), logs ``--datasets`` datasets that every writer logs at the same moment (a barrier: as parallel jobs on
the same frames do), with MLflow's plain ``log_inputs`` (not depthbench's retry), and ends it. Prints every error and
counts, from the store, runs and metric steps (each exactly once).

It measures MLflow itself, so it calls MLflow's client directly, not ``depthbench.tracking``.
"""
from __future__ import annotations

import argparse
import collections
import multiprocessing as mp
import tempfile
import time
import traceback
from pathlib import Path


def writer(uri: str, exp_id: str, i: int, batches: int, datasets: int, barrier, queue) -> None:
    from mlflow.entities import Dataset, DatasetInput, Metric, Param, RunTag
    from mlflow.tracking import MlflowClient

    errors, client = [], MlflowClient(uri)
    try:
        run_id = client.create_run(exp_id, run_name=f"w{i}").info.run_id
        client.log_batch(run_id, params=[Param(f"p{k}", str(k)) for k in range(60)],
                         tags=[RunTag(f"t{k}", str(k)) for k in range(30)])
        for step in range(batches):
            now = int(time.time() * 1000)
            try:
                client.log_batch(run_id, metrics=[Metric(f"m{k}", float(step), now, step) for k in range(4)])
            except Exception as e:  # noqa: BLE001  counted, then the writer goes on
                errors.append(f"w{i} step {step}: {type(e).__name__}: {str(e)[:160]}")
        for d in range(datasets):
            barrier.wait(timeout=120)
            try:
                client.log_inputs(run_id, [DatasetInput(Dataset(f"frames-{d}", f"digest{d}", "local", "/data"), [])])
            except Exception as e:  # noqa: BLE001
                errors.append(f"w{i} dataset {d}: {type(e).__name__}: {str(e)[:160]}")
        client.set_terminated(run_id, "FINISHED")
    except Exception as e:  # noqa: BLE001
        errors.append(f"w{i}: {type(e).__name__}: {str(e)[:160]}\n{traceback.format_exc(limit=2)}")
    queue.put(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--writers", type=int, default=8)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--datasets", type=int, default=8)
    args = parser.parse_args()
    from mlflow.tracking import MlflowClient

    with tempfile.TemporaryDirectory() as tmp:
        uri = f"sqlite:///{Path(tmp) / 'mlflow.db'}"
        exp_id = MlflowClient(uri).create_experiment("stress")  # the store made once, as the sweep callback does
        ctx, tic = mp.get_context("spawn"), time.perf_counter()
        queue, barrier = ctx.Queue(), ctx.Barrier(args.writers)
        procs = [ctx.Process(target=writer, args=(uri, exp_id, i, args.batches, args.datasets, barrier, queue))
                 for i in range(args.writers)]
        for p in procs:
            p.start()
        errors = [e for _ in procs for e in queue.get()]
        for p in procs:
            p.join()
        seconds = time.perf_counter() - tic
        client = MlflowClient(uri)
        runs = client.search_runs([exp_id])
        bad = [f"{r.info.run_name} {k}: {len(steps)} steps, {len(set(steps))} distinct"
               for r in runs for k in (f"m{j}" for j in range(4))
               if sorted(steps := [m.step
                                   for m in client.get_metric_history(r.info.run_id, k)]) != list(range(args.batches))]
        bad += [f"{r.info.run_name}: {r.info.status}, {len(r.data.params)} params, {len(r.data.tags)} tags"
                for r in runs
                if r.info.status != "FINISHED" or len(r.data.params) != 60
                or len([t for t in r.data.tags if t[0] == "t"]) != 30]
    print(f"{args.writers} writers x ({args.batches} metric batches, {args.datasets} shared datasets) in {seconds:.1f} "
          f"s: {len(runs)} runs, {len(errors)} write errors, {len(bad)} incomplete records")
    kinds = collections.Counter(("dataset: " if " dataset " in e else "metrics: " if " step " in e else "") +
                                e.split(": ", 1)[1].split("\n")[0][:120] for e in errors)
    for kind, count in kinds.most_common():
        print(f"  {count} x {kind}")
    for line in bad:
        print(" ", line)


if __name__ == "__main__":
    main()
