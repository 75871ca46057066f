"""Everything else is in pyproject.toml. This file says the one thing pyproject's ``packages.find`` cannot: the
configs and the studies, ``conf/`` and ``sweeps/`` at the repo's top level, ship inside the wheel as
``depthbench/conf`` and ``depthbench/sweeps`` (depthbench.config_roots finds them in either place; no symlink
needed)."""
from setuptools import find_namespace_packages, setup

TOP = ("conf", "sweeps")  # top-level folders of YAML groups, each a data package of the wheel

setup(
    # hydra_plugins/*: Hydra finds sweepers and search-path plugins only there
    packages=[*find_namespace_packages(include=["depthbench*", "hydra_plugins*"]),
              *(p for top in TOP for p in (f"depthbench.{top}",
                                            *(f"depthbench.{top}.{q}" for q in find_namespace_packages(where=top))))],
    package_dir={f"depthbench.{top}": top for top in TOP},  # their files: pyproject.toml's package-data
)
