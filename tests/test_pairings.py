"""Every launcher × sweeper × tracking pairing composes, and Hydra instantiates its sweeper and launcher from it
(the same call ``python -m depthbench -m`` makes; no cluster, no server: nothing is launched); the pairings off SLURM
that no older slow test sweeps get a smoke sweep here (tests/test_slurm.py has the SLURM ones; docs/pairings.md's
table names the test of each pairing)."""
import pytest

from depthbench.tracking import resolve_uri
from tests.pairings import (LAUNCHERS, PAIRINGS, SMOKED, SWEEPERS, TRACKING, instantiate_sweeper,  # noqa: F401
                            pairing_server, smoke_sweep)


@pytest.mark.parametrize("launcher,sweeper,tracking", PAIRINGS, ids=["-".join(p) for p in PAIRINGS])
def test_each_pairing_instantiates_its_launcher_and_sweeper(launcher, sweeper, tracking):
    cfg, launched, swept = instantiate_sweeper([*LAUNCHERS[launcher][0], *SWEEPERS[sweeper][0], *TRACKING[tracking]])
    assert type(swept).__name__ == SWEEPERS[sweeper][1]
    assert type(swept.launcher).__name__ == LAUNCHERS[launcher][1]
    uri = resolve_uri(cfg.tracking)
    assert uri.startswith("sqlite:////" if tracking == "sqlite" else "http://127.0.0.1:5000"), uri
    # search_schedule asks one trial at a time; the SLURM profile's max_batch_size (null) caps nothing
    if sweeper == "search":
        assert swept.search.n_jobs == 1 and not (swept.search.sampler or {}).get("constant_liar")
    elif launcher == "slurm":
        assert swept.max_batch_size is None  # one array for the whole sweep
    if launcher == "slurm":
        assert launched.cpus_per_task == cfg.trainer.threads == 4
    elif launcher == "joblib":
        assert launched.n_jobs == 2 and cfg.trainer.threads >= 1


@pytest.mark.parametrize("launcher", LAUNCHERS)
def test_a_search_asks_n_jobs_trials_at_once_with_tpe_s_constant_liar(launcher):
    *_, swept = instantiate_sweeper([*LAUNCHERS[launcher][0], "experiment=search_schedule", "hydra.sweeper.n_jobs=3"])
    assert (swept.search.n_jobs == 3 and swept.search.sampler["constant_liar"] is True
            and swept.search.sampler["seed"] == 0)
    *_, capped = instantiate_sweeper([*LAUNCHERS[launcher][0], "experiment=search_schedule", "hydra.sweeper.n_jobs=3",
                                      "hydra.sweeper.max_batch_size=2"])
    assert capped.search.n_jobs == 2  # max_batch_size, when set, caps the trials in flight


OFF_SLURM = [p for p in SMOKED if p[0] != "slurm"]


@pytest.mark.slow
@pytest.mark.parametrize("launcher,sweeper,tracking", OFF_SLURM, ids=["-".join(p) for p in OFF_SLURM])
def test_a_smoke_sweep_of_a_pairing(tmp_path, frame_cache, request, launcher, sweeper, tracking):
    server = request.getfixturevalue("pairing_server") if tracking == "server" else None
    smoke_sweep(tmp_path, frame_cache, launcher, sweeper, server)
