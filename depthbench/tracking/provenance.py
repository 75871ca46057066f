"""What a run records of where it comes from: the commit, who ran which command (``source_tags``), and its config
as params (``flatten``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch
from mlflow.tracking.context.registry import resolve_tags
from mlflow.utils.mlflow_tags import MLFLOW_GIT_BRANCH, MLFLOW_GIT_COMMIT, MLFLOW_GIT_REPO_URL, MLFLOW_SOURCE_NAME

import depthbench
from depthbench.tracking.redaction import redact

__all__ = ["PROJECT_ROOT", "flatten", "git_info", "source_tags"]

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the clone (or site-packages) holding depthbench/


def flatten(data: dict, prefix: str = "") -> dict[str, str]:
    """A resolved config container as ``{"a.b.c": "value"}`` strings, lists kept whole (MLflow params are strings)."""
    out: dict[str, str] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = str(v)
    return out


def git_info() -> dict[str, str]:
    """The commit of the clone this package runs from; none for an installed wheel (site-packages is no clone of
    depthbench, though it may sit inside some other repository)."""
    def git(*args: str) -> str:
        if not (PROJECT_ROOT / "pyproject.toml").is_file():
            return ""
        try:
            return subprocess.run(["git", *args], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=5,
                                  check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {MLFLOW_GIT_COMMIT: commit, "git_dirty": str(dirty).lower()}


def source_tags() -> dict[str, str]:
    """Who ran what from which commit. MLflow's own context providers (``resolve_tags``: what ``mlflow.start_run``
    sets) give ``mlflow.user`` ($MLFLOW_TRACKING_USERNAME, else the login), ``mlflow.source.type``, the git commit,
    branch and remote of the checkout holding ``sys.argv[0]``, and $MLFLOW_RUN_CONTEXT's tags.

    Ours only where MLflow's fall short: ``mlflow.source.name`` (MLflow's is ``sys.argv[0]``, i.e.
    ``depthbench/__main__.py``, or in a joblib or submitit worker the launcher's own module); the commit of this
    package's checkout, which the report prints, where MLflow found none or another repository's (a worker's or
    pytest's ``sys.argv[0]`` lies outside it), dropping that repository's branch and remote; ``git_dirty``, the
    command and torch's version, which MLflow has no tag for."""
    tags = resolve_tags()
    ours = git_info()
    if tags.get(MLFLOW_GIT_COMMIT) != ours[MLFLOW_GIT_COMMIT]:
        for key in (MLFLOW_GIT_BRANCH, MLFLOW_GIT_REPO_URL):
            tags.pop(key, None)
    return {**tags, MLFLOW_SOURCE_NAME: "python -m depthbench", **ours,
            "command": redact(" ".join(["python -m depthbench", *sys.argv[1:]])), "torch_version": torch.__version__,
            "depthbench_version": depthbench.__version__}

