"""hydra/sweeper=search (depthbench/conf/hydra/sweeper/search.yaml): Optuna's ask/tell, each trial one Hydra job.

Hydra instantiates sweepers only from the ``hydra_plugins`` package, hence this module's place. It imports nothing
heavy at module level: Hydra scans every plugin module at each start. Per batch of ``n_jobs`` trials (capped by
``max_batch_size`` when a launcher profile sets it; TPE then runs with the constant liar) it asks Optuna,
launches them through the configured launcher (basic, joblib, SLURM), and tells Optuna each job's outcome: COMPLETE
with the job's finite return value, PRUNED when the job's pruner stopped it (``depthbench.search.trial``), FAIL
otherwise, and the search goes on. The study lives in ``<sweep dir>/optuna.journal`` (Optuna's JournalStorage: a file
under a lock, no database), which the trial jobs open to report their evaluations; ``optimization_results.yaml``
beside it holds each study's counts and best trial.

``per: {model: [pure, transfer]}`` runs one study of ``n_trials`` per value (``<study_name>-model=pure``, ...), all
trials under the sweep's one parent run; ``enqueue_defaults: true`` makes each study's trial 0 the config's own
values of the searched keys (the hand-picked schedule), so the report compares the search with it.
"""
from __future__ import annotations

import itertools
import logging
import math
from pathlib import Path
from typing import Any

from hydra.core.plugins import Plugins
from hydra.core.utils import JobStatus
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def studies(study_name: str, per: dict | None) -> list[tuple[str, dict[str, str]]]:
    """(study name, the overrides that set it apart) for each study a sweep runs: one, or one per ``per`` value."""
    per = {k: list(v) for k, v in (per or {}).items()}
    if not per:
        return [(study_name, {})]
    return [(f"{study_name}-" + ",".join(f"{k}={v}" for k, v in zip(per, combo)), dict(zip(per, map(str, combo))))
            for combo in itertools.product(*per.values())]


def in_flight(n_jobs: int, max_batch_size: int | None) -> int:
    """Trials asked at once: ``n_jobs``, capped by ``max_batch_size`` when that is set (Hydra's basic-sweeper key,
    which launcher profiles set: sweeps/launcher/slurm.yaml's null means no cap)."""
    return min(int(n_jobs), int(max_batch_size)) if max_batch_size is not None else int(n_jobs)


def sampler_config(sampler: Any, in_flight: int) -> dict | None:
    """The sampler's config for one study. TPE with more than one trial in flight gets the constant liar
    (``constant_liar=True``: the trials asked but not yet told count as bad results, so one batch's asks spread out
    instead of piling onto the same good region) unless the config says otherwise; Optuna's default (null) is TPE.
    optuna 5 turns the liar on by default, optuna 4 (which the ``search`` extra allows) does not: set here, both get it."""
    from hydra.utils import get_class
    from optuna.samplers import TPESampler

    config = dict(OmegaConf.to_container(sampler, resolve=True)) if isinstance(sampler, DictConfig) else \
        dict(sampler) if sampler else None
    if in_flight <= 1:
        return config
    if config is None:
        config = {"_target_": "optuna.samplers.TPESampler"}
    if issubclass(get_class(config["_target_"]), TPESampler):
        config.setdefault("constant_liar", True)
    return config


