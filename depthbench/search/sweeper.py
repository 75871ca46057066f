"""A search's sweeper side (hydra/sweeper=search): Optuna's ask/tell, each trial one Hydra job.

Hydra instantiates sweepers only from the ``hydra_plugins`` package: ``hydra_plugins/depthbench_search`` holds the
thin ``SearchSweeper`` it finds, which hands its settings to ``SearchSweep`` here. Per batch of ``n_jobs`` trials
(capped by ``max_batch_size`` when a launcher profile sets it; TPE then runs with the constant liar) ``SearchSweep``
asks Optuna, launches them through the configured launcher (basic, joblib, SLURM), and tells Optuna each job's outcome:
COMPLETE with the job's finite return value, PRUNED when the job's pruner stopped it (``depthbench.search.trial``), FAIL
otherwise, and the search goes on. The study lives in ``<sweep dir>/optuna.journal`` (Optuna's JournalStorage: a file
under a lock, no database), which the trial jobs open to report their evaluations; ``optimization_results.yaml``
beside it holds each study's counts and best trial.

``per: {model: [pure, transfer]}`` runs one study of ``n_trials`` per value (``<study_name>-model=pure``, ...), all
trials under the sweep's one parent run; ``enqueue_defaults: true`` makes each study's trial 0 the config's own
values of the searched keys (the hand-picked schedule), so the report compares the search with it.

Optuna is imported inside the functions only: Hydra imports the plugin at each start, and the sweep callback imports
this module (``settings``, ``trial_count``, ``parent_tags``: read for a search) for plain sweeps too.
"""
from __future__ import annotations

import inspect
import itertools
import json
import logging
import math
from pathlib import Path
from typing import Any, Callable, Sequence

from hydra.core.utils import JobStatus
from omegaconf import DictConfig, OmegaConf

from depthbench.config import schema
from depthbench.errors import DepthbenchError
from depthbench.search.space import read, sweep_lines

__all__ = ["SearchSweep", "studies", "in_flight", "sampler_config", "settings", "trial_count", "parent_tags", "summary"]

log = logging.getLogger(__name__)


def studies(study_name: str, per: dict | None) -> list[tuple[str, dict[str, str]]]:
    """(study name, the overrides that set it apart) for each study a sweep runs: one, or one per ``per`` value."""
    per = {k: list(v) for k, v in (per or {}).items()}
    if not per:
        return [(study_name, {})]
    return [(f"{study_name}-" + ",".join(f"{k}={v}" for k, v in zip(per, combo)), dict(zip(per, map(str, combo))))
            for combo in itertools.product(*per.values())]


def settings(config: DictConfig) -> "SearchSweep":
    """The ``SearchSweep`` that ``hydra.sweeper`` describes, built as Hydra builds the sweeper's (``SearchSweeper``):
    what the sweep callback reads of a search, with no second set of defaults."""
    node = OmegaConf.to_container(config.hydra.sweeper, resolve=True)
    try:
        return SearchSweep(**{k: v for k, v in node.items() if k not in ("_target_", "_recursive_")})
    except TypeError as e:  # a key SearchSweep does not take: Hydra would refuse it next, after the parent run opened
        keys = ", ".join(p for p in inspect.signature(SearchSweep).parameters)
        raise DepthbenchError(f"hydra.sweeper: {e}; the search sweeper takes {keys} "
                              f"(conf/hydra/sweeper/search.yaml says what each means).") from None


def trial_count(config: DictConfig) -> int:
    """How many trials a search asks: ``n_trials`` per study (one, or one per ``hydra.sweeper.per`` value)."""
    search = settings(config)
    return search.n_trials * len(studies(search.study_name, search.per))


def parent_tags(config: DictConfig, group: schema.Search) -> dict[str, str]:
    """The sweep parent's tags of a search (``config``: the sweep's, for its ``hydra`` node; ``group``: its typed
    ``search`` group): what it optimises, its space, its pruner and where Optuna's study is (the sweeper's journal
    file), for the report (``depthbench.report.search``)."""
    search = settings(config)
    return {"search": str(config.hydra.sweeper._target_).rsplit(".", 1)[-1], "search_metric": group.metric,
            "search_direction": search.direction, "search_trials": str(trial_count(config)),
            "search_pruner": json.dumps(group.pruner),
            "search_enqueue_defaults": str(search.enqueue_defaults).lower(),
            "search_storage": str((Path(config.hydra.sweep.dir) / "optuna.journal").resolve()),
            "search_space": json.dumps(sweep_lines(config))}


def in_flight(n_jobs: int, max_batch_size: int | None) -> int:
    """Trials asked at once: ``n_jobs``, capped by ``max_batch_size`` when that is set (Hydra's basic-sweeper key,
    which launcher profiles set: sweeps/launcher/slurm.yaml's null means no cap)."""
    return min(int(n_jobs), int(max_batch_size)) if max_batch_size is not None else int(n_jobs)


