"""The per-frame cache every data source shares: full-size frames in, preprocessed arrays out.

One ``.npz`` per (source identity, sizes, split, index), written atomically, so a later run or a
larger subset only produces the frames it has not seen, parallel jobs never read half a frame,
and a crash loses at most the frame being written.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from tqdm.auto import tqdm

from depthbench.data.split import DepthSplit
from depthbench.data.preprocess import resize_depth, resize_rgb
from depthbench.console import bar_disabled

__all__ = ["load_cached"]

log = logging.getLogger(__name__)

# produce(indices) yields (index, {"rgb": (H,W,3) uint8, "raw": (H,W) m, "filled": (H,W) m}) for each index
Producer = Callable[[list[int]], Iterable[tuple[int, dict[str, np.ndarray]]]]


def load_cached(folder: Path, split: str, indices: np.ndarray, input_size, output_size,
                produce: Producer, verb: str = "preparing", full: str | None = None) -> DepthSplit:
    """Preprocessed frames for ``indices``, producing only those not cached yet.

    ``full="filled"`` or ``"raw"`` also keeps that depth map at the frame's own size (for evaluation
    upsampled to 480×640, the field's way), cached beside the small arrays.
    """
    folder = Path(folder) / f"{input_size[0]}x{input_size[1]}-{output_size[0]}x{output_size[1]}"
    full_folder = folder.parent / f"full-{full}"  # frame-sized maps do not depend on the model sizes
    small = {int(i): folder / f"{split}_{int(i):05d}.npz" for i in indices}
    large = {int(i): full_folder / f"{split}_{int(i):05d}.npz" for i in indices} if full else {}
    for f in (folder, full_folder) if full else (folder,):
        f.mkdir(parents=True, exist_ok=True)
    missing = [i for i in small if not small[i].exists() or (full and not large[i].exists())]
    if missing:
        log.info("%s %d %s frames into %s", verb, len(missing), split, folder)
        for i, frame in tqdm(produce(missing), total=len(missing), desc=f"{verb} {split}", disable=bar_disabled(), leave=False):
            _save(small[i], rgb=resize_rgb(frame["rgb"][None], input_size)[0].numpy(),
                  raw=resize_depth(frame["raw"][None], output_size)[0].numpy(),
                  filled=resize_depth(frame["filled"][None], output_size)[0].numpy())
            if full:
                _save(large[i], depth=np.asarray(frame[full], dtype=np.float32)[None])
    frames = [np.load(small[int(i)]) for i in indices]
    return DepthSplit(
        rgb=torch.from_numpy(np.stack([f["rgb"] for f in frames])),
        raw=torch.from_numpy(np.stack([f["raw"] for f in frames])),
        filled=torch.from_numpy(np.stack([f["filled"] for f in frames])),
        indices=np.asarray(indices),
        full=torch.from_numpy(np.stack([np.load(large[int(i)])["depth"] for i in indices])) if full else None,
    )


def _save(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
