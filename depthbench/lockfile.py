"""An exclusive lock file that says who holds it: ``hold(path)`` for as long as a job owns what the file guards.

The lock is ``fcntl.flock`` on the open file, so the kernel drops it when its process ends in any way (``kill -9``
included): a lock is never left stuck behind a dead process, and no pid in the file has to be judged alive. The file
holds the holder's host, pid and start time (JSON), written once the lock is taken, for the refusal message of the
next process. The holder removes the file while it still holds the lock; a process that opened the old file in that
moment finds, once it has the lock, that the path is no longer its file and takes the new one, so two processes never
both hold "the" lock.
"""
from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path

__all__ = ["Held", "hold"]

log = logging.getLogger(__name__)
HOLDER_WAIT_S = 2.0  # a holder writes its name right after taking the lock: how long a refused process waits to read it
NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)  # a file system that has no flock


class Held(Exception):
    """The lock is another process' now: ``holder`` is what that process wrote (host, pid, since; empty if unread)."""

    def __init__(self, path: Path, holder: dict) -> None:
        super().__init__(f"{path} is held by {holder or 'another process'}")
        self.path, self.holder = path, holder


def _holder(fd: int) -> dict:
    """What the holder wrote into the file (it writes right after taking the lock: wait that long for it)."""
    deadline = time.monotonic() + HOLDER_WAIT_S
    while True:
        try:
            return json.loads(os.pread(fd, 4096, 0).decode() or "null") or {}
        except (ValueError, UnicodeDecodeError):  # empty, or caught mid-write
            if time.monotonic() > deadline:
                return {}
            time.sleep(0.05)


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


@contextmanager
def hold(path: Path):
    """``path`` locked by this process for the block, or ``Held`` (naming the holder) at once when another has it.

    Where no lock can be had the block runs unlocked: the lock guards against a second process, it is no reason to
    refuse the first. A folder that cannot take the file (read-only, not a folder) is the caller's to name (the
    checkpoint folder's own check does, through the run); a file system without flock is warned about here."""
    fd = _lock(path)
    if fd is None:
        yield
        return
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                 "since": time.strftime("%Y-%m-%d %H:%M:%S %z")}).encode())
        yield
    finally:
        path.unlink(missing_ok=True)  # still locked: whoever opened it meanwhile sees it gone and retries
        os.close(fd)


def _lock(path: Path) -> int | None:
    """The locked file's descriptor; None where no lock can be had; ``Held`` when another process has it."""
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:  # an unwritable or impossible folder: the caller's own check names it
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise Held(path, holder) from None
        except OSError as e:
            os.close(fd)
            if e.errno not in NO_LOCKS:
                raise
            log.warning("no lock on %s (%s: this file system has no flock): nothing stops a second process here",
                        path, e.strerror or e)
            return None
        except BaseException:
            os.close(fd)
            raise
        if _same_file(fd, path):
            return fd
        os.close(fd)  # the file was removed (or replaced) while this process waited on it: lock the new one
