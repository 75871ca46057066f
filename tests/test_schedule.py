"""Schedules: the pure LR/batch function, and the rules that refuse bad phases before a run."""
import pytest
from depthbench.config import checked
from depthbench.errors import DepthbenchError
from depthbench.config.rules import check
from depthbench.schedule import phase_at, snapshot_epochs
from depthbench.config.schema import Phase, Schedule


def sched(*phases, name="t", snapshots=(), eval_every=1):
    return Schedule(name=name, snapshot_epochs=list(snapshots), eval_every=eval_every,
                    phases=[Phase(start=a, end=b, lr=lr, batch_size=bs) for a, b, lr, bs in phases])


TABLE1 = sched((0, 250, 1e-3, 4), (250, 750, 1e-3, 16), (750, 1750, 1e-4, 32), snapshots=(250, 750, 1000))


def test_the_typed_schedule_is_the_one_the_yaml_says(make_cfg):
    assert checked(make_cfg("schedule=table1", tiny=False)).schedule == sched(
        (0, 250, 1e-3, 4), (250, 750, 1e-3, 16), (750, 1750, 1e-4, 32), name="table1", snapshots=(250, 750, 1000),
        eval_every=50)


def test_phase_at_follows_table1():
    phases = TABLE1.phases
    assert phase_at(phases, 0) == Phase(0, 250, 1e-3, 4)
    assert phase_at(phases, 249).batch_size == 4 and phase_at(phases, 250).batch_size == 16
    assert phase_at(phases, 750).lr == 1e-4 and phase_at(phases, 1749).batch_size == 32
    with pytest.raises(IndexError):
        phase_at(phases, 1750)


def test_snapshot_epochs_add_the_end_and_drop_what_is_past_it():
    assert snapshot_epochs(TABLE1) == [250, 750, 1000, 1750]
    assert snapshot_epochs(sched((0, 800, 1e-3, 4), snapshots=(250, 750, 1000))) == [250, 750, 800]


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
