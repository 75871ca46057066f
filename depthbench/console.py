"""What every command prints the same way: whether tqdm draws a bar, and a duration as a clock. It imports nothing of
depthbench's, so the training loop, the downloads and the sweep's progress can all use it without importing one
another."""
from __future__ import annotations

import os

__all__ = ["bar_disabled", "clock"]


def bar_disabled() -> bool | None:
    """tqdm's ``disable``: True when TQDM_DISABLE says so, else None (no bar when stderr is not a terminal). An explicit
    ``disable=None`` would override tqdm's own reading of TQDM_DISABLE."""
    return True if os.environ.get("TQDM_DISABLE", "").strip().lower() not in ("", "0", "false", "no") else None


def clock(seconds: float) -> str:
    """``1:02:03`` or ``2:03`` (minutes:seconds): a progress line's elapsed and remaining times."""
    s = int(round(max(seconds, 0)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
