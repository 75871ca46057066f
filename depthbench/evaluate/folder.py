"""A folder of predictions: one file per test frame, named by the frame's id (``test_00000``, as the frame cache names
it), either ``.npy`` (float depth in metres) or a 16-bit ``.png`` (millimetres, the NYU and KITTI toolkits'
convention), at the frame's full size or on the models' output grid.

``read`` checks the whole folder before anything is scored or logged (missing, extra or doubled frames, shapes,
non-finite or non-positive depth, units a thousand times off) and raises one DepthbenchError naming the files;
``write`` writes a model's predictions in the same layout (``.npy`` float32 metres on the output grid), so reading
them back gives the same array, bit for bit.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from depthbench.data import images
from depthbench.errors import DepthbenchError

__all__ = ["frame_id", "read", "write", "digest", "SUFFIXES", "UNITS_FACTOR"]

SUFFIXES = (".npy", ".png")
UNITS_FACTOR = 30.0  # a folder whose median depth is this many times off the ground truth's is in the wrong units
SHOWN = 5  # files named in a message; the rest are counted
# a PNG claiming more pixels than this many frames is refused before decoding (images.opened); between a frame and
# this, its shape is named with the others' problems, still undecoded
PNG_BOUND = 4


def frame_id(index: int, split: str = "test") -> str:
    return f"{split}_{int(index):05d}"


def _names(paths) -> str:
    paths = sorted(str(p) for p in paths)
    more = f" and {len(paths) - SHOWN} more" if len(paths) > SHOWN else ""
    return ", ".join(paths[:SHOWN]) + more


def _files(folder: Path, indices) -> dict[int, Path]:
    """Each test frame's prediction file; missing, doubled and extra files refused."""
    expected = {frame_id(i): int(i) for i in indices}
    found: dict[str, list[Path]] = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in SUFFIXES:
            found.setdefault(p.stem, []).append(p)
    missing = [f"{folder / s}.npy" for s in expected if s not in found]
    doubled = [p for s, ps in found.items() if s in expected and len(ps) > 1 for p in ps]
    extra = [p for s, ps in found.items() if s not in expected for p in ps]
    problems = []
    if missing:
        problems.append(f"{len(missing)} of the {len(expected)} test frames have no prediction file "
                        f"({_names(missing)}; .png is read too): write one file per frame the data source gives, named "
                        f"test_NNNNN by its index, or score fewer frames with data.test_limit=N")
    if doubled:
        problems.append(f"{len(doubled)} files give a frame twice ({_names(doubled)}): keep one of .npy and .png")
    if extra:
        problems.append(f"{len(extra)} files name no test frame of this data source ({_names(extra)}): the folder was "
                        f"written for another split or test set; remove them, or choose the data (data=..., "
                        f"data.test_limit, data.source.test_size) it was written for")
    if problems:
        raise DepthbenchError(f"the predictions folder {folder} does not match the {len(expected)} test frames: "
                              + "; ".join(problems) + ".")
    return {expected[s]: ps[0] for s, ps in found.items()}


def _npy(path: Path) -> np.ndarray:
    """A .npy file mapped, not read: its header gives shape and dtype, its values are paged in when copied."""
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DepthbenchError(f"cannot read {path} as a .npy array ({e}): save each prediction with "
                              f"numpy.save(path, depth.astype(numpy.float32)).") from None
    if not np.issubdtype(a.dtype, np.floating):
        raise DepthbenchError(f"{path} holds {a.dtype} values: a .npy prediction is float depth in metres "
                              f"(depth.astype(numpy.float32)); integer millimetres go in a 16-bit .png.")
    return a[0] if a.ndim == 3 and a.shape[0] == 1 else a


def _png(path: Path, frame: tuple[int, int]):
    """The PNG opened, its size checked against ``PNG_BOUND`` frames before anything is decoded."""
    return images.opened(path, str(path), PNG_BOUND * frame[0] * frame[1],
                         f"{PNG_BOUND} times a {frame[0]}x{frame[1]} frame",
                         "write 16-bit grayscale PNGs of millimetres at the frame's size or the output grid's, or "
                         ".npy float32 metres")


def _mode_checked(img, path: Path):
    """``img`` if its header says 16-bit grayscale (what a millimetre PNG is), else the DepthbenchError saying so."""
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise DepthbenchError(f"{path} is a {img.mode} PNG, not 16-bit grayscale: a .png prediction holds millimetres "
                              f"as uint16 (PIL.Image.fromarray(mm.astype(numpy.uint16))); 8-bit PNGs cannot hold depth "
                              f"to the millimetre.")
    return img


def _shape(path: Path, frame: tuple[int, int]) -> tuple[int, ...]:
    """A file's (H, W) from its header alone (a .npy's (1, H, W) counts as (H, W)); its type checked there too."""
    if path.suffix.lower() == ".npy":
        return tuple(_npy(path).shape)
    with _png(path, frame) as img:
        return _mode_checked(img, path).height, img.width


