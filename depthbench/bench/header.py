"""The lines every benchmark report opens with: the command that wrote it, when, at which commit, on which torch and
CPU, and the machine's load (a timing on a busy machine is flagged by its load, not hidden)."""
from __future__ import annotations

import datetime
import os
from pathlib import Path

import torch

from depthbench import tracking
from depthbench.precision import cpu_name

__all__ = ["REPORT", "header", "fmt", "csv"]

# relative to the folder the command runs in (from a checkout's root: the committed reports/bench/); never the
# package's own folder, which in an installed wheel is site-packages
REPORT = Path("reports") / "bench"


def header(command: str) -> list[str]:
    return [f"- command: `{command}`",
            f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC; git commit "
            f"`{tracking.git_info()['mlflow.source.git.commit'][:10]}` (dirty: {tracking.git_info()['git_dirty']})",
            f"- torch {torch.__version__}, {torch.get_num_threads()} threads; CPU: {cpu_name()}, "
            f"{os.cpu_count()} logical cores",
            f"- load average (1, 5, 15 min) at start: {', '.join(f'{v:.2f}' for v in os.getloadavg())}"]


def fmt(v, spec=".1f", pct=False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:{spec}} %" if pct else f"{v:{spec}}"



def csv(kind=str):
    """An argparse type: a comma-separated list of ``kind``."""
    return lambda text: [kind(v) for v in text.split(",") if v]


def write(text: str, out: Path) -> None:
    """Writes a report to ``out`` (relative to the current folder), or only prints it when ``out`` is ``-``."""
    if str(out) != "-":
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}")
