"""The benchmarks, and the fake store they and the report's tests fill.

    python -m depthbench.bench [speed] …   training speed: harness vs a textbook loop vs the machine's peak
    python -m depthbench.bench precision …  bf16 vs fp32 final test metrics over seeds
    python -m depthbench.bench report …     how long a report of a large store takes
    python -m depthbench.bench launchers …  each Hydra launcher's start-up cost per job (basic, joblib, slurm)
    python -m depthbench.bench runs …       whole runs, part by part, against the time their FLOPs need
    python -m depthbench.bench bound …      a training step operator class by operator class, and the bound it sets

``training``, ``report``, ``launchers``, ``runs`` and ``bound`` hold one benchmark each; ``fake_store`` fills an MLflow store with runs
shaped like depthbench's own.
"""
from __future__ import annotations

import sys

__all__ = ["main"]


SUBCOMMANDS = (("training", ["speed", "--help"]), ("training", ["precision", "--help"]), ("report", ["--help"]),
               ("launchers", ["--help"]), ("runs", ["--help"]),
               ("bound", ["--help"]))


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
    elif argv[:1] == ["bound"]:
        from depthbench.bench import bound

        bound.main(argv[1:])
    else:
        from depthbench.bench import training

        training.main(argv)
