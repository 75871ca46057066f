"""The launcher × sweeper × tracking pairings (docs/pairings.md): how each is chosen, Hydra's sweeper and launcher
built from its composed config, and a smoke sweep of two jobs on the real engines with what every sweep must leave.

``tests/test_pairings.py`` instantiates all 12 and smoke-sweeps those off SLURM that no older slow test sweeps;
``tests/test_slurm.py`` smoke-sweeps the SLURM ones (one pytest worker, one test cluster).
"""
from __future__ import annotations

import itertools
import time

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.plugins import Plugins
from hydra.types import HydraContext
from omegaconf import OmegaConf

from depthbench.config import CONF_DIR
from tests.conftest import TINY
from tests.servers import mlflow_server
from tests.helpers import ONE_EPOCH, SEARCH_TINY, finish, start

__all__ = ["LAUNCHERS", "SWEEPERS", "TRACKING", "PAIRINGS", "SMOKED", "instantiate_sweeper", "pairing_server",
           "smoke_sweep"]

LAUNCHERS = {"basic": ([], "BasicLauncher"), "joblib": (["launcher=joblib"], "JoblibLauncher"),
             "slurm": (["launcher=slurm"], "SlurmLauncher")}
SWEEPERS = {"basic": ([], "BasicSweeper"), "search": (["experiment=search_schedule"], "SearchSweeper")}
TRACKING = {"sqlite": ["tracking=sqlite"], "server": ["tracking=server", "tracking.uri=http://127.0.0.1:5000"]}
PAIRINGS = list(itertools.product(LAUNCHERS, SWEEPERS, TRACKING))
# the pairings no older slow test sweeps (docs/pairings.md names the test of each other one)
SMOKED = [("basic", "search", "server"), ("joblib", "basic", "server"), ("joblib", "search", "server"),
          ("slurm", "basic", "server"), ("slurm", "search", "sqlite"), ("slurm", "search", "server")]

# two jobs each, one epoch of 4 images (a search: 3 epochs, the fewest schedule=searched's three phases allow), no
# report
SMOKE = ["trainer.threads=1", "trainer.precision=fp32", "model.channels_last=false", "tracking.system_metrics=false",
         "report.auto=false"]
JOBS = {"basic": [*TINY, *ONE_EPOCH, "trainer.seed=0,1"],
        "search": ["experiment=search_schedule", *SEARCH_TINY, "hydra.sweeper.n_trials=2", "hydra.sweeper.n_jobs=2"]}
ON = {"basic": [], "joblib": ["launcher=joblib", "hydra.launcher.n_jobs=2"],
      "slurm": ["launcher=slurm", "hydra.launcher.mem_gb=1", "hydra.launcher.timeout_min=10"]}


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
            job = OmegaConf.create({k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k])
                                    else cfg[k] for k in cfg if k != "hydra"})
            return job, OmegaConf.create(OmegaConf.to_container(cfg.hydra.launcher, resolve=True)), sweeper
    finally:
        HydraConfig.instance().cfg = saved
        GlobalHydra.instance().clear()


@pytest.fixture(scope="module")
def pairing_server(postgres_cluster, tmp_path_factory):
    """One MLflow server on a PostgreSQL database of its own for a module's sweeps (each in its own experiment)."""
    name = "pairings"
    uri = postgres_cluster.create_database(name)
    try:
        with mlflow_server(uri, tmp_path_factory.mktemp("pairing-artifacts")) as server:
            yield server.url
    finally:
        postgres_cluster.drop_database(name)


def smoke_sweep(tmp_path, frame_cache, launcher: str, sweeper: str, server: str | None) -> None:
    """``python -m depthbench -m`` of two jobs on the pairing, then what it must leave: exit 0, one FINISHED parent
    with two FINISHED children (a search: one per trial, told COMPLETE with the value the run logged)."""
    import optuna
    from mlflow.tracking import MlflowClient

    from depthbench.search.trial import storage

    experiment = "-".join((launcher, sweeper, "server" if server else "sqlite"))
    uri = server or f"sqlite:///{tmp_path / 'mlflow.db'}"
    store = ["tracking=server", f"tracking.uri={uri}"] if server else [f"tracking.uri={uri}"]
    tic = time.monotonic()
    rc, out = finish(start(tmp_path, "-m", *JOBS[sweeper], *SMOKE, *ON[launcher], *store,
                           f"tracking.experiment={experiment}", f"hydra.sweep.dir={tmp_path / 'multirun'}",
                           cache=frame_cache), timeout=600)
    seconds = time.monotonic() - tic
    assert rc == 0, out[-4000:]
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(runs) == 3 and len(children) == 2 and parent.data.tags["n_children"] == "2"
    assert parent.info.status == "FINISHED" and all(r.info.status == "FINISHED" for r in children)
    if launcher == "slurm":  # each job an array task of its own
        assert len({r.data.tags["slurm_job_id"] for r in children}) == 2
    if server:  # the artifacts went through the server, and no job wrote a local store
        assert all(r.info.artifact_uri.startswith("mlflow-artifacts:/") for r in children)
        assert not list(tmp_path.rglob("mlflow.db"))
    if sweeper == "search":
        assert "2 at a time (TPE's constant liar)" in out, out[-3000:]
        study = optuna.load_study(study_name="search_schedule", storage=storage(parent.data.tags["search_storage"]))
        logged = {int(r.data.params["search.trial.number"]): r.data.metrics["test_norm/abs_rel"] for r in children}
        assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"] and sorted(logged) == [0, 1]
        assert {t.number: t.value for t in study.trials} == pytest.approx(logged, rel=1e-6)
    else:
        assert sorted(r.data.params["trainer.seed"] for r in children) == ["0", "1"]
    print(f"{experiment}: smoke sweep {seconds:.0f} s")
