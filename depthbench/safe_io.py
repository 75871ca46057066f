"""Safe file I/O for a run: the probe that a folder takes new files (SQLite's journal and the checkpoints need one
before a run starts, so a read-only folder is said before anything is half-written), the one way a torch file is
read (tensors and plain values, never code), the one way a file is replaced (``atomic_write``: whole or not at all,
its temp file cleaned even after a kill), and the one test of a full disk (``disk_full``: a full disk is no outage
of anything, and it is named as what it is)."""
from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
import warnings
from pathlib import Path
from typing import IO, Any, Callable

from depthbench.errors import DepthbenchError

__all__ = ["probe_writable", "load_tensors", "atomic_write", "temp_path", "remove_strays", "disk_full",
           "disk_full_error"]

# ``atomic_write``'s temp file: ``.<name>.<pid>.tmp`` beside the file it replaces
_TEMP = re.compile(r"^\..+\.\d+\.tmp$")
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
# what SQLite (SQLITE_FULL) and torch's zip writer say when the disk is full: neither keeps the OSError's errno
_FULL_TEXT = re.compile(r"database or disk is full|no space left on device|disk quota exceeded", re.I)
_swept: set[Path] = set()  # folders whose strays this process removed already: once per folder is enough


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


def _chain(error: BaseException):
    """``error`` and the errors it was raised from or while handling."""
    seen = set()
    e: BaseException | None = error
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def disk_full(error: BaseException, folder: Path | None = None) -> bool:
    """Whether ``error`` (or an error it was raised from) says a disk is full: ENOSPC or EDQUOT, SQLite's "database or
    disk is full", torch's write failure on a disk with no room. With ``folder``, also when the write failed and that
    folder's file system has no block left (a library that dropped the errno on the way up)."""
    if any(isinstance(e, OSError) and e.errno in _FULL_ERRNOS or _FULL_TEXT.search(str(e)) for e in _chain(error)):
        return True
    if folder is not None:
        try:
            st = os.statvfs(folder)
            return st.f_bavail == 0
        except OSError:
            return False
    return False


def disk_full_error(what: str, error: BaseException, fix: str, folder: Path | None = None) -> DepthbenchError:
    """The one sentence of a full disk: ``what`` could not be written because the disk under it is full (with what
    is left on it: ``folder``, else the folder of the file the error names), then ``fix``. Nothing is retried or
    spooled: waiting frees no space."""
    if folder is None:
        named = next((e.filename for e in _chain(error) if isinstance(e, OSError) and e.filename), None)
        folder = Path(os.fsdecode(named)).parent if named else None
    left = ""
    if folder is not None:
        try:
            left = f", {shutil.disk_usage(folder).free:,} bytes free on it now"
        except OSError:
            pass
    reason = str(error).splitlines()[0][:300] if str(error) else type(error).__name__
    return DepthbenchError(f"{what} could not be written: the disk under it is full ({reason}{left}). This is not "
                           f"an outage that passes by itself: free space on that disk, or {fix}.")


def temp_path(path: Path) -> Path:
    """Where ``atomic_write`` writes ``path`` first: ``.<name>.<pid>.tmp`` beside it (hidden, and never a name a
    reader of the folder looks for)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def remove_strays(folder: Path) -> list[Path]:
    """Removes the temp files of ``atomic_write``s whose writer is gone (a SIGKILL, the OOM killer or a power cut in
    the middle of a write); returns them. A writer holds an exclusive ``flock`` on its temp file until it is renamed:
    a temp file whose lock can be taken has no writer left, on this host or (over NFS's lock manager) another, and
    whatever its pid names now. A temp file whose writer lives is left alone."""
    removed = []
    try:
        entries = [e for e in os.scandir(folder) if _TEMP.match(e.name) and e.is_file(follow_symlinks=False)]
    except OSError:
        return removed
    for entry in entries:
        try:
            fd = os.open(entry.path, os.O_RDWR | os.O_NOFOLLOW)  # NFS's locks need a writable descriptor
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.path.samestat(os.fstat(fd), os.stat(entry.path)):  # still the file that was found, not a new one
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:  # locked: its writer is alive; or it went meanwhile
            pass
        finally:
            os.close(fd)
    return removed


def _open_locked(tmp: Path) -> IO[bytes]:
    """``tmp`` created (or emptied) and held under an exclusive lock; reopened if a ``remove_strays`` elsewhere
    unlinked it between the open and the lock (it saw an unlocked temp file)."""
    while True:
        f = open(tmp, "wb")
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            if os.path.samestat(os.fstat(f.fileno()), os.stat(tmp)):
                return f
        except FileNotFoundError:
            pass
        f.close()


def atomic_write(path: Path, write: Callable[[IO[bytes]], None], fix: str, durable: bool = True) -> None:
    """Replaces ``path`` with what ``write(file)`` writes, whole or not at all: into ``temp_path(path)`` under a lock,
    then (``durable``: after an fsync, so that a power cut cannot leave a renamed but empty file) ``os.replace``. The
    first write of a process into a folder first removes the folder's strays (``remove_strays``). A full disk raises
    ``disk_full_error`` with ``fix`` (what else to do than free space), and leaves no temp file."""
    path = Path(path)
    if path.parent not in _swept:
        remove_strays(path.parent)
        _swept.add(path.parent)
    tmp = temp_path(path)
    try:
        with _open_locked(tmp) as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
            os.replace(tmp, path)  # still locked: a sweep elsewhere never takes this file for a stray
    except Exception as e:
        if disk_full(e, path.parent):
            raise disk_full_error(str(path), e, fix, path.parent) from None
        raise
    finally:
        tmp.unlink(missing_ok=True)
