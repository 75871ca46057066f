"""Every launcher × sweeper × tracking pairing composes, and Hydra instantiates its sweeper and launcher from it
(the same call ``python -m depthbench -m`` makes; no cluster, no server: nothing is launched). Which slow test runs a
smoke sweep of each pairing on the real engines is docs/pairings.md's table."""
import itertools

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.plugins import Plugins
from hydra.types import HydraContext
from omegaconf import OmegaConf

from depthbench.config import CONF_DIR
from depthbench.tracking import resolve_uri

LAUNCHERS = {"basic": ([], "BasicLauncher"), "joblib": (["launcher=joblib"], "JoblibLauncher"),
             "slurm": (["launcher=slurm"], "SlurmLauncher")}
SWEEPERS = {"basic": ([], "BasicSweeper"), "search": (["experiment=search_schedule"], "SearchSweeper")}
TRACKING = {"sqlite": ["tracking=sqlite"], "server": ["tracking=server", "tracking.uri=http://127.0.0.1:5000"]}
PAIRINGS = list(itertools.product(LAUNCHERS, SWEEPERS, TRACKING))


def instantiate_sweeper(overrides: list[str]):
    """(the job's config and ``hydra.launcher``, both resolved; the sweeper) as Hydra's multirun makes them: the
    sweeper's ``setup`` builds the launcher."""
    from hydra._internal.callbacks import Callbacks

    GlobalHydra.instance().clear()
    saved = HydraConfig.instance().cfg
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=overrides, return_hydra_config=True)
            HydraConfig.instance().set_config(cfg)  # ${hydra:...} in the launcher profiles reads it
            context = HydraContext(config_loader=GlobalHydra.instance().config_loader(), callbacks=Callbacks())
            sweeper = Plugins.instance().instantiate_sweeper(config=cfg, hydra_context=context,
                                                             task_function=lambda job: None)
            # resolved while HydraConfig is set: the launcher profiles' ${hydra:...} values read it
            job = OmegaConf.create({k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k])
                                    else cfg[k] for k in cfg if k != "hydra"})
            return job, OmegaConf.create(OmegaConf.to_container(cfg.hydra.launcher, resolve=True)), sweeper
    finally:
        HydraConfig.instance().cfg = saved
        GlobalHydra.instance().clear()


@pytest.mark.parametrize("launcher,sweeper,tracking", PAIRINGS, ids=["-".join(p) for p in PAIRINGS])
def test_each_pairing_instantiates_its_launcher_and_sweeper(launcher, sweeper, tracking):
    cfg, launched, swept = instantiate_sweeper([*LAUNCHERS[launcher][0], *SWEEPERS[sweeper][0], *TRACKING[tracking]])
    assert type(swept).__name__ == SWEEPERS[sweeper][1]
    assert type(swept.launcher).__name__ == LAUNCHERS[launcher][1]
    uri = resolve_uri(cfg.tracking)
    assert uri.startswith("sqlite:////" if tracking == "sqlite" else "http://127.0.0.1:5000"), uri
    if sweeper == "search":  # search_schedule asks one trial at a time; the SLURM profile's max_batch_size (null) caps nothing
        assert swept.n_jobs == 1 and not (swept.sampler or {}).get("constant_liar")
    elif launcher == "slurm":
        assert swept.max_batch_size is None  # one array for the whole sweep
    if launcher == "slurm":
        assert launched.cpus_per_task == cfg.trainer.threads == 4
    elif launcher == "joblib":
        assert launched.n_jobs == 2 and cfg.trainer.threads >= 1


@pytest.mark.parametrize("launcher", LAUNCHERS)
def test_a_search_asks_n_jobs_trials_at_once_with_tpe_s_constant_liar(launcher):
    *_, swept = instantiate_sweeper([*LAUNCHERS[launcher][0], "experiment=search_schedule", "hydra.sweeper.n_jobs=3"])
    assert swept.n_jobs == 3 and swept.sampler["constant_liar"] is True and swept.sampler["seed"] == 0
    *_, capped = instantiate_sweeper([*LAUNCHERS[launcher][0], "experiment=search_schedule", "hydra.sweeper.n_jobs=3",
                                     "hydra.sweeper.max_batch_size=2"])
    assert capped.n_jobs == 2  # max_batch_size, when set, caps the trials in flight
