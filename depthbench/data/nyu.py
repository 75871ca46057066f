"""``data=nyu``: NYU Depth v2's labeled file (``nyu_depth_v2_labeled.mat``) and its official split.

The file is MATLAB v7.3, i.e. HDF5 behind a 512-byte header, so h5py reads it; h5py shows
MATLAB's column-major arrays with their axes reversed:

    images    (N, 3, 640, 480) uint8    → one RGB frame is images[i].transpose(2, 1, 0)  (480, 640, 3)
    depths    (N, 640, 480)    float32  → one filled depth map is depths[i].T             (480, 640)
    rawDepths (N, 640, 480)    float32  → raw Kinect depth, 0 = missing

Transposing, never reshaping, keeps pixels where they belong. Only the requested indices are
read (h5py slices lazily): the 2.8 GB file is never loaded whole.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Annotated

import h5py
import numpy as np

from depthbench.data.split import DepthSplit
from depthbench.data.frame_cache import load_cached
from depthbench.errors import DepthbenchError
from depthbench.config.ranges import Range

__all__ = ["read_labeled", "official_split", "NYULabeledSource", "NYU_URL", "NYU_BYTES", "NYU_SHA256"]

NYU_URL = "http://horatio.cs.nyu.edu/mit/silberman/nyu_depth_v2/nyu_depth_v2_labeled.mat"
NYU_BYTES = 2_972_037_809
NYU_SHA256 = "2d724b0c0ab358aa1ce5df855e5bd14a2279ab7202efe22f32a30d612dcb86aa"  # unofficial: NYU publishes no checksum
_KEYS = {"images": (3, 640, 480, np.uint8), "depths": (640, 480, np.float32), "rawDepths": (640, 480, np.float32)}
_DEPTH_KEY = {"filled": "depths", "raw": "rawDepths"}


def _missing_file(path: Path) -> DepthbenchError:
    return DepthbenchError(
        f"NYU Depth v2 labeled file not found at {path}. Download it (2.97 GB, resumable) with "
        f"`python -m depthbench.data download nyu --dest {path}`, or point data.source.path at your copy "
        f"(python -m depthbench data=nyu data.source.path=/abs/path/nyu_depth_v2_labeled.mat)."
    )


def _open(path: Path):
    if not path.exists():
        raise _missing_file(path)
    if not h5py.is_hdf5(path):
        raise DepthbenchError(
            f"{path} is not an HDF5 / MATLAB v7.3 file ({path.stat().st_size:,} bytes; the labeled file has "
            f"{NYU_BYTES:,}): a truncated or corrupt download. Delete it and download it again from {NYU_URL}."
        )
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DepthbenchError(f"{path} cannot be read as HDF5 ({e}): the file is damaged. Download it again.") from e
    try:
        _check_layout(f, path)
    except DepthbenchError:
        f.close()
        raise
    return f


def _check_layout(f, path: Path) -> None:
    n = None
    for key, (*shape, dtype) in _KEYS.items():
        if key not in f:
            raise DepthbenchError(f"{path} has no '{key}' dataset: not the NYU Depth v2 labeled file "
                                  f"(expected keys {', '.join(_KEYS)}; found {', '.join(sorted(f.keys()))}).")
        d = f[key]
        if tuple(d.shape[1:]) != tuple(shape) or d.dtype != dtype or (n is not None and d.shape[0] != n):
            raise DepthbenchError(f"{path}: '{key}' is {d.dtype} {tuple(d.shape)}, expected {np.dtype(dtype)} "
                                  f"(N, {', '.join(map(str, shape))}) as in the labeled file (h5py shows MATLAB's "
                                  f"axes reversed). Is this another NYU file (e.g. the raw dataset)?")
        n = d.shape[0]


def read_labeled(path, indices, depth: str = "filled") -> dict[str, np.ndarray]:
    """``{"rgb": uint8 (N,480,640,3), "depth": float32 metres (N,480,640)}`` for 0-based ``indices``.

    ``depth="raw"`` reads ``rawDepths`` (0 = missing) instead of the filled ``depths``.
    """
    if depth not in _DEPTH_KEY:
        raise ValueError(f"depth={depth!r}: choose filled or raw")
    frames = _read_frames(Path(path), indices, (depth,))
    return {"rgb": frames["rgb"], "depth": frames[depth]}


def _read_frames(path: Path, indices, depths: tuple[str, ...]) -> dict[str, np.ndarray]:
    """RGB and the named depth maps (filled / raw) of ``indices``, in one pass over the file."""
    idx = np.asarray(indices, dtype=np.int64)
    with _open(path) as f:
        n = f["images"].shape[0]
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise DepthbenchError(f"{path} has {n} images (0-based indices 0..{n - 1}); asked for "
                                  f"{idx[(idx < 0) | (idx >= n)][:5].tolist()}.")
        order = np.unique(idx)  # h5py reads increasing, distinct indices; map back afterwards
        back = np.searchsorted(order, idx)
        out = {"rgb": _read(f, "images", order, path)[back].transpose(0, 3, 2, 1)}  # (N,3,W,H) → (N,H,W,3)
        for d in depths:  # (N,W,H) → (N,H,W)
            out[d] = _read(f, _DEPTH_KEY[d], order, path)[back].transpose(0, 2, 1)
    return {k: np.ascontiguousarray(v, dtype=np.uint8 if k == "rgb" else np.float32) for k, v in out.items()}


def _read(f, key: str, order: np.ndarray, path: Path) -> np.ndarray:
    """``f[key][order]``; a chunk HDF5 cannot read (its compressed bytes damaged, or past the end of a cut file)
    is a DepthbenchError naming the file, the frames and what to do."""
    try:
        return f[key][order]
    except OSError as e:  # h5py: "Can't synchronously read data (filter returned failure during read)" and kin
        shown = ", ".join(map(str, order[:5].tolist())) + (f" and {len(order) - 5} more" if len(order) > 5 else "")
        raise DepthbenchError(
            f"{path} is damaged: its layout is the labeled file's, but HDF5 cannot read '{key}' of frames {shown} "
            f"(0-based; {e}): part of the file was cut or corrupted, on the way or on disk. Delete it (rm '{path}') "
            f"and download it again with `python -m depthbench.data download nyu --dest {path} --sha256` (which "
            f"checks the new file whole), or point data.source.path at a good copy.") from None


def official_split(split: str) -> np.ndarray:
    """0-based indices of the official 795/654 split (shipped as 1-based text lists, as in splits.mat)."""
    name = {"train": "nyu_train_idx.txt", "test": "nyu_test_idx.txt"}[split]
    text = resources.files("depthbench.data").joinpath("splits", name).read_text()
    return np.array([int(line) for line in text.split()], dtype=np.int64) - 1


class NYULabeledSource:
    """The labeled file, split officially; frames read in chunks and cached preprocessed."""

    def __init__(self, *, path: str, cache_dir: str, chunk: Annotated[int, Range(min=1)]) -> None:
        self.path = Path(os.path.expanduser(path)).resolve()
        self.cache_dir = Path(os.path.expanduser(cache_dir))
        self.chunk = int(chunk)
        self.splits = {s: official_split(s) for s in ("train", "test")}

    def size(self, split: str) -> int:
        return len(self.splits[split])

    @property
    def identity(self) -> str:
        """Name, size and mtime of the file: a replaced file never reuses another file's cache."""
        if not self.path.exists():
            raise _missing_file(self.path)
        st = self.path.stat()
        return f"nyu-labeled-{st.st_size}-{int(st.st_mtime)}"

    @property
    def location(self) -> str:
        return str(self.path)

    def load(self, split: str, indices: np.ndarray, input_size, output_size, full: str | None = None) -> DepthSplit:
        file_index = self.splits[split]

        def read(missing: list[int]):
            for start in range(0, len(missing), self.chunk):
                part = missing[start : start + self.chunk]
                frames = _read_frames(self.path, file_index[part], ("filled", "raw"))  # RGB read once
                for k, i in enumerate(part):
                    yield i, {"rgb": frames["rgb"][k], "raw": frames["raw"][k], "filled": frames["filled"][k]}

        return load_cached(self.cache_dir / self.identity, split, indices, input_size, output_size, read, "reading",
                           full)
