"""Training schedules as data: contiguous phases of (epochs, learning rate, batch size).

An epoch is one pass over the training subset. ``phase_at`` is a pure function of the epoch, so
the same schedule gives the same learning rate and batch size on every run and after a resume. The phases are
``schema.Phase``, as ``config.checked`` converted them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: importing depthbench.config here would be a circle (it imports phase_end)
    from depthbench.config.schema import Phase, Schedule

__all__ = ["phase_at", "snapshot_epochs", "phase_end"]


def phase_at(phases: list[Phase], epoch: int) -> Phase:
    for p in phases:
        if p.start <= epoch < p.end:
            return p
    raise IndexError(f"epoch {epoch} is past the schedule's {phases[-1].end} epochs")


def snapshot_epochs(schedule: Schedule) -> list[int]:
    """Epochs (completed) after which prediction grids are saved: the configured ones within the run, and the end."""
    total = schedule.phases[-1].end
    return sorted({e for e in schedule.snapshot_epochs if 0 < e <= total} | {total})


def phase_end(budget: int, start: int, share: float, later: int) -> int:
    """The end of a phase that starts at ``start`` and takes ``share`` of the ``budget - start`` epochs left, keeping at
    least one epoch for itself and for each of the ``later`` phases (``schedule=searched``'s phases: contiguous
    whatever shares a search picks)."""
    left = int(budget) - int(start)
    return int(start) + min(max(1, round(left * float(share))), max(1, left - int(later)))
