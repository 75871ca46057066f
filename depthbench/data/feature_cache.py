"""Frozen stems' features, computed once per image: in RAM, or past a memory budget in a file read batch by batch.

A transfer model's stems give 320 × 57 × 76 values per image: 5.5 MB in fp32, 7.7 GB for NYU's 795 +
654 images. Two things keep that affordable:

- the dtype the trained layers read: under bf16 autocast the head's first convolution rounds its input
  to bf16 anyway, so features stored in bf16 train exactly as fp32 ones would (half the memory, same
  numbers); in fp32 they stay fp32;
- a budget (``trainer.feature_cache_gb``, default half the RAM available when the run starts): a cache
  that does not fit is written to a file under ``trainer.cache_dir`` and each batch is read back with
  ``pread`` — the page cache holds what fits, the process's own memory stays one batch, and nothing
  swaps. The file is unlinked as soon as it is open, so a crash leaves nothing behind.
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from depthbench.safe_io import disk_full, disk_full_error

__all__ = ["SpilledFeatures", "available_bytes", "budget_bytes"]

log = logging.getLogger(__name__)
FIX = ("point trainer.cache_dir at a disk with room, or give the cache more memory instead (trainer.feature_cache_gb, "
       "up to the RAM free)")


def available_bytes() -> int:
    """MemAvailable from /proc/meminfo (what can be allocated without swapping); total RAM elsewhere."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def budget_bytes(gigabytes: float | None) -> int:
    """``trainer.feature_cache_gb`` in bytes; None: half of what is available now."""
    return int(gigabytes * 2**30) if gigabytes is not None else available_bytes() // 2


class SpilledFeatures:
    """An (N, C, H, W) array in an unlinked file, indexed like a tensor: ``x[idx]`` reads those rows."""

    def __init__(self, folder: Path, shape: tuple[int, ...], dtype: torch.dtype) -> None:
        self.shape, self.dtype = tuple(shape), dtype
        self._row = int(np.prod(shape[1:])) * torch.empty((), dtype=dtype).element_size()
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        fd, path = tempfile.mkstemp(prefix="features-", suffix=".bin", dir=folder)
        os.unlink(path)  # the open descriptor keeps the data; no file outlives the process
        os.ftruncate(fd, self._row * shape[0])
        self._fd = fd

    def __len__(self) -> int:
        return self.shape[0]

    def numel(self) -> int:
        return int(np.prod(self.shape))

    def __setitem__(self, rows: slice, values: torch.Tensor) -> None:
        start = range(len(self))[rows].start
        data = memoryview(values.to(self.dtype).contiguous().view(torch.uint8).numpy().tobytes())
        offset = start * self._row
        try:
            while data:  # a write can be short (a disk filling up takes what fits): the rest is written, or refused
                done = os.pwrite(self._fd, data, offset)
                data, offset = data[done:], offset + done
        except OSError as e:  # the file is sparse until written: a disk without room says so here, mid-cache
            if disk_full(e, self.folder):
                what = f"the frozen stems' feature cache under {self.folder}"
                raise disk_full_error(what, e, FIX, self.folder) from None
            raise

    def __getitem__(self, idx) -> torch.Tensor:
        rows = range(len(self))[idx] if isinstance(idx, slice) else [int(i) for i in torch.as_tensor(idx).reshape(-1)]
        buf = bytearray(len(rows) * self._row)
        for k, i in enumerate(rows):
            buf[k * self._row : (k + 1) * self._row] = os.pread(self._fd, self._row, i * self._row)
        return torch.frombuffer(buf, dtype=torch.uint8).view(self.dtype).view(len(rows), *self.shape[1:])

    def __del__(self) -> None:
        try:
            os.close(self._fd)
        except (AttributeError, OSError):
            pass