class SearchSweeper(Sweeper):
    def __init__(self, study_name: str, direction: str, n_trials: int, n_jobs: int = 1,
                 max_batch_size: int | None = None, sampler: Any = None, params: Any = None, per: Any = None, enqueue_defaults: bool = False) -> None:
        self.study_name, self.direction, self.n_trials = study_name, direction, int(n_trials)
        self.n_jobs = in_flight(n_jobs, max_batch_size)
        self.sampler = sampler_config(sampler, self.n_jobs)  # the sampler's config: one sampler per study
        self.params, self.per, self.enqueue_defaults = dict(params or {}), per, bool(enqueue_defaults)

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context = config, hydra_context
        self.launcher = Plugins.instance().instantiate_launcher(config=config, hydra_context=hydra_context,
                                                                task_function=task_function)
        self.sweep_dir = Path(config.hydra.sweep.dir)

    def sweep(self, arguments: list[str]) -> list:
        import optuna
        from hydra.utils import instantiate

        from depthbench.search.space import read
        from depthbench.search.trial import storage

        searched, fixed = read([*(f"{k}={v}" for k, v in self.params.items()), *arguments])
        self.sweep_dir.mkdir(parents=True, exist_ok=True)
        path = str((self.sweep_dir / "optuna.journal").resolve())
        journal, returns, results, job = storage(path), [], {}, 0
        for name, apart in studies(self.study_name, self.per):
            study = optuna.create_study(study_name=name, storage=journal, direction=self.direction,
                                        sampler=instantiate(self.sampler) if self.sampler else None,
                                        load_if_exists=True)
            if self.enqueue_defaults:
                study.enqueue_trial(self._defaults(searched))
            log.info("search %s: %d trials, %d at a time%s, over %s; study in %s", name, self.n_trials, self.n_jobs,
                     " (TPE's constant liar)" if (self.sampler or {}).get("constant_liar") else "",
                     ", ".join(searched), path)
            job = self._run(study, searched, {**fixed, **apart}, path, job, returns)
            results[name] = self._summary(study)
        OmegaConf.save(OmegaConf.create(results), self.sweep_dir / "optimization_results.yaml")
        return returns

    def _run(self, study, searched: dict, fixed: dict, path: str, job: int, returns: list) -> int:
        from depthbench.search.space import job_overrides
        from depthbench.search.trial import PRUNED_ATTR
        from optuna.trial import TrialState

        done = 0
        while done < self.n_trials:
            trials = [study.ask(searched) for _ in range(min(self.n_jobs, self.n_trials - done))]
            batch = [(*job_overrides(t.params, fixed),
                      f"search.trial={{storage:'{path}',study:'{study.study_name}',number:{t.number}}}") for t in trials]
            self.validate_batch_is_legal(batch)
            results = self.launcher.launch(batch, initial_job_idx=job + done)
            for trial, result in zip(trials, results):
                value = result.return_value if result.status == JobStatus.COMPLETED else None
                if isinstance(value, (int, float)) and math.isfinite(value):
                    study.tell(trial, float(value))
                elif PRUNED_ATTR in study.trials[trial.number].user_attrs:  # the job set it, in the journal
                    study.tell(trial, state=TrialState.PRUNED)
                else:  # refused by the rules, failed, or no finite metric
                    study.tell(trial, state=TrialState.FAIL)
                told = study.trials[trial.number]
                log.info("%s trial %d: %s%s", study.study_name, trial.number, told.state.name,
                         "" if told.value is None else f" {told.value:.6g}")
            returns.append(results)
            done += len(trials)
        return job + done

    def _defaults(self, searched: dict) -> dict:
        """The config's own values of the searched keys, those inside the space (Optuna draws the rest)."""
        values, outside = {}, []
        for key, d in searched.items():
            v = OmegaConf.select(self.config, key)
            inside = v in d.choices if hasattr(d, "choices") else isinstance(v, (int, float)) and d.low <= v <= d.high
            (values.__setitem__(key, v) if inside else outside.append(f"{key}={v}"))
        if outside:
            log.warning("trial 0 draws %s: the config's own value is outside the search space", ", ".join(outside))
        return values

    @staticmethod
    def _summary(study) -> dict:
        from optuna.trial import TrialState

        out = {"direction": study.direction.name.lower(),
               "trials": {s.name: sum(t.state == s for t in study.trials) for s in TrialState}}
        if out["trials"]["COMPLETE"]:
            out.update(best_trial=study.best_trial.number, best_value=study.best_value, best_params=study.best_params)
        log.info("search %s done: %s; best value %s", study.study_name, out["trials"], out.get("best_value"))
        return out
