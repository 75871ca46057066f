"""The project's config composed outside a Hydra app: what tests and benchmarks build their runs from."""
from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

import depthbench.schema  # noqa: F401  registers the groups' schemas before Hydra composes

__all__ = ["CONF_DIR", "compose_config"]

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"  # conf/ beside the package, as @hydra.main finds it


def compose_config(overrides=(), return_hydra_config: bool = False) -> DictConfig:
    """``conf/config.yaml`` with ``overrides`` applied, as ``python -m depthbench <overrides>`` composes it."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("config", overrides=list(overrides), return_hydra_config=return_hydra_config)
    finally:
        GlobalHydra.instance().clear()
