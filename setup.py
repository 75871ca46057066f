"""Everything else is in pyproject.toml. This file says the one thing pyproject's ``packages.find`` cannot: the
studies and launcher profiles, ``sweeps/`` at the repo's top level, ship inside the wheel as ``depthbench/sweeps``
(depthbench.config_roots finds them in either place; no symlink needed)."""
from setuptools import find_namespace_packages, setup

setup(
    # hydra_plugins/*: Hydra finds sweepers and search-path plugins only there
    packages=[*find_namespace_packages(include=["depthbench*", "hydra_plugins*"]),
              "depthbench.sweeps", *(f"depthbench.sweeps.{p}" for p in find_namespace_packages(where="sweeps"))],
    package_dir={"depthbench.sweeps": "sweeps"},  # its files: pyproject.toml's package-data
)
