"""Hydra's search path (depthbench.config_roots, hydra_plugins/depthbench_searchpath): a user's own ``./conf`` and
``./sweeps`` add options where depthbench runs, the git-ignored local config applies last, shipped options cannot be
shadowed, and other Hydra apps in the same environment are left alone."""
import subprocess

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from depthbench.config import CONF_DIR, SWEEPS_DIR, compose_config


def test_a_users_own_conf_and_sweeps_add_options(tmp_path, monkeypatch):
    mine = (CONF_DIR / "model" / "pure.yaml").read_text().replace("name: pure", "name: mine")
    (tmp_path / "conf" / "model").mkdir(parents=True)
    (tmp_path / "conf" / "model" / "mine.yaml").write_text(mine)
    (tmp_path / "conf" / "model" / "pure.yaml").write_text("name: not_the_shipped_one\n")
    (tmp_path / "sweeps" / "experiment").mkdir(parents=True)
    (tmp_path / "sweeps" / "experiment" / "my_study.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /loss: rmsle\nhydra:\n  sweeper:\n    params:\n      subset: "
        "8,16\n")
    monkeypatch.chdir(tmp_path)
    assert compose_config(["model=mine"]).model.name == "mine"
    cfg = compose_config(["experiment=my_study"], return_hydra_config=True)
    assert cfg.loss.name == "rmsle" and cfg.hydra.sweeper.params.subset == "8,16"
    assert compose_config(["model=pure"]).model.name == "pure", "a shipped option is never shadowed by ./conf"


def test_the_local_config_applies_after_everything_else(tmp_path, monkeypatch):
    (tmp_path / "conf" / "local").mkdir(parents=True)
    (tmp_path / "conf" / "local" / "default.yaml").write_text("# @package _global_\ntrainer:\n  seed: 7\ntracking:\n  "
                                                              "log_models: none\n")
    monkeypatch.chdir(tmp_path)
    assert compose_config().trainer.seed == 7
    assert compose_config(["experiment=model0_vs_paper"]).tracking.log_models == "none", "local comes after the study"
    assert compose_config(["trainer.seed=3"]).trainer.seed == 3, "the command line still wins"


def test_the_packages_local_folder_is_git_ignored():
    probe = CONF_DIR / "local" / "default.yaml"
    out = subprocess.run(["git", "check-ignore", "-q", str(probe)], cwd=CONF_DIR, capture_output=True)
    assert out.returncode == 0, f"{probe} must be git-ignored"


def test_other_hydra_apps_get_no_depthbench_roots(tmp_path):
    (tmp_path / "config.yaml").write_text("x: 1\n")
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(tmp_path), version_base="1.3"):
            assert compose("config").x == 1
            paths = [e.path for e in GlobalHydra.instance().config_loader().get_search_path().get_path()]
    finally:
        GlobalHydra.instance().clear()
    assert not any(str(SWEEPS_DIR) in p for p in paths), paths


def test_no_symlink_anywhere_in_the_configs():
    links = [p for root in (CONF_DIR, SWEEPS_DIR) for p in [root, *root.rglob("*")] if p.is_symlink()]
    assert links == []
