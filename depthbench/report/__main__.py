"""``python -m depthbench.report``: the report of a sweep, an experiment or any filtered set of runs."""
from __future__ import annotations

import argparse
import os
import sys

from depthbench import command
from depthbench.report import build
from depthbench.report.register import DEFAULT_METRIC, register_best
from depthbench.tracking.stale import end_stale
from depthbench.tracking import resolve_uri

DESCRIPTION = ("The report of a sweep, an experiment or any filtered set of runs: Tables 1-2 beside the paper's "
               "numbers, Model 1 vs Model 2, paired-bootstrap comparisons, figures and failed runs, rebuilt from "
               "the MLflow store into <out>/README.md, <out>/figures/ and <out>/runs.csv.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.report", description=DESCRIPTION)
    parser.add_argument("--tracking-uri", help="MLflow store: sqlite:////abs/mlflow.db or http://host:port "
                                               "(default: $MLFLOW_TRACKING_URI when set, else ./mlflow.db)")
    parser.add_argument("--experiment", default=os.environ.get("MLFLOW_EXPERIMENT_NAME", "depthbench"),
                        help="MLflow experiment (tracking.experiment; default: $MLFLOW_EXPERIMENT_NAME when set, else "
                             "depthbench)")
    parser.add_argument("--sweep", help="a sweep's parent run id or name (sweep-YYYYmmdd-HHMMSS), or 'latest'")
    parser.add_argument("--filter", default="", help="MLflow filter, e.g. \"params.model = 'transfer'\"")
    parser.add_argument("--out", help="output folder (default: reports/<sweep name or experiment>)")
    parser.add_argument("--title", help="the report's heading")
    parser.add_argument("--published", metavar="CSV", help="published results to set beside the runs measured under "
                                                           "their protocol, in the layout of "
                                                           "depthbench/report/published_nyu.csv (the default)")
    parser.add_argument("--register", metavar="NAME", help="register the best finished run as a new version of the "
                                                          "model NAME and point its alias 'best' at it")
    parser.add_argument("--register-metric", default=DEFAULT_METRIC,
                        help=f"the final metric that picks the best run (default: {DEFAULT_METRIC})")
    return command.run(parser, report, argv)


def report(args) -> None:
    uri = resolve_uri(args.tracking_uri)
    end_stale(uri, args.experiment)  # runs a killed process left RUNNING are not "in progress"
    path = build(uri, args.out, args.experiment, args.sweep, args.filter, args.title, published_csv=args.published)
    print(f"report: {path}")
    if args.register:
        run_id, version = register_best(uri, path, args.register, args.register_metric)
        print(f"registered run {run_id} as {args.register} version {version}: models:/{args.register}@best")


if __name__ == "__main__":
    sys.exit(main())
