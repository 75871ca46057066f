"""``data=nyu_csv``: NYU Depth v2 as DenseDepth ships it (``nyu_data.zip``, github.com/ialhashim/DenseDepth).

``data/nyu2_train.csv`` lists ≈50K ``rgb.jpg,depth.png`` pairs with 8-bit depth (metres =
v / 255 · 10); ``data/nyu2_test.csv`` the 654 official test pairs with 16-bit depth in millimetres
(metres = v / 1000). The encoding is read off each PNG's bit depth. Works on the zip itself or on
its extracted folder. DenseDepth's depth is already filled, so ``raw`` and ``filled`` are the
same map (0 = missing).
"""
from __future__ import annotations

import csv
import io
import os
import zipfile
from pathlib import Path

import numpy as np

from depthbench.data import images
from depthbench.data.split import DepthSplit
from depthbench.data.frame_cache import load_cached
from depthbench.errors import DepthbenchError

__all__ = ["DenseDepthSource", "decode_depth"]

_CSV = {"train": "data/nyu2_train.csv", "test": "data/nyu2_test.csv"}
MAX_FRAMES = 4  # an image claiming more pixels than this many 640x480 frames is refused before decoding


def decode_depth(png: np.ndarray, source: str) -> np.ndarray:
    """Metres from a DenseDepth depth PNG: 8-bit → v/255·10 (train), 16-bit → v/1000 mm (test)."""
    if png.dtype == np.uint8:
        return png.astype(np.float32) / 255.0 * 10.0
    if png.dtype in (np.uint16, np.int32):  # PIL opens 16-bit PNGs as I;16 or I
        return png.astype(np.float32) / 1000.0
    raise DepthbenchError(f"{source}: depth PNG of type {png.dtype}; DenseDepth's are 8-bit (train) or 16-bit (test).")


class _Files:
    """The zip or the extracted folder, read the same way."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.exists():
            raise DepthbenchError(
                f"DenseDepth NYU data not found at {path}: point data.source.path at nyu_data.zip or the folder "
                "it extracts to (the one holding data/nyu2_train.csv), e.g. data=nyu_csv "
                "data.source.path=/abs/nyu_data.zip."
            )
        self.zip = None
        if path.is_file():
            try:
                self.zip = zipfile.ZipFile(path)
            except zipfile.BadZipFile as e:
                raise DepthbenchError(f"{path} is not a readable zip ({e}): a truncated download? Get it again.") from e

    def read(self, name: str) -> bytes:
        try:
            if self.zip is not None:
                return self.zip.read(name)
            return (self.path / name).read_bytes()
        except (KeyError, FileNotFoundError) as e:
            raise DepthbenchError(f"{self.path} has no {name}: not DenseDepth's nyu_data layout "
                                  f"(expected {_CSV['train']}, {_CSV['test']} and the files they list).") from e


class DenseDepthSource:
    def __init__(self, *, path: str, cache_dir: str) -> None:
        self.path = Path(os.path.expanduser(path)).resolve()
        self.cache_dir = Path(os.path.expanduser(cache_dir))
        self._rows: dict[str, list[tuple[str, str]]] = {}

    def rows(self, split: str) -> list[tuple[str, str]]:
        if split not in self._rows:
            text = _Files(self.path).read(_CSV[split]).decode()
            rows = [tuple(r[:2]) for r in csv.reader(io.StringIO(text)) if len(r) >= 2]
            if not rows:
                raise DepthbenchError(f"{self.path}: {_CSV[split]} lists no rgb,depth pairs.")
            self._rows[split] = rows
        return self._rows[split]

    def size(self, split: str) -> int:
        return len(self.rows(split))

    @property
    def identity(self) -> str:
        st = self.path.stat()
        return f"densedepth-{self.path.name}-{st.st_size}-{int(st.st_mtime)}"

    @property
    def location(self) -> str:
        return str(self.path)

    def _opened(self, files: _Files, name: str):
        """One of the CSV's files, opened (``images.opened``): DenseDepth's frames are 640x480, a file claiming more
        than ``MAX_FRAMES`` of them is refused undecoded."""
        return images.opened(files.read(name), f"{name} in {self.path}", MAX_FRAMES * 640 * 480,
                             f"{MAX_FRAMES} times DenseDepth's 640x480 frames",
                             "replace it with the file of that name from DenseDepth's nyu_data.zip, or remove its row "
                             "from the CSV")

    def load(self, split: str, indices: np.ndarray, input_size, output_size, full: str | None = None) -> DepthSplit:
        rows, files = self.rows(split), _Files(self.path)

        def read(missing: list[int]):
            for i in missing:
                rgb_name, depth_name = rows[i]
                with self._opened(files, rgb_name) as img:
                    rgb = np.array(img.convert("RGB"))  # writable copy
                with self._opened(files, depth_name) as img:
                    depth = decode_depth(np.array(img), depth_name)
                if depth.ndim == 3:  # some 8-bit PNGs are saved with three equal channels
                    depth = depth[..., 0]
                yield i, {"rgb": rgb, "raw": depth, "filled": depth}

        return load_cached(self.cache_dir / self.identity, split, indices, input_size, output_size, read, "reading",
                           full)
