"""SLURM (through submitit): whether a job is a requeued one, its warning signal, and whether the cluster answers.

A job SLURM stops early is warned first: submitit asks sbatch for ``--signal=USR2@signal_delay_s`` before
the time limit, and a requeue or a preemption sends SIGTERM (then SIGKILL after ``KillWait``). The runner
checkpoints at the next step boundary on either, and on USR2 hands over to submitit's own handler, which
requeues the job (``scontrol requeue``) and resubmits the same Hydra job. The requeued job is the same SLURM
job again and continues its checkpoint in the same MLflow run, as ``resume=true`` would.

A job knows it is a requeued one when ``SLURM_RESTART_COUNT`` > 0 (set by slurmd on every restart: a requeue
by submitit, by ``scontrol requeue`` or by preemption alike) AND the checkpoint was written under its own
``SLURM_JOB_ID`` (stamped in the checkpoint). The count alone is not enough: slurmd sets it only when it is
> 0, so a fresh job inherits it from a submitting shell that is itself a requeued job. submitit's own marker
(the timeout countdown in its pickle) changes only on time limits, not on a requeue from outside.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess

from depthbench.errors import DepthbenchError

__all__ = ["preempt_signal", "restart_count", "job_id", "job_stamp", "wrote", "job_tags", "check_launcher"]

SINFO_TIMEOUT_S = 15  # a controller that does not answer in this long is not reachable for a sweep either


def preempt_signal() -> signal.Signals:
    """The signal submitit treats as "time limit or preemption ahead" (its ``SUBMITIT_PREEMPT_SIGNAL``, USR2)."""
    return getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"), signal.SIGUSR2)


def restart_count() -> int:
    """How many times SLURM has requeued this job (0 outside SLURM and on a job's first run)."""
    try:
        return int(os.environ.get("SLURM_RESTART_COUNT", 0))
    except ValueError:
        return 0


def job_id() -> str | None:
    return os.environ.get("SLURM_JOB_ID")


def job_stamp() -> dict[str, str]:
    """What a checkpoint records of the SLURM job that wrote it (nothing outside SLURM)."""
    return {"slurm_job_id": job_id()} if job_id() else {}


def wrote(checkpoint: dict) -> bool:
    """Whether this is a requeued SLURM job and the checkpoint is its own, from before the requeue."""
    return restart_count() > 0 and job_id() is not None and checkpoint.get("slurm_job_id") == job_id()


def job_tags() -> dict[str, str]:
    """The SLURM job a run ran as (an array task has its own id), for ``scontrol``/``sacct`` later."""
    return {"slurm_job_id": job_id(), "slurm_restarts": str(restart_count())} if job_id() else {}


def check_launcher(config) -> None:
    """Before a sweep creates anything: with ``hydra/launcher=submitit_slurm``, sbatch must exist, the controller
    must answer ``sinfo`` and accept the jobs' resources (``sbatch --test-only``), or the sweep stops with one
    paragraph naming what is wrong (a refused submission would otherwise leave an empty FAILED parent run)."""
    if not str(config.hydra.launcher.get("_target_", "")).endswith("SlurmLauncher"):
        return
    fix = ("run the sweep where SLURM's commands work (a cluster's login node), with SLURM_CONF pointing at the "
           "cluster's slurm.conf if it is not in /etc/slurm; or drop launcher=slurm to run the jobs on this machine "
           "(launcher=joblib for parallel ones)")
    missing = [tool for tool in ("sbatch", "sinfo", "scontrol") if shutil.which(tool) is None]
    if missing:
        raise DepthbenchError(f"launcher=slurm (hydra/launcher=submitit_slurm) submits the sweep's jobs with sbatch, "
                              f"but {', '.join(missing)} is not on PATH, so nothing was started and no run was "
                              f"created: {fix}.")
    cmd = ["sinfo", "--noheader", "--format=%P %a"]
    where = f"SLURM_CONF={os.environ['SLURM_CONF']}" if os.environ.get("SLURM_CONF") else "the default slurm.conf"
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=SINFO_TIMEOUT_S)
        answer, said = done.returncode == 0, (done.stderr.strip().splitlines() or [""])[-1]
    except subprocess.TimeoutExpired:
        answer, said = False, f"no answer in {SINFO_TIMEOUT_S} s"
    if not answer:
        raise DepthbenchError(f"launcher=slurm: the SLURM controller of {where} does not answer ({' '.join(cmd)}: "
                              f"{said}), so nothing was started and no run was created: check that slurmctld is up "
                              f"(`scontrol ping`), or {fix}.")
    if said := _refused(config.hydra.launcher):
        raise DepthbenchError(f"launcher=slurm: SLURM would refuse the sweep's jobs ({said}), so nothing was started "
                              f"and no run was created: fix the resources the jobs ask for (hydra.launcher.partition, "
                              f"mem_gb, timeout_min, cpus_per_task via trainer.threads, gpus_per_node; `sinfo -N -l` "
                              f"lists what the nodes have).")


def _refused(launcher) -> str | None:
    """``sbatch --test-only`` with the main resources submitit will ask for: SLURM's reason, or None if it accepts."""
    flags = {"partition": launcher.get("partition"), "cpus-per-task": launcher.get("cpus_per_task"),
             "mem": f"{launcher.mem_gb}G" if launcher.get("mem_gb") else None, "time": launcher.get("timeout_min"),
             "nodes": launcher.get("nodes"), "ntasks-per-node": launcher.get("tasks_per_node"),
             "gpus-per-node": launcher.get("gpus_per_node"), "account": launcher.get("account"),
             "qos": launcher.get("qos"), "constraint": launcher.get("constraint")}
    cmd = ["sbatch", "--test-only", *(f"--{k}={v}" for k, v in flags.items() if v is not None), "--wrap=true"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=SINFO_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"sbatch --test-only: no answer in {SINFO_TIMEOUT_S} s"
    lines = [line.removeprefix("sbatch: error: ") for line in done.stderr.strip().splitlines()]
    return "; ".join(lines) if done.returncode else None
