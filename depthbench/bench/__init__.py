"""The benchmarks, and the fake store they and the report's tests fill.

    python -m depthbench.bench [speed] …   training speed: harness vs a textbook loop vs the machine's peak
    python -m depthbench.bench precision …  bf16 vs fp32 final test metrics over seeds
    python -m depthbench.bench report …     how long a report of a large store takes
    python -m depthbench.bench launchers …  each Hydra launcher's start-up cost per job (basic, joblib, slurm)
    python -m depthbench.bench runs …       whole runs, part by part, against the time their FLOPs need
    python -m depthbench.bench latency …    inference latency of Models 0, 1 and 2: fp32, bf16 and what auto picks

``training``, ``report``, ``launchers``, ``runs`` and ``latency`` hold one benchmark each; ``fake_store`` fills an MLflow store with runs
shaped like depthbench's own.
"""
from __future__ import annotations

import sys

__all__ = ["main"]


SUBCOMMANDS = (("training", ["speed", "--help"]), ("training", ["precision", "--help"]), ("report", ["--help"]),
               ("launchers", ["--help"]), ("runs", ["--help"]), ("latency", ["--help"]))


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):  # every subcommand with its options and their defaults, not only speed's
        import importlib

        print(__doc__.split("\n\n")[1].rstrip(), end="\n\n")
        for module, args in SUBCOMMANDS:
            try:
                importlib.import_module(f"depthbench.bench.{module}").main(args)
            except SystemExit:  # argparse's --help exits after printing
                print()
        return
    if argv[:1] == ["report"]:
        from depthbench.bench import report

        report.main(argv[1:])
    elif argv[:1] == ["launchers"]:
        from depthbench.bench import launchers

        launchers.main(argv[1:])
    elif argv[:1] == ["runs"]:
        from depthbench.bench import runs

        runs.main(argv[1:])
    elif argv[:1] == ["latency"]:
        from depthbench.bench import latency

        latency.main(argv[1:])
    else:
        from depthbench.bench import training

        training.main(argv)
