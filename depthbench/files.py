"""The probe that a folder takes new files: SQLite's journal and the checkpoints need one before a run starts."""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["probe_writable"]


def probe_writable(folder: Path) -> None:
    """Creates ``folder`` if needed and writes and removes an empty file in it; raises the ``OSError`` if that fails."""
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / f".probe-{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()
