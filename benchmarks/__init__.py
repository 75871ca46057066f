"""The project's own benchmarks, run from a clone's top folder (not shipped in the wheel).

    python -m benchmarks [speed] …   training speed: harness vs a textbook loop vs the machine's peak
    python -m benchmarks precision …  bf16 vs fp32 final test metrics over seeds
    python -m benchmarks report …     how long a report of a large store takes
    python -m benchmarks launchers …  each Hydra launcher's start-up cost per job (basic, joblib, slurm)
    python -m benchmarks runs …       whole runs, part by part, against the time their FLOPs need
    python -m benchmarks latency …    inference latency of Models 0, 1 and 2: fp32, bf16 and what auto picks
    python -m benchmarks bound …      a training step operator class by operator class, and the bound it sets

``speed``, ``precision_check``, ``report``, ``launchers``, ``runs``, ``latency`` and ``bound`` hold one benchmark each,
``header`` the lines every report opens with; ``tests/fake_store.py`` fills the MLflow store that ``report`` reads.
"""
from __future__ import annotations

import sys

__all__ = ["main"]


# subcommand: the module that runs it (speed is also what no subcommand runs)
SUBCOMMANDS = {"speed": "speed", "precision": "precision_check", "report": "report", "launchers": "launchers",
               "runs": "runs", "latency": "latency",
               "bound": "bound"}


def main(argv: list[str] | None = None) -> None:
    import importlib

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):  # every subcommand with its options and their defaults, not only speed's
        print(__doc__.split("\n\n")[1].rstrip(), end="\n\n")
        for module in SUBCOMMANDS.values():
            try:
                importlib.import_module(f"benchmarks.{module}").main(["--help"])
            except SystemExit:  # argparse's --help exits after printing
                print()
        return
    if argv[:1] and argv[0] in SUBCOMMANDS:
        importlib.import_module(f"benchmarks.{SUBCOMMANDS[argv[0]]}").main(argv[1:])
    else:
        importlib.import_module("benchmarks.speed").main(argv)
