"""depthbench as a user installs it: a wheel (not the clone) in a new venv, run from an empty folder.

What is real: the wheel is built from this checkout (``pip wheel``: setup.py + pyproject.toml) and installed with
``pip install --no-deps`` into a venv made here with no depthbench and no clone on its path. What is borrowed: the
dependencies, which the venv sees through one ``.pth`` line naming this interpreter's site-packages (installing torch
and mlflow afresh would download gigabytes); that line adds the folder only, so an editable install of the clone
there (its own ``.pth`` finder) stays invisible. The test asserts that depthbench is imported from the venv and that
each requirement the wheel declares is met by the versions it runs with."""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from depthbench.config import CONF_DIR, SWEEPS_DIR
from tests.conftest import TINY

REPO = Path(__file__).resolve().parent.parent
BUILD_INPUTS = ["pyproject.toml", "setup.py", "README.md", "depthbench", "hydra_plugins", "conf", "sweeps"]
SCRIPTS = ["depthbench", "depthbench-report", "depthbench-predict", "depthbench-data", "depthbench-spool",
           "depthbench-server"]

# run inside the venv: where depthbench comes from, and every requirement of its metadata (extras aside) satisfied
CHECK = """
import json, sys, importlib.metadata as md
from packaging.requirements import Requirement
import depthbench
import hydra_plugins.depthbench_searchpath.searchpath as plugin
unmet = []
for line in md.requires("depthbench"):
    req = Requirement(line)
    if req.marker is not None and not req.marker.evaluate({"extra": ""}):
        continue  # an extra's requirement
    try:
        version = md.version(req.name)
    except md.PackageNotFoundError:
        version = None
    if version is None or not req.specifier.contains(version, prereleases=True):
        unmet.append(f"{line} (found {version})")
print(json.dumps({"file": depthbench.__file__, "plugin": plugin.__file__, "path": sys.path, "unmet": unmet}))
"""


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("wheel")
    # the build's inputs, copied: setuptools writes build/ and *.egg-info beside them, which must not land in the
    # clone (an egg-info on PYTHONPATH reads as depthbench installed); anything else the build needed would fail here
    source = root / "source"
    source.mkdir()
    for name in BUILD_INPUTS:
        if (REPO / name).is_dir():
            # local: a dev's config
            shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "local"))
        else:
            shutil.copy2(REPO / name, source / name)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(root / "dist"), str(source)], check=True, timeout=300, cwd=root, env=env)
    (wheel,) = (root / "dist").glob("depthbench-*.whl")
    with zipfile.ZipFile(wheel) as z:  # only the harness: its configs and studies, not the project's benchmarks
        names = z.namelist()
    assert "depthbench/conf/config.yaml" in names and "depthbench/sweeps/README.md" in names, names
    assert not [n for n in names if n.startswith(("benchmarks/", "tests/")) or "fake_store" in n], names
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--no-deps",
                    "-q", str(wheel)], check=True, timeout=300, env=env)
    site = subprocess.run([str(venv / "bin" / "python"), "-c",
                           "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "deps-from-outer-venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def run(venv: Path, cwd: Path, *cmd: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MLFLOW_TRACKING_URI",
                                                               "MLFLOW_EXPERIMENT_NAME", "DEPTHBENCH_PARENT_RUN_ID")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"
    return subprocess.run([str(venv / "bin" / cmd[0]), *cmd[1:]], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_the_wheel_runs_from_an_empty_folder(venv, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = run(venv, empty, "python", "-c", CHECK)
    assert out.returncode == 0, out.stderr[-2000:]
    seen = json.loads(out.stdout)
    assert Path(seen["file"]).is_relative_to(venv), "depthbench comes from the wheel in the venv"
    assert Path(seen["plugin"]).is_relative_to(venv), "so does its search-path plugin"
    assert not any(Path(empty, p).resolve() == REPO for p in seen["path"]), "the clone is not on the path"
    assert seen["unmet"] == [], "every requirement the wheel declares is met"
    for script in SCRIPTS:
        assert (venv / "bin" / script).exists(), script

    out = run(venv, empty, "depthbench", "--help")
    assert out.returncode == 0, out.stderr[-2000:]
    for root in (CONF_DIR, SWEEPS_DIR):  # the clone's groups: the wheel's --help lists each with all its options
        for group in (p for p in root.iterdir() if p.is_dir() and any(p.glob("*.yaml"))):
            assert f"{group.name}: {', '.join(sorted(p.stem for p in group.glob('*.yaml')))}" in out.stdout
    assert "experiment/launcher" not in out.stdout
    assert list(empty.iterdir()) == [], "--help writes nothing"

    out = run(venv, empty, "depthbench", "experiment=paper_models", "--cfg", "job", "--resolve")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "name: constant" in out.stdout and "name: rmse" in out.stdout  # the study's deltas composed

    out = run(venv, empty, "depthbench", *TINY, "trainer.precision=fp32", "model.channels_last=false")
    assert out.returncode == 0, out.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{empty / 'mlflow.db'}")
    (r,) = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert r.info.status == "FINISHED" and "test_norm/abs_rel" in r.data.metrics
    assert r.data.tags["depthbench_version"] == "0.1.0" and r.data.tags["mlflow.source.git.commit"] == "unknown"
    assert list((empty / "outputs").rglob("depthbench.log")), "the job's log is named after the app"

    out = run(venv, empty, "python", "-m", "depthbench.report", "--help")
    assert out.returncode == 0 and "--tracking-uri" in out.stdout
    assert run(venv, empty, "depthbench-report", "--help").stdout == out.stdout  # the console command: same program
