"""Schedules: the pure LR/batch function, and the rules that refuse bad phases before a run."""
import pytest
from omegaconf import OmegaConf

from depthbench.errors import DepthbenchError
from depthbench.rules import check
from depthbench.schedule import Phase, parse_phases, phase_at, snapshot_epochs


def sched(*phases, name="t", snapshots=()):
    return OmegaConf.create({"name": name, "snapshot_epochs": list(snapshots),
                             "phases": [dict(start=a, end=b, lr=lr, batch_size=bs) for a, b, lr, bs in phases]})


TABLE1 = sched((0, 250, 1e-3, 4), (250, 750, 1e-3, 16), (750, 1750, 1e-4, 32), snapshots=(250, 750, 1000))


def test_phase_at_follows_table1():
    phases = parse_phases(TABLE1)
    assert phase_at(phases, 0) == Phase(0, 250, 1e-3, 4)
    assert phase_at(phases, 249).batch_size == 4 and phase_at(phases, 250).batch_size == 16
    assert phase_at(phases, 750).lr == 1e-4 and phase_at(phases, 1749).batch_size == 32
    with pytest.raises(IndexError):
        phase_at(phases, 1750)


def test_snapshot_epochs_add_the_end_and_drop_what_is_past_it():
    assert snapshot_epochs(TABLE1, 1750) == [250, 750, 1000, 1750]
    assert snapshot_epochs(TABLE1, 800) == [250, 750, 800]


@pytest.mark.parametrize("phases,match", [
    ([(1, 5, 1e-3, 4)], "starts at epoch 1"),
    ([(0, 5, 1e-3, 4), (6, 9, 1e-3, 4)], "previous phase ends at 5"),
    ([(0, 5, 1e-3, 4), (4, 9, 1e-3, 4)], "previous phase ends at 5"),
    ([(0, 5, 1e-3, 4), (5, 3, 1e-3, 4)], "ends at 3, not after its start 5"),
    ([(0, 0, 1e-3, 4)], r"schedule.phases.0.end=0: must be ≥ 1"),
    ([(0, 5, 0.0, 4)], "lr=0.0"),
    ([(0, 5, 1e-3, 64)], "batch_size=64 but the training subset has 32"),
    ([], "has no phases"),
])
def test_bad_phases_are_rejected_with_the_key(make_cfg, phases, match):
    listed = ",".join(f"{{start:{a},end:{b},lr:{lr},batch_size:{bs}}}" for a, b, lr, bs in phases)
    with pytest.raises(DepthbenchError, match=match):
        check(make_cfg(f"schedule.phases=[{listed}]", "subset=32"))
