"""hydra/sweeper=search (conf/hydra/sweeper/search.yaml): the class Hydra must find under
``hydra_plugins`` (it instantiates sweepers from that package only). Everything it does is ``SearchSweep``'s, in
``depthbench/search/sweeper.py``; this module imports nothing heavy, as Hydra imports it at each start."""
from __future__ import annotations

from typing import Any

from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig

from depthbench.search.sweeper import SearchSweep


class SearchSweeper(Sweeper):
    def __init__(self, **settings: Any) -> None:
        self.search = SearchSweep(**settings)  # its signature types the settings: a key it does not take is refused

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context = config, hydra_context
        self.launcher = Plugins.instance().instantiate_launcher(config=config, hydra_context=hydra_context,
                                                                task_function=task_function)

    def sweep(self, arguments: list[str]) -> list:
        return self.search.sweep(arguments, self.config, self.launcher, self.validate_batch_is_legal)
