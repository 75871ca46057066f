"""``python -m benchmarks report``: how long a report of a large store takes (target: 200 runs ≤ 15 s).

Fills a temporary SQLite store with fake runs shaped like the paper's Table 1 runs (1750 epochs, an
evaluation every 50, snapshots at 250/750/1000/1750, 654 NYU test images), then times ``build`` on it.
"""
from __future__ import annotations

import argparse
import itertools
import logging
import tempfile
import time
from pathlib import Path

from depthbench.report import build
from tests.fake_store import fake_run, fake_sweep
from benchmarks.header import header


def _fill(uri: str, args) -> None:
    configs = itertools.cycle(itertools.product(("pure", "transfer"), ("rmse", "rmsle", "silog"), (8, 32, 128, 795)))
    parent = fake_sweep(uri)
    for i, (model, loss, subset) in zip(range(args.runs), configs):
        fake_run(uri, model=model, loss=loss, subset=subset, seed=i // 24, parent=parent, epochs=args.epochs,
                 eval_every=50, snapshot_epochs=(250, 750, 1000, args.epochs), n_test=args.test_images,
                 image_size=(228, 304), output_size=(55, 74), abs_rel=0.2 + 0.001 * (i % 7))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks report", description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--epochs", type=int, default=1750)
    parser.add_argument("--test-images", type=int, default=654)
    parser.add_argument("--out", default="reports/bench/report.md", help="where the timing table goes")
    parser.add_argument("--store", help="keep the filled store in this folder and reuse it when run again")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] %(message)s")
    logging.getLogger("depthbench.tracking").setLevel(logging.WARNING)  # one line per fake run otherwise
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.store or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        uri = f"sqlite:///{folder.resolve() / 'mlflow.db'}"
        tic = time.perf_counter()
        reused = (folder / "mlflow.db").exists()
        if not reused:
            _fill(uri, args)
        fill = "reused" if reused else f"{time.perf_counter() - tic:.1f}"
        lines: list[str] = []  # the report's own log line splits its time
        catch = logging.Handler()
        catch.emit = lambda record: lines.append(record.getMessage())
        logging.getLogger("depthbench.report").addHandler(catch)
        tic = time.perf_counter()
        build(uri, Path(tmp) / "report", sweep="latest")
        seconds = time.perf_counter() - tic
        logging.getLogger("depthbench.report").removeHandler(catch)
    text = "\n".join([
        "# Report benchmark", "",
        *header(f"python -m benchmarks report --runs {args.runs} --epochs {args.epochs} --test-images "
                f"{args.test_images}{' --store ' + args.store if args.store else ''}"), "",
        "| runs | epochs per run | test images | fill the store (s) | report (s) | target |",
        "|---:|---:|---:|---:|---:|---|",
        f"| {args.runs} | {args.epochs} | {args.test_images} | {fill} | **{seconds:.1f}** | ≤ 15 s for 200 runs |", "",
        f"The report's own log line: `{lines[-1].split(': /')[0] if lines else 'none'}`.", ""])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
