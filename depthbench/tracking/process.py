"""Who runs a run, and whether that process still lives: the liveness rules behind ``depthbench.tracking.stale``.

Every run (a job's and a sweep's parent) carries its process' identity as tags — host name, boot id, machine id, pid
namespace, pid and the process' start time — its own heartbeat interval and limit, and a heartbeat tag its process
rewrites every ``tracking.heartbeat_interval`` seconds. A RUNNING run is judged here from those tags alone (no MLflow
call), and only what is seen ends it:

- on this host (same host name, boot id, machine id and pid namespace: two machines may share a name, and every
  host's first pid namespace has the same id): alive while its pid exists, is not a zombie and started when the run's
  process did (a pid is reused once its process is gone, so the pid alone proves nothing); gone when the kernel says
  no such process exists;
- a pid this process may not look at (``/proc`` mounted with ``hidepid``, another user's process, no ``/proc``
  access): unknown from the process table, so its heartbeat decides, as for a run of another host;
- elsewhere: alive while its last heartbeat is younger than its limit: the run's own ``tracking.stale_after`` (and at
  least 3 of its own heartbeat intervals), or the reader's when that is longer — a host with a short limit never
  ends the live run of a host that beats less often;
- without these tags (made by another tool or an older depthbench): unknown, and left alone.
"""
from __future__ import annotations

import dataclasses
import errno
import os
import socket
import time

import psutil

__all__ = ["HOST", "PID", "STARTED", "PID_NS", "BOOT_ID", "MACHINE_ID", "HEARTBEAT", "INTERVAL", "LIMIT", "Identity",
           "Verdict", "here", "start_token", "identity_tags", "judge", "DEFAULT_STALE_AFTER", "DEFAULT_HEARTBEAT",
           "BEATS_PER_LIMIT"]

HOST, PID, STARTED, PID_NS, HEARTBEAT = ("process.host", "process.pid", "process.started", "process.pid_ns",
                                         "process.heartbeat")
BOOT_ID, MACHINE_ID = "process.boot_id", "process.machine_id"
INTERVAL, LIMIT = "process.heartbeat_interval", "process.stale_after"  # the run's own settings, in seconds
DEFAULT_HEARTBEAT = 60.0  # seconds between two heartbeats (tracking.heartbeat_interval)
DEFAULT_STALE_AFTER = 900.0  # a run on another host with no heartbeat this long is gone (tracking.stale_after)
BEATS_PER_LIMIT = 3  # a run is never judged gone within this many of its own heartbeat intervals (config.rules too)
CLOCK_SLACK = 1.0  # seconds: two readings of one process' wall-clock start time may differ by btime's rounding
BOOT_ID_FILE = "/proc/sys/kernel/random/boot_id"  # new at every boot of a Linux kernel
MACHINE_ID_FILES = ("/etc/machine-id", "/var/lib/dbus/machine-id")  # systemd's, then D-Bus's older copy


def _first_line(*paths: str) -> str:
    for path in paths:
        try:
            with open(path) as f:
                return f.readline().strip()
        except OSError:
            continue
    return ""


def start_token(pid: int) -> str | None:
    """When process ``pid`` started, as a string two processes compare: on Linux its start in clock ticks after boot
    (``/proc/<pid>/stat`` field 22: exact, and immune to the wall clock being stepped), elsewhere psutil's wall-clock
    start time. None when it cannot be read (gone, or hidden from this process)."""
    found = _proc_stat(pid)
    if isinstance(found, tuple):
        return found[0]
    if found is not None:
        return None
    try:
        return f"time:{psutil.Process(pid).create_time():.2f}"
    except (psutil.Error, OSError):
        return None


def _proc_stat(pid: int) -> tuple[str, str] | OSError | None:
    """(start token, state letter) from ``/proc/<pid>/stat``; the error when it cannot be read; None without a Linux
    ``/proc`` (psutil is asked instead)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the command name, in parentheses, may hold spaces
        return f"ticks:{fields[19]}", fields[0]  # field 22 of the whole line is the 20th after the name; 3 the state
    except OSError as e:
        return e if os.path.isdir("/proc/self") else None
    except IndexError:
        return OSError(errno.EINVAL, "unexpected format")


def _pid_namespace(pid: int | str = "self") -> str:
    """The pid namespace (Linux): two containers may share a host name, but not a namespace's pids."""
    try:
        return os.readlink(f"/proc/{pid}/ns/pid")
    except OSError:
        return ""


@dataclasses.dataclass(frozen=True)
class Identity:
    host: str
    pid: int
    started: str
    pid_ns: str
    boot_id: str = ""  # "" where the system has none to read (not Linux)
    machine_id: str = ""


def here() -> Identity:
    """This process' identity."""
    return Identity(socket.gethostname(), os.getpid(), start_token(os.getpid()) or "", _pid_namespace(),
                    _first_line(BOOT_ID_FILE), _first_line(*MACHINE_ID_FILES))


