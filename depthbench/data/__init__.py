"""Data sources and the split/subset logic every source shares."""
from __future__ import annotations

import numpy as np
from hydra.utils import instantiate

from depthbench.data.dataset import DepthSplit, draw_subset
from depthbench.errors import DepthbenchError

__all__ = ["DepthSplit", "draw_subset", "load_splits"]


def load_splits(data_cfg, size: int, seed: int):
    """(source, train subset, test split) as the config asks."""
    source = instantiate(data_cfg.source)
    pool = source.size("train")
    if not 0 < size <= pool:
        raise DepthbenchError(
            f"subset={size} but the {data_cfg.name} train split has {pool} images: "
            f"choose a subset between 1 and {pool} (e.g. subset=32), or a larger train split."
        )
    n_test = source.size("test")
    limit = data_cfg.get("test_limit")  # ≥ 1 or null (rules.check)
    if limit is not None:
        n_test = min(n_test, int(limit))
    sizes = (tuple(data_cfg.input_size), tuple(data_cfg.output_size))
    train = source.load("train", draw_subset(pool, size, seed), *sizes)
    full = data_cfg.eval.gt if data_cfg.eval.resolution == "full" else None
    test = source.load("test", np.arange(n_test), *sizes, full=full)
    return source, train, test
