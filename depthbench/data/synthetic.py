"""``data=synthetic``: procedurally rendered rooms with exact metric depth, on every machine.

Frames are rendered at the NYU frame size by ``render.py`` and go through the same per-frame
cache and preprocessing as NYU (``frame_cache.py``).
Frame ``i`` of a split depends only on (seed, split, i): subsets of any size share frames.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import numpy as np

from depthbench.data.split import DepthSplit
from depthbench.data.frame_cache import load_cached
from depthbench.data.render import render_scene
from depthbench.config.ranges import Range

__all__ = ["SyntheticSource"]

RENDER_VERSION = 1  # bump when render.py changes what it draws, so old caches are not reused
_SPLIT_CODE = {"train": 0, "test": 1}


class SyntheticSource:
    def __init__(self, *, train_size: Annotated[int, Range(min=1)], test_size: Annotated[int, Range(min=1)],
                 seed: Annotated[int, Range(min=0)], cache_dir: str,
                 frame_size: Annotated[tuple[int, int], Range(min=1)]) -> None:
        self.sizes = {"train": int(train_size), "test": int(test_size)}
        self.seed = int(seed)
        self.frame_size = tuple(frame_size)
        self.cache_dir = Path(os.path.expanduser(cache_dir))

    def size(self, split: str) -> int:
        return self.sizes[split]

    @property
    def location(self) -> str:
        """Where the frames live, for dataset lineage."""
        return str(self.cache_dir / self.identity)

    @property
    def identity(self) -> str:
        return f"synthetic-v{RENDER_VERSION}-seed{self.seed}-{self.frame_size[0]}x{self.frame_size[1]}"

    def frame_seed(self, split: str, index: int) -> int:
        return int(np.random.SeedSequence([self.seed, _SPLIT_CODE[split], int(index)]).generate_state(1)[0])

    def load(self, split: str, indices: np.ndarray, input_size, output_size, full: str | None = None) -> DepthSplit:
        def render(missing: list[int]):
            for i in missing:
                frame = render_scene(self.frame_seed(split, i), *self.frame_size)
                yield i, {"rgb": frame["rgb"], "raw": frame["raw"], "filled": frame["depth"]}

        return load_cached(self.cache_dir / self.identity, split, indices, input_size, output_size, render, "rendering",
                           full)
