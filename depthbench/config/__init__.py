"""The project's config composed outside a Hydra app (what tests and benchmarks build their runs from), the resolvers
the YAML groups use, and ``checked``: a composed config checked once and converted once into the typed record every
job runs on (``converted``: the conversion alone, for a sweep's own config)."""
from __future__ import annotations

import os
from contextlib import contextmanager

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import depthbench.config.schema  # noqa: F401  registers the groups' schemas before Hydra composes
from depthbench.config_roots import CONF_DIR, SWEEPS_DIR
from depthbench.config.variables import env
from depthbench.metric_names import direction
from depthbench.config.rules import check
from depthbench.schedule import phase_end
from depthbench.config.schema import Config

__all__ = ["CONF_DIR", "SWEEPS_DIR", "compose_config", "threads_per_job", "checked", "converted", "hydra_node_set"]


def threads_per_job(n_jobs) -> int:
    """Torch threads for each of ``n_jobs`` jobs that run at once on this machine: its cores split evenly, at least 1.

    ``n_jobs`` as joblib reads it: -1 is one job per core, -2 all cores but one, null (the launcher's own
    default) is -1. Cores are those this process may run on (a cgroup or ``taskset`` limits them).
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    jobs = int(n_jobs if n_jobs is not None else -1)
    jobs = jobs if jobs > 0 else max(1, cores + 1 + jobs)
    return max(1, cores // jobs)


# `${depthbench.threads_per_job:N}` in a launcher profile (sweeps/launcher/joblib.yaml). A resolver rather than
# the runner reading hydra.launcher itself: the split is visible where the launcher is chosen, `--cfg job` shows
# it, each run's logged params show the number it got, and `trainer.threads=K` on the command line replaces it.
OmegaConf.register_new_resolver("depthbench.threads_per_job", threads_per_job, replace=True)

# `${depthbench.phase_end:budget,start,share,later}` in conf/schedule/searched.yaml: phases that stay contiguous
# when a search moves their shares (the resolved phases are what the rules check and each run logs).
OmegaConf.register_new_resolver("depthbench.phase_end", phase_end, replace=True)

# `${depthbench.direction:${search.metric}}` in a search study: Optuna maximises delta* and minimises the rest, as
# report.register_metric ranks them (one rule: depthbench.metric_names.higher_is_better).
OmegaConf.register_new_resolver("depthbench.direction", direction, replace=True)


# `${depthbench.env:MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL,10}` in conf/tracking: MLflow's own variables as defaults
# of typed keys, refused in one paragraph when they hold a wrong type (oc.env hands the field any text, and a wrong one
# became OmegaConf's validation error).
OmegaConf.register_new_resolver("depthbench.env", env, replace=True)


def compose_config(overrides=(), return_hydra_config: bool = False) -> DictConfig:
    """``conf/config.yaml`` with ``overrides`` applied, as ``python -m depthbench <overrides>`` composes it."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("config", overrides=list(overrides), return_hydra_config=return_hydra_config)
    finally:
        GlobalHydra.instance().clear()


def checked(cfg: DictConfig) -> Config:
    """``cfg`` checked (``rules.check``: every bad value refused with its sentence, before any store or run opens) and
    converted, once, into the schema's dataclasses (``OmegaConf.to_object``): a ``schema.Config`` whose groups the
    runner, the engine and the evaluator read as they are. ``model.net``, ``loss.fn``, ``data.source`` and
    ``trainer.optimizer`` stay dicts of a ``_target_`` and its keyword arguments, which ``instantiate`` builds."""
    check(cfg)
    return converted(cfg)


def converted(cfg: DictConfig) -> Config:
    """``cfg`` converted into the schema's dataclasses, not checked: ``checked``'s conversion, and a sweep's own config
    in its launching process (the sweep callback; each job is checked as it will run, ``sweep.jobs.check_jobs``).
    Hydra's node (``hydra``), which a sweep's config carries and the schema does not type, stays out."""
    if "hydra" not in cfg:
        return OmegaConf.to_object(cfg)
    with hydra_node_set(cfg):  # a launcher's keys read it (joblib's trainer.threads: ${hydra:launcher.n_jobs})
        return Config(**OmegaConf.to_object(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])))


@contextmanager
def hydra_node_set(cfg: DictConfig):
    """``cfg``'s ``hydra`` node as Hydra's current one inside (what a launcher sets before each job, so that
    ``${hydra:...}`` resolves: outside a job, in the sweep's launching process, none is set); the one before after.
    ``cfg`` itself is left as it was (Hydra makes the node it is given read-only)."""
    current, before = HydraConfig.instance(), HydraConfig.instance().cfg
    current.set_config(cfg.copy())
    try:
        yield
    finally:
        current.cfg = before
