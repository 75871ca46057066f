"""``python -m depthbench.report``: the report of a sweep, an experiment or any filtered set of runs."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from depthbench.errors import DepthbenchError
from depthbench.report import build

DESCRIPTION = ("The report of a sweep, an experiment or any filtered set of runs: Tables 1-2 beside the paper's "
               "numbers, Model 1 vs Model 2, paired-bootstrap comparisons, figures and failed runs, rebuilt from "
               "the MLflow store into <out>/README.md, <out>/figures/ and <out>/runs.csv.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.report", description=DESCRIPTION)
    parser.add_argument("--tracking-uri", default=f"sqlite:///{Path('mlflow.db').resolve()}",
                        help="MLflow store: sqlite:////abs/mlflow.db or http://host:port (default: ./mlflow.db)")
    parser.add_argument("--experiment", default="depthbench", help="MLflow experiment (tracking.experiment)")
    parser.add_argument("--sweep", help="a sweep's parent run id or name (sweep-YYYYmmdd-HHMMSS), or 'latest'")
    parser.add_argument("--filter", default="", help="MLflow filter, e.g. \"params.model = 'transfer'\"")
    parser.add_argument("--out", help="output folder (default: reports/<sweep name or experiment>)")
    parser.add_argument("--title", help="the report's heading")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    try:
        path = build(args.tracking_uri, args.out, args.experiment, args.sweep, args.filter, args.title)
    except DepthbenchError as e:
        logging.error("%s", e)
        return 2
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
