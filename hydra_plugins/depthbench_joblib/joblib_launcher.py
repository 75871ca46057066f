"""launcher=joblib (sweeps/launcher/joblib.yaml): the class Hydra must find under ``hydra_plugins`` (it instantiates
launchers from that package only). Everything it does is ``depthbench.sweep.joblib_slots.launch``'s; this module
imports nothing heavy, as Hydra imports it at each start."""
from __future__ import annotations

from typing import Any, Sequence

from hydra.core.utils import JobReturn
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig


class JoblibLauncher(Launcher):
    def __init__(self, **joblib: Any) -> None:
        self.joblib = joblib  # hydra-joblib-launcher's keys (hydra/launcher=joblib): n_jobs is the one read
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None
        self.pools: list = []  # each job slot's one-worker pool, kept for the next batch (as joblib keeps its workers)

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.task_function, self.hydra_context = config, task_function, hydra_context

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from depthbench.sweep.joblib_slots import launch

        return launch(self, job_overrides, initial_job_idx)
