"""A sweep's jobs: each job's overrides as Hydra's basic sweeper expands them, each composed and checked before any
starts (a sweep with one bad job starts nothing), and the digest that names a rerun of the same sweep."""
from __future__ import annotations

import hashlib
import json
import logging

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig

from depthbench.config import hydra_node_set, rules
from depthbench.errors import DepthbenchError
from depthbench.search.space import check_sweep

__all__ = ["job_overrides", "is_basic", "sweep_digest", "check_jobs", "job_lost", "lost_jobs"]

log = logging.getLogger("depthbench.sweep")
_LOST: list[str] = []  # this process' sweep: jobs that left no run to list (launcher=joblib: a worker that died first)


def job_lost(line: str) -> None:
    """Records a job that ended without a run (its worker died before the run opened): the sweep fails listing it."""
    _LOST.append(line)


def lost_jobs() -> list[str]:
    """The jobs recorded by ``job_lost`` since the last call (a sweep's end takes them)."""
    found = list(_LOST)
    _LOST.clear()
    return found


def job_overrides(config: DictConfig) -> list[list[str]]:
    """Each job's overrides, as Hydra's BasicSweeper expands them: ``hydra.sweeper.params`` then the command line."""
    params = [f"{k}={v}" for k, v in (config.hydra.sweeper.get("params") or {}).items()]
    parser = OverridesParser.create(config_loader=GlobalHydra.instance().config_loader())
    overrides = parser.parse_overrides([*params, *config.hydra.overrides.task])
    return [job for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]


def is_basic(config: DictConfig) -> bool:
    return str(config.hydra.sweeper.get("_target_", "")).endswith("BasicSweeper")


def sweep_digest(config: DictConfig, experiment: str) -> str:
    """12 hex digits of the sweep's command line without ``resume=``: a rerun of a killed sweep has the same, so its
    parent names the killed parent's replacement (``stale.replaced_by``)."""
    kept = sorted(o for o in config.hydra.overrides.task if not o.lstrip("+~").startswith("resume="))
    return hashlib.sha256(json.dumps([experiment, kept]).encode()).hexdigest()[:12]


def check_jobs(config: DictConfig, jobs: list[list[str]] | None = None) -> list[tuple[list[str], DictConfig]] | None:
    """Composes every job's config as the launcher will and checks it (``rules.check``); raises one
    DepthbenchError naming each bad job, so that a sweep with one starts nothing. Returns each job's overrides and
    composed config (what the estimate reads: each job is composed once here). A search's jobs are not known
    before it runs: without ``jobs`` given, each is checked as it starts, and None is returned."""
    if jobs is None and not is_basic(config):
        log.info("sweeper %s: each trial's values are checked as it starts", config.hydra.sweeper._target_)
        check_sweep(config)
        return None
    loader, jobs, bad, composed = GlobalHydra.instance().config_loader(), jobs or job_overrides(config), [], []
    for i, overrides in enumerate(jobs):
        try:
            job = loader.load_sweep_config(config, list(overrides))
            composed.append((list(overrides), job))
            with hydra_node_set(job):  # as a launcher does before each job: ${hydra:...} reads the job's own
                found = rules.problems(job)
        except HydraException as e:  # a wrong type or an unknown key: Hydra's own message, which names it
            found = [" ".join(f"{e}: {e.__cause__ or ''}".split())]
        if found:
            bad.append(f"job {i} ({' '.join(overrides)}): {' '.join(found)}")
    if bad:
        raise DepthbenchError(f"{len(bad)} of the sweep's {len(jobs)} jobs cannot run, so none was started and no "
                              f"run was created; fix or drop these jobs:\n" + "\n".join(bad))
    return composed
