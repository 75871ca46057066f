"""``data=synthetic``: procedurally rendered rooms with exact metric depth, on every machine.

Frames are rendered at the NYU frame size by ``render.py``, preprocessed by the same code NYU
uses, and cached one file per frame, so a later run (or a larger subset) renders only what is new.
Frame ``i`` of a split depends only on (seed, split, i): subsets of any size share frames.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from depthbench.data.dataset import DepthSplit
from depthbench.data.preprocess import resize_depth, resize_rgb
from depthbench.data.render import render_scene

__all__ = ["SyntheticSource"]

log = logging.getLogger(__name__)
RENDER_VERSION = 1  # bump when render.py changes what it draws, so old caches are not reused
_SPLIT_CODE = {"train": 0, "test": 1}


class SyntheticSource:
    def __init__(self, *, train_size: int, test_size: int, seed: int, cache_dir: str,
                 frame_size: tuple[int, int] = (480, 640)) -> None:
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

    def load(self, split: str, indices: np.ndarray, input_size, output_size) -> DepthSplit:
        folder = self.cache_dir / self.identity / f"{input_size[0]}x{input_size[1]}-{output_size[0]}x{output_size[1]}"
        folder.mkdir(parents=True, exist_ok=True)
        paths = [folder / f"{split}_{int(i):05d}.npz" for i in indices]
        missing = [(i, p) for i, p in zip(indices, paths) if not p.exists()]
        if missing:
            log.info("rendering %d synthetic %s frames into %s", len(missing), split, folder)
        for i, path in tqdm(missing, desc=f"render {split}", disable=None, leave=False):
            frame = render_scene(self.frame_seed(split, i), *self.frame_size)
            arrays = {
                "rgb": resize_rgb(frame["rgb"][None], input_size)[0].numpy(),
                "raw": resize_depth(frame["raw"][None], output_size)[0].numpy(),
                "filled": resize_depth(frame["depth"][None], output_size)[0].numpy(),
            }
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, path)  # atomic: parallel jobs and crashes never leave half a frame
        frames = [np.load(p) for p in paths]
        return DepthSplit(
            rgb=torch.from_numpy(np.stack([f["rgb"] for f in frames])),
            raw=torch.from_numpy(np.stack([f["raw"] for f in frames])),
            filled=torch.from_numpy(np.stack([f["filled"] for f in frames])),
            indices=np.asarray(indices),
        )
