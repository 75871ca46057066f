"""``trainer.keep_freed_memory``: glibc keeps the memory a training step frees, for the next step to reuse.

glibc serves every allocation over its mmap threshold (128 KiB to 32 MiB) with its own ``mmap`` and gives it
back with ``munmap`` when freed. A training step allocates and frees the same activation and gradient buffers
every step (tens of MB each at batch 32), so each step re-faults and zeroes them page by page: on a 2-core AMD
EPYC, Model 1 in fp32 took 3.7 million minor page faults and 6.2 s of kernel time in 6 steps of batch 32, and
trained 14.0 img/s against 19.4 with this on (batch 4: 15.3 against 19.4); a whole quick run of Model 2 took 17.3
million faults and trained in 84 s before, 1.7 million and 61 s with this and its layout timed at batch 32
(``reports/bench/runs.md`` has such a run part by part).
Serving them from the heap and never trimming it keeps them mapped: same numbers, fewer faults; what the
process holds stays at its peak until it exits (which a training process reaches every step anyway).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["keep_freed_memory"]

log = logging.getLogger(__name__)
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's malloc.h
TRIM_THRESHOLD = 2**31 - 1  # bytes of free heap top kept before any is given back (an int: mallopt's argument)


def keep_freed_memory() -> bool:
    """Makes glibc's malloc keep freed memory for reuse (no mmap'd chunks, no heap trimming) in this process.
    True when done; False where the C library is not glibc (musl, macOS, Windows), which is left as it is."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: another libc's mallopt takes other parameters
    except (OSError, AttributeError, TypeError):
        log.debug("trainer.keep_freed_memory: no glibc here (%s); the allocator is left as it is", name)
        return False
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
