"""The one exception type users see: its message says what input was wrong and how to fix it."""

__all__ = ["DepthbenchError", "TrialPruned"]


class DepthbenchError(Exception):
    """A bad input or configuration. The runner prints the message alone, marks the run FAILED, exits non-zero."""


class TrialPruned(Exception):
    """A search's pruner stopped this trial after an evaluation: not an error. Its run ends KILLED, tagged
    ``search.pruned=true`` with the epoch and step (tracking.RunTracker), and the sweeper tells Optuna PRUNED."""

    def __init__(self, epoch: int, step: int) -> None:
        super().__init__(f"pruned by the search after epoch {epoch} (step {step})")
        self.epoch, self.step = epoch, step
