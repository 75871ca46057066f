"""Who runs a run, and whether that process still lives: the liveness rules behind ``depthbench.tracking.stale``.

Every run (a job's and a sweep's parent) carries its process' identity as tags — host, pid, the process' start
time and its pid namespace — and a heartbeat tag its process rewrites every ``tracking.heartbeat_interval``
seconds. A RUNNING run is judged here from those tags alone (no MLflow call):

- on this host (same host name and pid namespace): alive while its pid exists, is not a zombie and started when
  the run's process did (a pid is reused once its process is gone, so the pid alone proves nothing);
- elsewhere: alive while its last heartbeat is younger than ``stale_after`` seconds (``tracking.stale_after``);
- without these tags (made by another tool or an older depthbench): unknown, and left alone.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import time

import psutil

__all__ = ["HOST", "PID", "STARTED", "PID_NS", "HEARTBEAT", "Identity", "Verdict", "here", "start_token",
           "identity_tags", "judge", "DEFAULT_STALE_AFTER", "DEFAULT_HEARTBEAT"]

HOST, PID, STARTED, PID_NS, HEARTBEAT = ("process.host", "process.pid", "process.started", "process.pid_ns",
                                         "process.heartbeat")
DEFAULT_HEARTBEAT = 60.0  # seconds between two heartbeats (tracking.heartbeat_interval)
DEFAULT_STALE_AFTER = 900.0  # a run on another host with no heartbeat this long is gone (tracking.stale_after)
CLOCK_SLACK = 1.0  # seconds: two readings of one process' wall-clock start time may differ by btime's rounding


def start_token(pid: int) -> str | None:
    """When process ``pid`` started, as a string two processes compare: on Linux its start in clock ticks after boot
    (``/proc/<pid>/stat`` field 22: exact, and immune to the wall clock being stepped), elsewhere psutil's wall-clock
    start time. None when no such process exists."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the command name, in parentheses, may hold spaces
        return f"ticks:{fields[19]}"  # field 22 of the whole line is the 20th after the name
    except FileNotFoundError:
        if os.path.isdir("/proc/self"):
            return None  # Linux, and the process is gone
    except (OSError, IndexError):
        pass
    try:
        return f"time:{psutil.Process(pid).create_time():.2f}"
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None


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


def here() -> Identity:
    """This process' identity."""
    return Identity(socket.gethostname(), os.getpid(), start_token(os.getpid()) or "", _pid_namespace())


def identity_tags(now_ms: int | None = None) -> dict[str, str]:
    """The tags a run is created (or reopened) with: this process' identity and a first heartbeat."""
    me = here()
    return {HOST: me.host, PID: str(me.pid), STARTED: me.started, PID_NS: me.pid_ns,
            HEARTBEAT: str(int(time.time() * 1000) if now_ms is None else now_ms)}


@dataclasses.dataclass(frozen=True)
class Verdict:
    state: str  # "alive", "gone" or "unknown"
    reason: str  # one sentence: why
    last_seen_ms: int  # the last heartbeat (or the run's start): the end time a gone run is given


def _alive_here(pid: int, started: str) -> str | None:
    """None while ``pid`` is the run's own process; else why it is not."""
    token = start_token(pid)
    if token is None:
        return "no longer exists"
    try:
        if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
            return "has exited (a zombie its parent has not reaped)"
    except psutil.NoSuchProcess:
        return "no longer exists"
    if token == started:
        return None
    if token.startswith("time:") and started.startswith("time:") and \
            abs(float(token[5:]) - float(started[5:])) <= CLOCK_SLACK:
        return None
    return f"is another process now (its pid was reused: started {token}, the run's process {started})"


def judge(tags: dict[str, str], start_ms: int, stale_after: float, me: Identity | None = None,
          now_ms: int | None = None) -> Verdict:
    """Whether the process of a RUNNING run with ``tags`` (started at ``start_ms``) still lives, seen from ``me``."""
    me = me or here()
    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    try:
        last = max(int(tags.get(HEARTBEAT) or 0), int(start_ms or 0))
        pid = int(tags[PID])
        host = tags[HOST]
    except (KeyError, ValueError):
        return Verdict("unknown", "no process tags (not made by this depthbench): left alone", int(start_ms or 0))
    age = (now_ms - last) / 1000
    if host == me.host and tags.get(PID_NS, "") == me.pid_ns:
        why = _alive_here(pid, tags.get(STARTED, ""))
        if why is None:
            return Verdict("alive", f"process {pid} on {host} is running", last)
        return Verdict("gone", f"its process {pid} on {host} {why}", last)
    where = host if host != me.host else f"{host} (another pid namespace: a container)"
    if age > stale_after:
        return Verdict("gone", f"no heartbeat from process {pid} on {where} for {age:.0f} s (the limit is "
                               f"{stale_after:.0f} s: tracking.stale_after)", last)
    return Verdict("alive", f"process {pid} on {where} beat {age:.0f} s ago", last)
