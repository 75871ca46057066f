"""Writes a small file in the exact layout of ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3).

HDF5 behind a 512-byte MATLAB header (userblock), arrays stored with MATLAB's column-major axes
(so h5py sees them reversed), and per-frame scene names as object references into ``#refs#``.
Every pixel has a closed-form value, so a reader can be checked pixel-exactly.
"""
from __future__ import annotations

import h5py
import numpy as np

H, W = 480, 640


def rgb_of(i: int) -> np.ndarray:
    """(480, 640, 3) uint8: channel c at row y, column x is (x + 3y + 70c + 11i) mod 256."""
    y, x, c = np.meshgrid(np.arange(H), np.arange(W), np.arange(3), indexing="ij")
    return ((x + 3 * y + 70 * c + 11 * i) % 256).astype(np.uint8)


def filled_of(i: int) -> np.ndarray:
    """(480, 640) float32 metres: 0.5 + 0.01 i + 4 x / 640 + 2 y / 480 — rises to the right and down."""
    y, x = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    return (0.5 + 0.01 * i + 4.0 * x / W + 2.0 * y / H).astype(np.float32)


RAW_OFFSET = 0.25  # metres: raw and filled must differ clearly wherever both are measured, or a swap goes unseen
HOLE_ROWS, HOLE_COLS = 96, 128  # a missing block in the top-left corner, a fifth of the frame each way


def raw_of(i: int) -> np.ndarray:
    """The filled map plus ``RAW_OFFSET``, with holes (0) where (x + y + i) mod 7 == 0 (scattered: averaged
    over when resized) and in the top-left ``HOLE_ROWS`` x ``HOLE_COLS`` block (whole cells: stay holes)."""
    y, x = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    hole = ((x + y + i) % 7 == 0) | ((y < HOLE_ROWS) & (x < HOLE_COLS))
    return np.where(hole, 0.0, filled_of(i) + RAW_OFFSET).astype(np.float32)


def write_labeled(path, n: int = 5, *, drop: str | None = None, bad_shape: str | None = None) -> None:
    rgb = np.stack([rgb_of(i) for i in range(n)])
    filled = np.stack([filled_of(i) for i in range(n)])
    raw = np.stack([raw_of(i) for i in range(n)])
    data = {
        "images": rgb.transpose(0, 3, 2, 1),  # (N, H, W, 3) → MATLAB's order as h5py shows it: (N, 3, W, H)
        "depths": filled.transpose(0, 2, 1),
        "rawDepths": raw.transpose(0, 2, 1),
    }
    if bad_shape:
        data[bad_shape] = data[bad_shape][:, :-1]
    with h5py.File(path, "w", userblock_size=512) as f:
        for key, value in data.items():
            if key != drop:
                f.create_dataset(key, data=value)
        refs = f.create_group("#refs#")
        names = []
        for i in range(n):
            chars = np.array([[ord(c)] for c in f"scene_{i:04d}"], dtype=np.uint16)  # MATLAB char array (L, 1)
            names.append(refs.create_dataset(f"s{i}", data=chars).ref)
        f.create_dataset("scenes", data=np.array([names], dtype=h5py.ref_dtype))  # (1, N) references
    with open(path, "r+b") as f:  # MATLAB's text header in the userblock
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 .")


def write_damaged(path, n: int = 1449) -> None:
    """A labeled file of ``n`` frames (the real file's 1449 by default, so the official split's indices all exist)
    whose layout is right and whose every compressed RGB chunk is damaged on disk, as a cut or corrupted download
    leaves it: MATLAB v7.3 stores its large arrays deflated, one frame per chunk here. The frames are black and
    written as one pre-compressed chunk each, and the depth maps are never written (HDF5 reads them as 0, missing),
    so the file stays ~1.5 MB; 16 bytes in the middle of each RGB chunk are then overwritten in the file itself."""
    import zlib

    black = zlib.compress(np.zeros((3, W, H), np.uint8).tobytes(), 9)
    with h5py.File(path, "w", userblock_size=512) as f:
        images = f.create_dataset("images", (n, 3, W, H), np.uint8, chunks=(1, 3, W, H), compression="gzip")
        for key in ("depths", "rawDepths"):
            f.create_dataset(key, (n, W, H), np.float32, chunks=(1, W, H), compression="gzip")
        for i in range(n):
            images.id.write_direct_chunk((i, 0, 0, 0), black)
        chunks = [images.id.get_chunk_info(i) for i in range(n)]
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 .")
        for c in chunks:  # byte_offset is the chunk's place in the file (the userblock included)
            f.seek(c.byte_offset + c.size // 2)
            f.write(b"\xff" * 16)
