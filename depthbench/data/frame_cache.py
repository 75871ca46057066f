"""The per-frame cache every data source shares: full-size frames in, preprocessed arrays out.

One ``.npz`` per (source identity, sizes, split, index), written atomically (``safe_io.atomic_write``), so a later
run or a larger subset only produces the frames it has not seen, parallel jobs never read half a frame, and a crash
loses at most the frame being written. A file that cannot be read back all the same (cut short by a power cut before
the disk had it, damaged on disk, from a foreign tool) is produced again from the source, once; one that stays
unreadable is named with the folder to delete.
"""
from __future__ import annotations

import logging
import zipfile
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from tqdm.auto import tqdm

from depthbench.data.split import DepthSplit
from depthbench.data.preprocess import resize_depth, resize_rgb
from depthbench.console import bar_disabled
from depthbench.errors import DepthbenchError
from depthbench.safe_io import atomic_write

__all__ = ["load_cached"]

log = logging.getLogger(__name__)

# produce(indices) yields (index, {"rgb": (H,W,3) uint8, "raw": (H,W) m, "filled": (H,W) m}) for each index
Producer = Callable[[list[int]], Iterable[tuple[int, dict[str, np.ndarray]]]]
# what np.load raises on a cut or damaged .npz (a zip of .npy members)
_UNREADABLE = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile)
FIX = "point data.source.cache_dir (or $DEPTHBENCH_CACHE) at a disk with room"


def load_cached(folder: Path, split: str, indices: np.ndarray, input_size, output_size,
                produce: Producer, verb: str = "preparing", full: str | None = None) -> DepthSplit:
    """Preprocessed frames for ``indices``, producing only those not cached yet (or cached unreadably).

    ``full="filled"`` or ``"raw"`` also keeps that depth map at the frame's own size (for evaluation
    upsampled to 480×640, the field's way), cached beside the small arrays.
    """
    folder = Path(folder) / f"{input_size[0]}x{input_size[1]}-{output_size[0]}x{output_size[1]}"
    full_folder = folder.parent / f"full-{full}"  # frame-sized maps do not depend on the model sizes
    small = {int(i): folder / f"{split}_{int(i):05d}.npz" for i in indices}
    large = {int(i): full_folder / f"{split}_{int(i):05d}.npz" for i in indices} if full else {}
    shapes = {"rgb": (3, *input_size), "raw": (1, *output_size), "filled": (1, *output_size)}
    for f in (folder, full_folder) if full else (folder,):
        f.mkdir(parents=True, exist_ok=True)

    def save(missing: list[int], why: str) -> None:
        log.info("%s %d %s frames into %s%s", verb, len(missing), split, folder, why)
        for i, frame in tqdm(produce(missing), total=len(missing), desc=f"{verb} {split}", disable=bar_disabled(),
                             leave=False):
            _save(small[i], rgb=resize_rgb(frame["rgb"][None], input_size)[0].numpy(),
                  raw=resize_depth(frame["raw"][None], output_size)[0].numpy(),
                  filled=resize_depth(frame["filled"][None], output_size)[0].numpy())
            if full:
                _save(large[i], depth=np.asarray(frame[full], dtype=np.float32)[None])

    def read(wanted) -> tuple[dict[int, tuple[dict, np.ndarray | None]], dict[Path, str]]:
        frames, damaged = {}, {}
        for i in wanted:
            path = small[i]
            try:
                arrays, depth = _read(path, shapes), None
                if full:
                    path = large[i]
                    depth = _read(path, {"depth": None})["depth"]
                frames[i] = (arrays, depth)
            except _UNREADABLE as e:
                damaged[path] = f"{type(e).__name__}: {e}"
        return frames, damaged

    missing = [i for i in small if not small[i].exists() or (full and not large[i].exists())]
    if missing:
        save(missing, "")
    frames, damaged = read(small)
    if damaged:
        again = [i for i in small if i not in frames]
        log.warning("%d cached %s frames cannot be read (e.g. %s: %s): producing them again", len(again), split,
                    *next(iter(damaged.items())))
        for i in again:
            for p in (small[i], large.get(i)):
                if p is not None:
                    p.unlink(missing_ok=True)
        save(again, " (again)")
        more, still = read(again)
        if still:
            path, why = next(iter(still.items()))
            raise DepthbenchError(
                f"the frame cache file {path} cannot be read even after it was written again ({why}): delete the "
                f"cache folder {folder.parent} (rm -r '{folder.parent}') and run again; if it happens again, the disk "
                f"under it is failing or full: {FIX}.")
        frames.update(more)
    ordered = [frames[int(i)] for i in indices]
    return DepthSplit(
        rgb=torch.from_numpy(np.stack([f["rgb"] for f, _ in ordered])),
        raw=torch.from_numpy(np.stack([f["raw"] for f, _ in ordered])),
        filled=torch.from_numpy(np.stack([f["filled"] for f, _ in ordered])),
        indices=np.asarray(indices),
        full=torch.from_numpy(np.stack([d for _, d in ordered])) if full else None,
    )


def _read(path: Path, shapes: dict[str, tuple | None]) -> dict[str, np.ndarray]:
    """The arrays ``shapes`` names, read whole (and the file closed); a missing array or a shape other than the one
    given (None: any (1, H, W)) raises ``KeyError`` / ``ValueError`` as a cut file does."""
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # opened here: np.load leaks it on a bad zip
        arrays = {k: z[k] for k in shapes}
    for k, shape in shapes.items():
        a = arrays[k]
        if (shape is not None and a.shape != tuple(shape)) or (shape is None and (a.ndim != 3 or a.shape[0] != 1)):
            raise ValueError(f"'{k}' is {a.shape}, expected {shape or '(1, H, W)'}")
    return arrays


def _save(path: Path, **arrays: np.ndarray) -> None:
    # not fsynced: thousands of frames would each wait for the disk, and a frame a power cut leaves empty is
    # read as damaged and produced again
    atomic_write(path, lambda f: np.savez(f, **arrays), FIX, durable=False)
