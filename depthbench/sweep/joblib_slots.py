"""``launcher=joblib`` that outlives a dead worker: each job slot has a loky worker process of its own
(``hydra_plugins/depthbench_joblib`` is the class Hydra instantiates; ``launch`` is what it does).

hydra-joblib-launcher 1.2.0 hands every job to one ``joblib.Parallel`` call on loky's shared pool. When the OS (an
out-of-memory kill) or a ``kill -9`` ends one worker, loky marks that pool broken and kills every other worker with it:
``Parallel`` raises ``TerminatedWorkerError``, the jobs in flight die with their runs left RUNNING, the queued ones
never run, and Hydra skips ``on_multirun_end``. Here each of the ``n_jobs`` slots runs its jobs one after another in a
one-worker loky pool of its own (the same worker processes, started the same way, as joblib's; each reused for the
next job of its slot and kept for a search's next batch), so a death breaks one slot only: that job's run is ended
KILLED at once with why (``tracking.stale.end_runs_of``), a fresh worker takes the slot's next job, the other jobs run
to their end, and the sweep callback lists the killed job and exits non-zero. Of the plugin's keys only ``n_jobs`` is
read (``-1``: one job per core, as joblib reads it); the others tune ``Parallel`` and have nothing to act on here.
"""
from __future__ import annotations

import logging
import os
from collections import deque
from pathlib import Path
from typing import Sequence

from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, run_job, setup_globals
from hydra.types import HydraContext, TaskFunction
from joblib import cpu_count, effective_n_jobs
from joblib.externals.loky import FIRST_COMPLETED, BrokenProcessPool, ProcessPoolExecutor, wait
from joblib.parallel import ParallelBackendBase
from omegaconf import DictConfig, open_dict

from depthbench.sweep.jobs import job_lost

__all__ = ["launch", "execute_job"]

log = logging.getLogger("depthbench.sweep")
MAX_UNANSWERED = 3  # fresh workers in a row that die before running anything: the sweep stops (none would start)


def execute_job(num: int, overrides: Sequence[str], hydra_context: HydraContext, config: DictConfig,
                task_function: TaskFunction, singleton_state: dict) -> JobReturn:
    """One job, in a worker process: what hydra-joblib-launcher 1.2.0's ``execute_job`` does there (Hydra's state,
    the job's config, its id and number, then Hydra's ``run_job``)."""
    setup_globals()
    Singleton.set_state(singleton_state)
    sweep_config = hydra_context.config_loader.load_sweep_config(config, list(overrides))
    with open_dict(sweep_config):
        sweep_config.hydra.job.id = f"{sweep_config.hydra.job.name}_{num}"
        sweep_config.hydra.job.num = num
    HydraConfig.instance().set_config(sweep_config)
    return run_job(hydra_context=hydra_context, config=sweep_config, task_function=task_function,
                   job_dir_key="hydra.sweep.dir", job_subdir_key="hydra.sweep.subdir")


