"""Resumable, verified downloads: ``python -m depthbench.data download nyu``.

The file streams into ``<dest>.part`` (resumed with an HTTP Range request if a previous attempt
stopped), is checked for its exact size and optionally its SHA-256, and only then renamed onto
``<dest>`` in one atomic step: a half-downloaded file never looks like a finished one. An
unreachable host fails within ``timeout`` seconds with a message, not a hang.
"""
from __future__ import annotations

import hashlib
import logging
import os
import urllib.error
import urllib.request
from pathlib import Path

from tqdm.auto import tqdm

from depthbench.errors import DepthbenchError
from depthbench.console import bar_disabled

__all__ = ["fetch", "sha256_of"]

log = logging.getLogger(__name__)
_CHUNK = 1 << 20


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def fetch(url: str, dest, size: int, sha256: str | None = None, timeout: float = 15.0) -> Path:
    """Downloads ``url`` to ``dest`` unless a file of the right size is already there; returns ``dest``."""
    dest = Path(dest)
    if dest.exists() and dest.stat().st_size == size:
        log.info("%s already present (%d bytes)", dest, size)
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    have = part.stat().st_size if part.exists() else 0
    if have > size:  # not a prefix of this file: start over
        part.unlink()
        have = 0
    if have < size:
        request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
        try:
            response = urllib.request.urlopen(request, timeout=timeout)
        except (urllib.error.URLError, OSError) as e:
            raise DepthbenchError(
                f"cannot download {url}: {getattr(e, 'reason', e)}. This machine may be offline; download the "
                f"file elsewhere and copy it to {dest}, then run again ({have:,} of {size:,} bytes are kept in {part})."
            ) from e
        with response:
            if have and response.status != 206:  # the server ignored Range: rewrite from the start
                have = 0
            with open(part, "ab" if have else "wb") as out, tqdm(total=size, initial=have, unit="B", unit_scale=True,
                                                                 desc=dest.name, disable=bar_disabled()) as bar:
                try:
                    for block in iter(lambda: response.read(_CHUNK), b""):
                        out.write(block)
                        bar.update(len(block))
                except (urllib.error.URLError, OSError) as e:
                    raise DepthbenchError(f"the download of {url} broke off ({e}); run the same command again "
                                          f"to resume from {part}.") from e
    got = part.stat().st_size
    if got != size:
        raise DepthbenchError(f"{part} has {got:,} bytes, expected {size:,}: the download stopped early or the "
                              f"server sent another file. Run the same command again to resume, or delete {part}.")
    if sha256:
        digest = sha256_of(part)
        if digest != sha256:
            part.unlink()
            raise DepthbenchError(f"{url} downloaded with SHA-256 {digest}, expected {sha256}: the file is "
                                  f"corrupt or not the one expected. It was deleted; run the command again.")
    os.replace(part, dest)
    return dest
