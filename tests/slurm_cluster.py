"""A real one-node SLURM for tests: munged, slurmctld and slurmd of Debian's slurm-wlm, all on 127.0.0.1.

Everything lives in one temp dir (slurm.conf, munge key and socket, state, spool, logs); the client tools
(sbatch, squeue, scontrol, and submitit through them) find it by ``SLURM_CONF``, which the session fixture
sets for its whole duration. The daemons run in the foreground in their own process groups and are killed
by group at the end, even when a test fails. Missing binaries skip on a developer machine and fail in CI.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "sinfo", "squeue", "scontrol", "scancel", "srun")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _binary(name: str) -> str | None:
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin")


def missing_binaries() -> list[str]:
    return [b for b in (*DAEMONS, *CLIENTS) if _binary(b) is None]


def skip_or_fail(reason: str):
    """A missing engine hides a check: skip on a developer machine, fail in CI (which installs it)."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI installs slurm-wlm and munge: see .ci/run)")
    pytest.skip(reason)


class SlurmCluster:
    """One node named after this host, ``CPUs=nproc``, one default partition ``debug``; ``env`` points clients at it."""

    def __init__(self, root: Path) -> None:
        self.root, self.procs = root, []
        self.node = socket.gethostname().split(".")[0]
        self.conf = root / "slurm.conf"
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}

    def write_conf(self) -> None:
        r = self.root
        for d in ("state", "spool", "log", "munge"):
            (r / d).mkdir(parents=True, exist_ok=True)
        mem_mb = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20 * 0.8)
        # cred_expire: a requeued job waits this long before it may start again (SLURM's default, 120 s, would
        # make every requeue test wait two minutes); KillWait: SIGTERM to SIGKILL, the time to checkpoint
        self.conf.write_text(f"""\
ClusterName=depthbench-test
SlurmctldHost=localhost(127.0.0.1)
SlurmUser=root
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
AuthType=auth/munge
AuthInfo=socket={r / 'munge' / 'munge.socket'},cred_expire=10
CredType=cred/munge
StateSaveLocation={r / 'state'}
SlurmdSpoolDir={r / 'spool'}
SlurmctldPidFile={r / 'slurmctld.pid'}
SlurmdPidFile={r / 'slurmd.pid'}
SlurmctldLogFile={r / 'log' / 'slurmctld.log'}
SlurmdLogFile={r / 'log' / 'slurmd.log'}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
JobRequeue=1
KillWait=30
MinJobAge=300
SchedulerParameters=sched_interval=1
SlurmdTimeout=60
NodeName={self.node} NodeAddr=127.0.0.1 NodeHostname={self.node} CPUs={os.cpu_count()} RealMemory={mem_mb} State=UNKNOWN
PartitionName=debug Nodes={self.node} Default=YES MaxTime=INFINITE State=UP
""")

    def _spawn(self, name: str, *args: str) -> None:
        log = open(self.root / "log" / f"{name}.out", "ab")
        self.procs.append(subprocess.Popen([_binary(name), *args], env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL, start_new_session=True))

    def _wait(self, ok, what: str, timeout: float = 60) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            dead = [p.args[0] for p in self.procs if p.poll() is not None]
            if dead:
                raise RuntimeError(f"{', '.join(dead)} exited while waiting for {what}: see {self.root / 'log'}")
            if ok():
                return
            time.sleep(0.2)
        raise RuntimeError(f"timed out waiting for {what}: see {self.root / 'log'}")

    def sh(self, *cmd: str, check: bool = True, timeout: float = 30) -> str:
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and done.returncode:
            raise RuntimeError(f"{' '.join(cmd)}: {done.returncode} {done.stderr.strip()}")
        return done.stdout

    def start(self) -> "SlurmCluster":
        self.write_conf()
        m = self.root / "munge"
        key = m / "munge.key"
        key.write_bytes(os.urandom(1024))
        key.chmod(0o400)
        m.chmod(0o700)
        self._spawn("munged", "--foreground", "--force", f"--socket={m / 'munge.socket'}", f"--key-file={key}",
                    f"--pid-file={m / 'munged.pid'}", f"--seed-file={m / 'munged.seed'}",
                    f"--log-file={m / 'munged.log'}")
        self._wait(lambda: (m / "munge.socket").exists(), "munged's socket")
        self._spawn("slurmctld", "-D", "-i", "-f", str(self.conf))
        self._spawn("slurmd", "-D", "-f", str(self.conf), "-N", self.node)

        def idle() -> bool:
            out = subprocess.run(["sinfo", "-h", "-N", "-o", "%T"], env=self.env, capture_output=True, text=True)
            return out.returncode == 0 and out.stdout.strip() == "idle"

        self._wait(idle, f"node {self.node} idle in sinfo")
        return self

    def _strays(self) -> list[int]:
        """Processes that run with this cluster's SLURM_CONF: slurmstepd and the job steps it forked (they leave
        slurmd's process group) and whatever the tests started against it; never this process."""
        mark, pids = f"SLURM_CONF={self.conf}".encode(), []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != os.getpid():
                try:
                    if mark in (d / "environ").read_bytes().split(b"\0"):
                        pids.append(int(d.name))
                except OSError:  # gone, or not ours to read
                    pass
        return pids

    def stop(self) -> None:
        """Jobs killed first (slurmstepd outlives slurmd), then the daemons by process group, then any stray."""
        try:
            if jobs := self.sh("squeue", "--noheader", "--format=%A", check=False, timeout=10).split():
                self.sh("scancel", "--signal=KILL", "--full", *jobs, check=False, timeout=10)
                self._wait(lambda: not self.sh("squeue", "--noheader", check=False, timeout=10).strip(),
                           "the jobs to end", timeout=20)
        except (RuntimeError, subprocess.TimeoutExpired):
            pass  # the strays below are killed anyway
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            p.wait()
        self.procs.clear()
        for pid in self._strays():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(scope="session")
def slurm_cluster():
    """A running one-node SLURM for the session; ``SLURM_CONF`` points this process (and its children) at it."""
    if missing := missing_binaries():
        skip_or_fail(f"SLURM/munge binaries not found: {', '.join(missing)} (apt-get install slurm-wlm munge)")
    root = Path(tempfile.mkdtemp(prefix="depthbench-slurm-"))
    cluster = SlurmCluster(root)
    saved = os.environ.get("SLURM_CONF")
    try:
        cluster.start()
        os.environ["SLURM_CONF"] = str(cluster.conf)
        yield cluster
    finally:
        cluster.stop()
        if saved is None:
            os.environ.pop("SLURM_CONF", None)
        else:
            os.environ["SLURM_CONF"] = saved
        shutil.rmtree(root, ignore_errors=True)
