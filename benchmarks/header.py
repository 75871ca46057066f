"""The lines every benchmark report opens with: the command that wrote it, when, at which commit and torch version,
on which CPU (its name, the vector and matrix extensions that decide fp32 vs bf16 speed, cores and torch threads),
and the machine's load — a timing on a busy machine is flagged by its load, not hidden."""
from __future__ import annotations

import os
import time
from pathlib import Path

import torch

from depthbench import tracking
from depthbench.precision import cpu_flags, cpu_name

__all__ = ["REPORT", "header", "isa", "load", "fmt", "csv", "write"]

# relative to the folder the command runs in (from a checkout's root: the committed reports/bench/); never the
# package's own folder, which in an installed wheel is site-packages
REPORT = Path("reports") / "bench"


def isa() -> str:
    """The CPU's vector and matrix extensions that decide fp32 vs bf16 speed."""
    flags = cpu_flags()
    if not flags:
        return "flags unknown"
    return ", ".join(f if f in flags else f"no {f}" for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16"))


def load() -> str:
    """The load average over 1, 5 and 15 minutes, now."""
    return ", ".join(f"{v:.2f}" for v in os.getloadavg())


def header(command: str, loads: str | None = None, note: str = "") -> list[str]:
    """Two lines: ``- command: `command`, date, commit, torch[note]`` and ``- CPU: ...; load average ...``, the load
    as ``loads`` says it (default: now, "at the end" of the work the report holds)."""
    git = tracking.git_info()
    dirty = " (dirty)" if str(git.get("git_dirty", "")).lower() == "true" else ""
    return [f"- command: `{command}`, {time.strftime('%Y-%m-%d %H:%M')}, commit "
            f"`{git['mlflow.source.git.commit'][:7]}`{dirty}, torch {torch.__version__}{note}",
            f"- CPU: {cpu_name()} ({isa()}), {os.cpu_count()} logical cores, {torch.get_num_threads()} torch threads; "
            f"load average (1, 5, 15 min) {loads or 'at the end: ' + load()}"]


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
