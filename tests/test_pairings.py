"""Every launcher × sweeper × tracking pairing composes, and Hydra instantiates its sweeper and launcher from it
(the same call ``python -m depthbench -m`` makes; no cluster, no server: nothing is launched). Which slow test runs a
smoke sweep of each pairing on the real engines is docs/pairings.md's table."""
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
from depthbench.tracking import resolve_uri
from tests.conftest import TINY
from tests.servers import mlflow_server
from tests.slurm_cluster import slurm_cluster  # noqa: F401  (the session fixture)
from tests.test_faults import ONE_EPOCH, finish, start
from tests.test_search import SEARCH_TINY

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


# ---------------------------------------------------------------- smoke sweeps on the real engines (slow)
# The pairings no other slow test sweeps (docs/pairings.md lists the others and their tests): two jobs each, one
# epoch of 4 images (a search: 3 epochs, the fewest schedule=searched's three phases allow), no report.
SMOKE = ["trainer.threads=1", "trainer.precision=fp32", "model.channels_last=false", "tracking.system_metrics=false",
         "report.auto=false"]
JOBS = {"basic": [*TINY, *ONE_EPOCH, "trainer.seed=0,1"],
        "search": ["experiment=search_schedule", *SEARCH_TINY, "hydra.sweeper.n_trials=2", "hydra.sweeper.n_jobs=2"]}
ON = {"basic": [], "joblib": ["launcher=joblib", "hydra.launcher.n_jobs=2"],
      "slurm": ["launcher=slurm", "hydra.launcher.mem_gb=1", "hydra.launcher.timeout_min=10"]}
NEW = [("basic", "search", "server"), ("joblib", "basic", "server"), ("joblib", "search", "server"),
       ("slurm", "basic", "server"), ("slurm", "search", "sqlite"), ("slurm", "search", "server")]


@pytest.fixture(scope="module")
def pairing_server(postgres_cluster, tmp_path_factory):
    """One MLflow server on PostgreSQL for the module's sweeps (each in an experiment of its own)."""
    uri = postgres_cluster.create_database("pairings")
    try:
        with mlflow_server(uri, tmp_path_factory.mktemp("pairing-artifacts")) as server:
            yield server.url
    finally:
        postgres_cluster.drop_database("pairings")


@pytest.mark.slow
@pytest.mark.parametrize("launcher,sweeper,tracking", NEW, ids=["-".join(p) for p in NEW])
def test_a_smoke_sweep_of_each_pairing_no_other_test_sweeps(tmp_path, frame_cache, request, launcher, sweeper, tracking):
    import optuna
    from mlflow.tracking import MlflowClient

    from depthbench.search.trial import storage

    if launcher == "slurm":
        request.getfixturevalue("slurm_cluster")  # the session's cluster: SLURM_CONF points sbatch at it
    server = request.getfixturevalue("pairing_server") if tracking == "server" else None
    experiment = "-".join((launcher, sweeper, tracking))
    uri = server if tracking == "server" else f"sqlite:///{tmp_path / 'mlflow.db'}"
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
    if server:  # the artifacts went through the server, not to a local store
        assert all(r.info.artifact_uri.startswith("mlflow-artifacts:/") for r in children)
        assert not list(tmp_path.glob("mlflow.db"))
    if sweeper == "search":  # one FINISHED child run per trial, each told COMPLETE with the value it logged
        assert "2 at a time (TPE's constant liar)" in out
        study = optuna.load_study(study_name="search_schedule", storage=storage(parent.data.tags["search_storage"]))
        logged = {int(r.data.params["search.trial.number"]): r.data.metrics["test_norm/abs_rel"] for r in children}
        assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
        assert {t.number: t.value for t in study.trials} == pytest.approx(logged, rel=1e-6)
    else:
        assert sorted(r.data.params["trainer.seed"] for r in children) == ["0", "1"]
    print(f"{experiment}: smoke sweep {seconds:.0f} s")