def _load(path: Path, frame: tuple[int, int]) -> np.ndarray:
    """One file as float32 metres (its shape already checked by ``_shape``), or a DepthbenchError naming it."""
    if path.suffix.lower() == ".npy":
        return np.array(_npy(path), dtype=np.float32)
    with _png(path, frame) as img:
        a = np.array(_mode_checked(img, path))
    return (a.astype(np.float64) / 1000.0).astype(np.float32)


def read(folder: Path, indices, grid: tuple[int, int], frame: tuple[int, int], gt_median: float,
         relative: bool = False) -> torch.Tensor:
    """(N, 1, h, w) float32 metres, the frames in ``indices`` order, all at ``grid`` or all at ``frame`` size.

    Every file's shape is read from its header first, and the files are then read one at a time into the one
    array returned: memory holds that array and one file, never a file of a size no frame has.
    ``gt_median`` (metres, the test ground truth's) catches wrong units; ``relative`` skips that check, for
    predictions known only up to scale that are only to be read under an alignment."""
    folder = Path(folder)
    files = _files(folder, indices)
    grid, frame = tuple(grid), tuple(frame)
    problems = {"shape": [], "nonfinite": [], "nonpositive": []}
    shapes = {int(i): _shape(files[int(i)], frame) for i in indices}
    for i, shape in shapes.items():
        if shape not in (grid, frame):
            problems["shape"].append(f"{files[i]} {shape}")
    kept = set(shapes.values())
    pred = None
    if not problems["shape"] and len(kept) == 1:
        pred = torch.empty((len(shapes), 1, *kept.pop()), dtype=torch.float32)
        for k, i in enumerate(int(i) for i in indices):
            a = _load(files[i], frame)
            if not np.isfinite(a).all():
                problems["nonfinite"].append(files[i])
            elif (a <= 0).any():
                problems["nonpositive"].append(files[i])
            pred[k, 0] = torch.from_numpy(a)
    messages = []
    if problems["shape"]:
        messages.append(f"{len(problems['shape'])} files have the wrong shape ({_names(problems['shape'])}): each "
                        f"prediction is (H, W) at the frame's size {frame} or the output grid {grid}")
    if problems["nonfinite"]:
        messages.append(f"{len(problems['nonfinite'])} files hold NaN or inf ({_names(problems['nonfinite'])}): "
                        f"replace them by a depth (the model's, or a constant)")
    if problems["nonpositive"]:
        messages.append(f"{len(problems['nonpositive'])} files hold zero or negative depths "
                        f"({_names(problems['nonpositive'])}): a prediction has a positive depth at every pixel (0 "
                        f"means missing in ground truth, not in a prediction)")
    if not messages and pred is None:
        messages.append(f"the files mix the frame's size {frame} and the output grid {grid}: write them "
                        f"all at one of the two")
    if messages:
        raise DepthbenchError(f"the predictions in {folder} cannot be scored: " + "; ".join(messages) + ".")
    median = float(pred.median())
    ratio = median / gt_median
    if not relative and not 1 / UNITS_FACTOR < ratio < UNITS_FACTOR:
        hint = ("millimetres (divide by 1000)" if 300 < ratio < 3000 else
                "normalised or relative depth" if ratio < 1 else "another unit")
        raise DepthbenchError(
            f"the predictions in {folder} have a median depth of {median:.4g}, {ratio:.3g} times the test ground "
            f"truth's {gt_median:.4g} m: they look like {hint}, not metres. Convert them to metres (.npy) or "
            f"millimetres (16-bit .png); or, for depth known only up to scale, pass --relative and read the aligned "
            f"variants (align_median, align_lsq_*).")
    return pred


def write(folder: Path, pred_m: torch.Tensor, indices) -> list[Path]:
    """``<folder>/test_NNNNN.npy``: each frame's (h, w) float32 metres."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        stale = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES]
    except OSError as e:
        raise DepthbenchError(f"--write-predictions {folder}: cannot create or list it ({e.strerror or e}): "
                              f"choose a writable folder.") from None
    if stale:
        raise DepthbenchError(f"--write-predictions {folder} already holds predictions ({_names(stale)}): choose an "
                              f"empty or new folder, so that no frame of another run is mixed in.")
    paths = []
    for k, i in enumerate(indices):
        path = folder / f"{frame_id(i)}.npy"
        np.save(path, pred_m[k, 0].numpy().astype(np.float32))
        paths.append(path)
    return paths


def digest(folder: Path, indices) -> str:
    """16 hex digits of SHA-256 over the prediction files' names and bytes, in frame order (the dataset's digest)."""
    h = hashlib.sha256()
    for path in (_files(Path(folder), indices)[int(i)] for i in indices):
        h.update(path.name.encode() + b"\0")
        with open(path, "rb") as f:  # a MiB at a time: a file is never held whole
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]