def launch(launcher, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
    """Runs the jobs of ``launcher`` (``hydra_plugins.depthbench_joblib.joblib_launcher.JoblibLauncher``) ``n_jobs`` at
    a time; returns their ``JobReturn`` in order. A job whose worker died returns ``None`` (as a failed job does,
    ``hydra_job.run_job``): its run says what happened."""
    setup_globals()
    config = launcher.config
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    sweep_dir = Path(str(config.hydra.sweep.dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    n_jobs = max(1, effective_n_jobs(launcher.joblib.get("n_jobs", -1)))
    slots = min(n_jobs, len(job_overrides))
    log.info("joblib: %d jobs on %d worker processes (one a slot), sweep output dir: %s", len(job_overrides), slots,
             sweep_dir)
    for idx, overrides in enumerate(job_overrides):
        log.info("\t#%d : %s", initial_job_idx + idx, " ".join(filter_overrides(overrides)))
    # what joblib's loky backend gives its workers: native thread pools sized to their share of the cores
    env = {var: os.environ.get(var, str(max(cpu_count() // n_jobs, 1)))
           for var in ParallelBackendBase.MAX_NUM_THREADS_VARS}
    state = Singleton.get_state()
    queued = deque(enumerate(job_overrides))
    results: list[JobReturn | None] = [None] * len(job_overrides)
    pools = launcher.pools  # a search's next batch finds its workers started (joblib's loky reuses them too)
    pools += [ProcessPoolExecutor(max_workers=1, env=env) for _ in range(slots - len(pools))]
    idle = pools[:slots]
    unanswered = 0  # workers in a row that died before they said their pid
    running: dict = {}  # future -> (job index, overrides, its slot's pool, its worker's pid)
    try:
        while queued or running:
            # which process runs each job (the run it opens records that pid); asked of the idle slots at once, so
            # that their workers start side by side
            probes = [(pool, pool.submit(os.getpid)) for pool in idle[: len(queued)]]
            del idle[: len(probes)]
            for pool, probe in probes:
                try:
                    pid = probe.result()
                except BrokenProcessPool:  # killed before its job (or between two): the slot gets a fresh one
                    unanswered += 1
                    if unanswered > MAX_UNANSWERED:  # workers that cannot even start: no fresh one will do better
                        raise
                    idle.append(_replace(pools, pool, env))
                    continue
                unanswered = 0
                idx, overrides = queued.popleft()
                future = pool.submit(execute_job, initial_job_idx + idx, overrides, launcher.hydra_context, config,
                                     launcher.task_function, state)
                running[future] = (idx, overrides, pool, pid)
            if not running:
                continue
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in done:
                idx, overrides, pool, pid = running.pop(future)
                try:
                    results[idx] = future.result()
                except BrokenProcessPool as e:  # its worker died: this slot's pool only
                    results[idx] = _died(config, initial_job_idx + idx, overrides, pid, e)
                    pool = _replace(pools, pool, env)
                idle.append(pool)
    except BaseException:  # an interrupted sweep (Ctrl-C) leaves no worker behind
        for pool in pools:
            pool.shutdown(wait=False, kill_workers=True)
        pools.clear()
        raise
    return results


def _replace(pools: list, broken, env: dict):
    """A fresh one-worker pool in the place of ``broken``, whose worker died (its shutdown frees its queues)."""
    broken.shutdown(wait=True)
    pools[pools.index(broken)] = fresh = ProcessPoolExecutor(max_workers=1, env=env)
    return fresh


def _died(config: DictConfig, num: int, overrides: Sequence[str], pid: int, error: BaseException) -> JobReturn:
    """The job whose worker ``pid`` died: its run ended KILLED with why, or the sweep told that it left none."""
    from depthbench import tracking
    from depthbench.config import converted
    from depthbench.tracking import stale

    codes = [line.strip() for line in str(error).splitlines() if "exit code" in line]  # loky's: {SIGKILL(-9)}
    why = f"its joblib worker died while it ran job #{num}" + (f" ({codes[0]})" if codes else "")
    command = " ".join(filter_overrides(overrides))
    parent = os.environ.get(tracking.PARENT_ENV)  # the sweep callback's parent run
    try:
        ended = stale.end_runs_of(tracking.resolve_uri(converted(config).tracking), parent, pid, why) if parent else []
        lost = None if ended else f"job #{num} ({command}): {why}, before its run opened"
    except tracking.STORE_ERRORS as e:  # the next review ends its run, if it opened one (its pid is gone)
        ended, lost = [], f"job #{num} ({command}): {why}; its run was not ended ({type(e).__name__}: {str(e)[:200]})"
    for run, verdict in ended:
        log.error("job #%d (%s): run %s (%s) ended KILLED: %s", num, command, run.info.run_name, run.info.run_id,
                  verdict.reason)
    if lost is not None:  # the sweep lists it at its end and fails
        log.error("%s", lost)
        job_lost(lost)
    died = JobReturn(overrides=list(overrides), status=JobStatus.COMPLETED)
    died.return_value = None  # what a failed job returns (hydra_job.run_job): its run, or the list above, says why
    return died
