"""Fixtures: the real config composed with Hydra's compose API, shrunk to tiny sizes.

Everything a test writes (MLflow store, artifacts) lands under pytest's tmp dirs; the rendered-frame and probe cache
and the premade SQLite stores are in one temporary folder the session's xdist workers share (written atomically), so
each frame is rendered and each model probed once.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import pytest
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import open_dict

from depthbench.config import CONF_DIR, compose_config

pytest.register_assert_rewrite("tests.helpers")  # its assert_* helpers say what differed, as a test's asserts do
# the real-server fixtures: postgres, postgres_db (mlflow_server is a context manager)
pytest_plugins = ["tests.servers"]

# Each xdist worker's torch (and every process it starts) gets its share of the cores, not all of them: two workers of
# two OpenMP threads each on 2 cores made a tiny run 2-4× slower than one thread each (their threads spin waiting
# for each other). Set before torch is imported (none of the imports above imports it); a value the caller set wins.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))
os.environ["DEPTHBENCH_OFFLINE"] = "1"  # tests never download (ImageNet stems stay random unless a test writes them)
# One cache per test session for every run, in-process or a subprocess: rendered frames, and the precision
# probe's answers, so that two runs a test compares are trained on the same fast path. The xdist workers share the
# controller's (inherited through the environment: each frame is rendered, each model probed, once a session, not
# once a worker); the cache writes each file to a temporary name and renames it, so two workers writing one is safe.
SESSION_CACHE = Path(os.environ.get("DEPTHBENCH_TEST_SESSION_CACHE") or tempfile.mkdtemp(prefix="depthbench-tests-"))
os.environ["DEPTHBENCH_CACHE"] = os.environ["DEPTHBENCH_TEST_SESSION_CACHE"] = str(SESSION_CACHE)
CONF = CONF_DIR  # the conf/ folder the tests glob
TINY = [
    "schedule=constant",
    "schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:2}]",
    "schedule.snapshot_epochs=[1]",
    "subset=4",
    "data.source.test_size=3",
    "trainer.eval_every=1",
    "trainer.snapshot_images=2",
    "tracking.log_models=none",  # exporting models costs seconds a run: tests/test_mlflow_models.py turns it on
    "trainer.time_inference=false",  # up to 3 s of timed forwards a run: tests/test_speed.py turns it on
]


# The files that take longest (reports/tests/suite-time.md), started first: --dist loadfile runs a file on one worker,
# and xdist would otherwise start the files with the most tests first, leaving a few slow tests' files to the end
# while the other worker idles. The other files follow in their usual order.
LONGEST_FILES_FIRST = ["test_rules.py", "test_studies.py", "test_runner.py", "test_resume.py", "test_mlflow_models.py",
                       "test_auth.py", "test_slurm.py", "test_claims.py", "test_report.py", "test_precision_paths.py",
                       "test_sweep.py", "test_precision.py", "test_evaluate.py", "test_feature_cache.py"]


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """``-n 2 --dist loadfile`` unless the command line says otherwise, where pytest-xdist is installed; without it (or
    with ``-p no:xdist``) a plain ``pytest`` runs the tests in one process. Before xdist's own hook, which reads
    them."""
    if config.pluginmanager.hasplugin("xdist") and not hasattr(config, "workerinput") \
            and config.option.numprocesses is None and config.option.dist == "no":
        config.option.numprocesses, config.option.dist = 2, "loadfile"
        config.option.loadscopereorder = False  # the files in collection order: LONGEST_FILES_FIRST's


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's tests keep their order


def diverge_at_call(monkeypatch, n: int) -> None:
    """The RMSE loss turns NaN at its n-th call (a training step), as a diverging run's does."""
    from depthbench import losses

    calls = {"n": 0}
    real = losses.RMSELoss.forward

    def forward(self, pred, target):
        calls["n"] += 1
        value = real(self, pred, target)
        return value * float("nan") if calls["n"] == n else value

    monkeypatch.setattr(losses.RMSELoss, "forward", forward)


@contextmanager
def hydra_app():
    """Hydra initialised on the package's conf/ as inside ``python -m depthbench``: the sweep callback composes each job
    with it."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        yield


@pytest.fixture(autouse=True)
def no_inherited_tracking_uri(monkeypatch):
    """$MLFLOW_TRACKING_URI wins over a test's store (as it should for a user): no test may inherit one, nor MLflow's
    other variables that are defaults of conf/tracking (experiment, system metrics)."""
    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_EXPERIMENT_NAME", "MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING",
                 "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="session")
def frame_cache() -> Path:
    return SESSION_CACHE


def premade_store(folder: Path) -> str:
    """``folder/mlflow.db`` as MLflow makes a new SQLite store (its ~130 schema migrations: ≈ 1 s a store), copied
    from one MLflow made once this session in this process; a store already there is kept. Its URI."""
    template = SESSION_CACHE / f"empty-store-{os.getpid()}.db"
    if not template.exists():
        from mlflow.tracking import MlflowClient

        MlflowClient(f"sqlite:///{template}").search_experiments()  # MLflow creates and migrates it
    db = folder / "mlflow.db"
    if not db.exists():
        shutil.copyfile(template, db)
    return f"sqlite:///{db}"


@pytest.fixture
def make_cfg(tmp_path, frame_cache):
    """``make_cfg(*overrides, tiny=True)`` → a composed config writing into this test's tmp dir, whose SQLite store
    is already made (``premade_store``); ``store=False`` leaves it to the run, for tests of what comes before it."""

    def make(*overrides: str, tiny: bool = True, hydra_config: bool = False, store: bool = True):
        cfg = compose_config([*(TINY if tiny else []), *overrides], return_hydra_config=hydra_config)
        with open_dict(cfg):
            cfg.tracking.uri = premade_store(tmp_path) if store else f"sqlite:///{tmp_path / 'mlflow.db'}"
            cfg.data.source.cache_dir = str(frame_cache)
            cfg.report.dir = str(tmp_path / "reports")
        return cfg

    return make
