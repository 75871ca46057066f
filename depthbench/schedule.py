"""Training schedules as data: contiguous phases of (epochs, learning rate, batch size).

An epoch is one pass over the training subset. ``phase_at`` is a pure function of the epoch, so
the same schedule gives the same learning rate and batch size on every run and after a resume.
"""
from __future__ import annotations

from dataclasses import dataclass

from depthbench.errors import DepthbenchError

__all__ = ["Phase", "parse_phases", "phase_at", "snapshot_epochs"]


@dataclass(frozen=True)
class Phase:
    start: int  # first epoch of the phase (0-based, inclusive)
    end: int  # epoch after its last (exclusive)
    lr: float
    batch_size: int


def parse_phases(schedule_cfg, subset_size: int) -> list[Phase]:
    """Phases from ``schedule.phases``, checked: start at 0, no gap or overlap, positive LR, batch ≤ subset."""
    name = schedule_cfg.get("name", "?")
    phases = [Phase(int(p.start), int(p.end), float(p.lr), int(p.batch_size)) for p in schedule_cfg.phases]
    if not phases:
        raise DepthbenchError(f"schedule={name} has no phases: give schedule.phases a list of {{start, end, lr, batch_size}}.")
    expected = 0
    for i, p in enumerate(phases):
        where = f"schedule.phases[{i}] of schedule={name}"
        if p.start != expected:
            raise DepthbenchError(f"{where} starts at epoch {p.start} but the previous phase ends at {expected}: "
                                  f"phases must be contiguous from epoch 0 (set start: {expected}).")
        if p.end <= p.start:
            raise DepthbenchError(f"{where} ends at {p.end}, not after its start {p.start}: set end > start.")
        if not p.lr > 0:
            raise DepthbenchError(f"{where} has lr={p.lr}: the learning rate must be positive.")
        if not 0 < p.batch_size <= subset_size:
            raise DepthbenchError(f"{where} has batch_size={p.batch_size} but the training subset has {subset_size} "
                                  f"images: use a batch between 1 and {subset_size}, a larger subset "
                                  f"(subset=32), or a schedule with smaller batches (schedule=constant).")
        expected = p.end
    return phases


def phase_at(phases: list[Phase], epoch: int) -> Phase:
    for p in phases:
        if p.start <= epoch < p.end:
            return p
    raise IndexError(f"epoch {epoch} is past the schedule's {phases[-1].end} epochs")


def snapshot_epochs(schedule_cfg, total: int) -> list[int]:
    """Epochs (completed) after which prediction grids are saved: the configured ones within the run, and the end."""
    return sorted({int(e) for e in schedule_cfg.get("snapshot_epochs", []) if 0 < int(e) <= total} | {total})
