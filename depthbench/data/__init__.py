"""Data sources, the contract they keep, and the split/subset logic every source shares.

A source is what ``data.source`` in ``conf/data/<name>.yaml`` builds: ``synthetic.SyntheticSource``,
``nyu.NYULabeledSource``, ``nyu_csv.DenseDepthSource``. Each reads its frames and hands them to
``frame_cache.load_cached``, which preprocesses and caches them.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
from hydra.utils import instantiate

from depthbench.data.split import DepthSplit, draw_subset
from depthbench.errors import DepthbenchError

__all__ = ["DataSource", "DepthSplit", "draw_subset", "load_splits", "n_test_frames"]


class DataSource(Protocol):
    """Frames of a dataset's ``train`` and ``test`` splits, by index."""

    @property
    # names the frames' content (version, seed, file size): the cache and the run's tag key on it
    def identity(self) -> str: ...

    @property
    def location(self) -> str: ...  # where the frames live, for the run's dataset lineage

    def size(self, split: str) -> int: ...

    def load(self, split: str, indices: np.ndarray, input_size, output_size, full: str | None = None) -> DepthSplit:
        """The frames ``indices`` of ``split``, RGB at ``input_size`` and depth at ``output_size``; ``full``
        ("raw" or "filled") also keeps that depth map at the frame's own size."""


def n_test_frames(data_cfg, source: DataSource) -> int:
    """How many test frames a run scores: the split's, or its first ``data.test_limit``."""
    limit = data_cfg.test_limit  # ≥ 1 or null (rules.check)
    return source.size("test") if limit is None else min(source.size("test"), int(limit))


def load_splits(data_cfg, size: int, seed: int) -> tuple[DataSource, DepthSplit, DepthSplit]:
    """(source, train subset, test split) as the config asks."""
    source: DataSource = instantiate(data_cfg.source)
    pool = source.size("train")
    if not 0 < size <= pool:
        raise DepthbenchError(
            f"subset={size} but the {data_cfg.name} train split has {pool} images: "
            f"choose a subset between 1 and {pool} (e.g. subset=32), or a larger train split."
        )
    n_test = n_test_frames(data_cfg, source)
    sizes = (tuple(data_cfg.input_size), tuple(data_cfg.output_size))
    train = source.load("train", draw_subset(pool, size, seed), *sizes)
    full = data_cfg.eval.gt if data_cfg.eval.resolution == "full" else None
    test = source.load("test", np.arange(n_test), *sizes, full=full)
    return source, train, test