def identity_tags(interval: float | None = None, stale_after: float | None = None,
                  now_ms: int | None = None) -> dict[str, str]:
    """The tags a run is created (or reopened) with: this process' identity, a first heartbeat, and the heartbeat
    ``interval`` and ``stale_after`` limit the run is judged by (None: not recorded; readers then use their own)."""
    me = here()
    tags = {HOST: me.host, PID: str(me.pid), STARTED: me.started, PID_NS: me.pid_ns, BOOT_ID: me.boot_id,
            MACHINE_ID: me.machine_id, HEARTBEAT: str(int(time.time() * 1000) if now_ms is None else now_ms)}
    tags.update({k: f"{float(v):g}" for k, v in ((INTERVAL, interval), (LIMIT, stale_after)) if v})
    return tags


@dataclasses.dataclass(frozen=True)
class Verdict:
    state: str  # "alive", "gone" or "unknown"
    reason: str  # one sentence: why
    last_seen_ms: int  # the last heartbeat (or the run's start): the end time a gone run is given


def _exists(pid: int) -> bool | None:
    """Whether the kernel knows ``pid`` (signal 0 sends nothing, and ``hidepid`` does not hide pids from it); None
    when it does not say."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    except OSError:
        return None
    return True


def _alive_here(pid: int, started: str) -> tuple[str, str]:
    """("alive", ""), ("gone", why) or ("unknown", why) for a pid of this host's pid namespace."""
    found = _proc_stat(pid)
    if found is None:  # no Linux /proc: psutil
        try:
            proc = psutil.Process(pid)
            token, zombie = f"time:{proc.create_time():.2f}", proc.status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return "gone", "no longer exists"
        except (psutil.Error, OSError) as e:
            return "unknown", f"cannot be looked at here ({type(e).__name__})"
    elif isinstance(found, OSError):
        exists = _exists(pid)
        if exists is False:
            return "gone", "no longer exists"
        what = "is hidden from this user (/proc hidepid)" if isinstance(found, FileNotFoundError) else \
            f"cannot be read here ({type(found).__name__}: {found.strerror or found})"
        return "unknown", f"exists, but its /proc entry {what}" if exists else f"/proc entry {what}"
    else:
        token, zombie = found[0], found[1] in ("Z", "X")
    if zombie:
        return "gone", "has exited (a zombie its parent has not reaped)"
    if token == started:
        return "alive", ""
    if token.startswith("time:") and started.startswith("time:") and \
            abs(float(token[5:]) - float(started[5:])) <= CLOCK_SLACK:
        return "alive", ""
    return "gone", f"is another process now (its pid was reused: started {token}, the run's process {started})"


def _limit(tags: dict[str, str], stale_after: float) -> tuple[float, str]:
    """The seconds a run may go without a heartbeat, and where that number comes from: the longest of its own
    ``tracking.stale_after``, ``BEATS_PER_LIMIT`` of its own heartbeats, and the reader's ``stale_after``."""
    def seconds(key: str) -> float:
        try:
            value = float(tags.get(key) or 0)
        except ValueError:
            return 0.0
        return value if value > 0 and value != float("inf") else 0.0

    beat = seconds(INTERVAL)
    found = [(seconds(LIMIT), "the run's own tracking.stale_after"),
             (BEATS_PER_LIMIT * beat, f"{BEATS_PER_LIMIT} of the run's {beat:g} s heartbeats"),
             (float(stale_after), "tracking.stale_after here")]
    return max(found, key=lambda f: f[0])


def _same_host(tags: dict[str, str], me: Identity) -> str | None:
    """None when the run's process runs on this host, in this pid namespace; else where it runs, in words."""
    host = tags[HOST]
    if host != me.host:
        return host
    if tags.get(BOOT_ID) != me.boot_id or tags.get(MACHINE_ID) != me.machine_id:
        return f"{host} (another machine or boot of that name: its boot or machine id differs, or is not recorded)"
    if tags.get(PID_NS, "") != me.pid_ns:
        return f"{host} (another pid namespace: a container)"
    return None


def judge(tags: dict[str, str], start_ms: int, stale_after: float, me: Identity | None = None,
          now_ms: int | None = None) -> Verdict:
    """Whether the process of a RUNNING run with ``tags`` (started at ``start_ms``) still lives, seen from ``me``;
    ``stale_after`` is the reader's limit, which never shortens the run's own."""
    me = me or here()
    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    try:
        last = max(int(tags.get(HEARTBEAT) or 0), int(start_ms or 0))
        pid = int(tags[PID])
        host = tags[HOST]
    except (KeyError, ValueError):
        return Verdict("unknown", "no process tags (not made by this depthbench): left alone", int(start_ms or 0))
    if pid <= 0:  # os.kill(0 or -n, ...) would mean a process group
        return Verdict("unknown", f"process tag {PID}={pid} is no process id: left alone", last)
    where = _same_host(tags, me)
    why = ""
    if where is None:
        state, why = _alive_here(pid, tags.get(STARTED, ""))
        if state == "alive":
            return Verdict("alive", f"process {pid} on {host} is running", last)
        if state == "gone":
            return Verdict("gone", f"its process {pid} on {host} {why}", last)
        where, why = host, f"; its process here {why}, so its heartbeat decides"
    age = (now_ms - last) / 1000
    limit, source = _limit(tags, stale_after)
    if age > limit:
        return Verdict("gone", f"no heartbeat from process {pid} on {where} for {age:.0f} s (the limit is "
                               f"{limit:.0f} s: {source}){why}", last)
    return Verdict("alive", f"process {pid} on {where} beat {age:.0f} s ago{why}", last)
