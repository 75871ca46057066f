"""A trial job's side of a search: report ``search.metric`` at each evaluation, ask Optuna whether to stop.

The sweeper (hydra/sweeper=search) asks the trial, passes ``search.trial={storage,study,number}`` to the job, and
tells Optuna the outcome; the job loads the same study from the JournalStorage file and, through the engine's
``after_eval`` hook, calls ``trial.report(value, epoch)`` and ``trial.should_prune()``. Optuna's step is the epoch,
not the optimizer step: trials draw different batch sizes, so only epochs line up across them for the pruner.
"""
from __future__ import annotations

import logging
from typing import Callable

from hydra.utils import instantiate

from depthbench.config.schema import Search

__all__ = ["PRUNED_ATTR", "storage", "pruning_hook"]

log = logging.getLogger(__name__)
PRUNED_ATTR = "depthbench.pruned"  # the trial's user attribute a pruned job sets: {epoch, step}; the sweeper reads it


def storage(path: str):
    """The study's storage: an Optuna journal file (no database; several processes append to it under a lock)."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    return JournalStorage(JournalFileBackend(path))


def pruning_hook(search: Search) -> Callable[[dict, int, int], bool] | None:
    """The engine's ``after_eval(metrics, epoch, step) -> stop?`` for a trial job (the job's typed ``search`` group);
    None outside a search or with ``search.pruner: null`` (then Optuna is not even imported)."""
    t = search.trial
    if t.number is None or search.pruner is None:
        return None
    import optuna

    journal = storage(t.storage)
    study = optuna.load_study(study_name=t.study, storage=journal, pruner=instantiate(search.pruner))
    trial = optuna.trial.Trial(study, journal.get_trial_id_from_study_id_trial_number(
        journal.get_study_id_from_name(t.study), t.number))
    metric = search.metric

    def after_eval(metrics: dict, epoch: int, step: int) -> bool:
        trial.report(float(metrics[metric]), epoch)
        if not trial.should_prune():
            return False
        trial.set_user_attr(PRUNED_ATTR, {"epoch": epoch, "step": step})
        log.info("trial %d pruned by %s after epoch %d (%s %.5f)", t.number, type(study.pruner).__name__, epoch,
                 metric, metrics[metric])
        return True

    return after_eval