def sampler_config(sampler: Any, in_flight: int) -> dict | None:
    """The sampler's config for one study. TPE with more than one trial in flight gets the constant liar
    (``constant_liar=True``: the trials asked but not yet told count as bad results, so one batch's asks spread out
    instead of piling onto the same good region) unless the config says otherwise; Optuna's default (null) is TPE.
    optuna 5 turns the liar on by default, optuna 4 (which the ``search`` extra allows) does not: set here, both get
    it."""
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


class SearchSweep:
    """The settings of conf/hydra/sweeper/search.yaml (a study's ``hydra.sweeper``), and the sweep they run."""

    def __init__(self, study_name: str, direction: str, n_trials: int, n_jobs: int = 1,
                 max_batch_size: int | None = None, sampler: Any = None, params: Any = None, per: Any = None,
                 enqueue_defaults: bool = False) -> None:
        self.study_name, self.direction, self.n_trials = study_name, direction, int(n_trials)
        self.n_jobs = in_flight(n_jobs, max_batch_size)
        self.sampler = sampler_config(sampler, self.n_jobs)  # the sampler's config: one sampler per study
        self.params, self.per, self.enqueue_defaults = dict(params or {}), per, bool(enqueue_defaults)

    def sweep(self, arguments: list[str], config: DictConfig, launcher: Any,
              validate: Callable[[Sequence[Sequence[str]]], None]) -> list:
        """Runs every study's trials through ``launcher``; ``validate`` composes each batch first (the sweeper's
        ``validate_batch_is_legal``). Returns each batch's job returns, as Hydra's sweepers do."""
        import optuna
        from hydra.utils import instantiate

        from depthbench.search.trial import storage

        searched, fixed = read([*(f"{k}={v}" for k, v in self.params.items()), *arguments])
        sweep_dir = Path(config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        path = str((sweep_dir / "optuna.journal").resolve())
        journal, returns, results, job = storage(path), [], {}, 0
        for name, apart in studies(self.study_name, self.per):
            study = optuna.create_study(study_name=name, storage=journal, direction=self.direction,
                                        sampler=instantiate(self.sampler) if self.sampler else None,
                                        load_if_exists=True)
            if self.enqueue_defaults:
                study.enqueue_trial(self.defaults(config, searched))
            log.info("search %s: %d trials, %d at a time%s, over %s; study in %s", name, self.n_trials, self.n_jobs,
                     " (TPE's constant liar)" if (self.sampler or {}).get("constant_liar") else "",
                     ", ".join(searched), path)
            job = self.run_study(study, searched, {**fixed, **apart}, path, job, returns, launcher, validate)
            results[name] = summary(study)
        OmegaConf.save(OmegaConf.create(results), sweep_dir / "optimization_results.yaml")
        return returns

    def run_study(self, study, searched: dict, fixed: dict, path: str, job: int, returns: list, launcher: Any,
                  validate: Callable) -> int:
        """Asks, launches and tells ``n_trials`` trials of one study, ``n_jobs`` at a time; returns the next job's
        index."""
        from optuna.trial import TrialState

        from depthbench.search.space import job_overrides
        from depthbench.search.trial import PRUNED_ATTR

        done = 0
        while done < self.n_trials:
            trials = [study.ask(searched) for _ in range(min(self.n_jobs, self.n_trials - done))]
            batch = [(*job_overrides(t.params, fixed),
                      f"search.trial={{storage:'{path}',study:'{study.study_name}',number:{t.number}}}")
                     for t in trials]
            validate(batch)
            results = launcher.launch(batch, initial_job_idx=job + done)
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

    @staticmethod
    def defaults(config: DictConfig, searched: dict) -> dict:
        """The config's own values of the searched keys, those inside the space (Optuna draws the rest)."""
        values, outside = {}, []
        for key, d in searched.items():
            v = OmegaConf.select(config, key)
            inside = v in d.choices if hasattr(d, "choices") else isinstance(v, (int, float)) and d.low <= v <= d.high
            (values.__setitem__(key, v) if inside else outside.append(f"{key}={v}"))
        if outside:
            log.warning("trial 0 draws %s: the config's own value is outside the search space", ", ".join(outside))
        return values


def summary(study) -> dict:
    """A finished study's direction, trial counts per state and best trial (``optimization_results.yaml``)."""
    from optuna.trial import TrialState

    out = {"direction": study.direction.name.lower(),
           "trials": {s.name: sum(t.state == s for t in study.trials) for s in TrialState}}
    if out["trials"]["COMPLETE"]:
        out.update(best_trial=study.best_trial.number, best_value=study.best_value, best_params=study.best_params)
    log.info("search %s done: %s; best value %s", study.study_name, out["trials"], out.get("best_value"))
    return out
