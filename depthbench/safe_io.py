"""Safe file I/O for a run: the probe that a folder takes new files (SQLite's journal and the checkpoints need one
before a run starts, so a read-only folder is said before anything is half-written), and the one way a torch file
is read (tensors and plain values, never code)."""
from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any

from depthbench.errors import DepthbenchError

__all__ = ["probe_writable", "load_tensors"]


def probe_writable(folder: Path) -> None:
    """Creates ``folder`` if needed and writes and removes an empty file in it; raises the ``OSError`` if that fails."""
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / f".probe-{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()


def load_tensors(path: str | Path, name: str, fix: str) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU: tensors, dicts, lists, numbers and strings, which is all
    depthbench writes. A pickle is a program: one that names any other function or class (``os.system``, a
    ``__reduce__`` payload) is refused before anything in it runs, as is a file that is not a torch file at all.
    Either way the ``DepthbenchError`` says ``name`` (e.g. ``the checkpoint <path>``) and then ``fix``."""
    import torch

    try:
        with warnings.catch_warnings():  # torch warns about a raw pickle's protocol before refusing it
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, zeroed, foreign: torch raises several types
        text = str(e)
        code = re.search(r"GLOBAL ([\w.]+)", text)
        if code:
            raise DepthbenchError(
                f"{name} is not a file depthbench wrote: besides tensors and plain values its pickle calls "
                f"{code[1]}, so it was refused unread and nothing in it ran (torch.load with weights_only=True); "
                f"{fix}.") from None
        detail = re.search(r"WeightsUnpickler error:\s*(.+)", text)
        raise DepthbenchError(
            f"{name} cannot be read ({type(e).__name__}: {detail[1].strip() if detail else text.splitlines()[0]}); "
            f"it is damaged or not a torch file: {fix}.") from None
