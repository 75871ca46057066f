"""``python -m depthbench.predict MODEL_URI IMAGE... [--out DIR]``: a logged model on your own photos.

Each image (JPEG, PNG, up to ``MAX_PIXELS``) is resized whole to the models' 304x228 input with the training
frames' resampling (``data.preprocess.resize_rgb``: no crop, so an image that is not 4:3 is stretched
as a 640x480 frame would not be), the 74x55 prediction is upsampled bilinearly back to the image's
size, and ``<out>/<stem>_depth.png`` (colour-mapped, near = bright) and ``<out>/<stem>_depth.npy``
(float32, the run's depth units: relative to the farthest point under ``per_image_max``) are written.

Names never collide (``output_names``): images from several folders keep their folders below the inputs' common
folder (``a/room.jpg`` and ``b/room.jpg`` → ``<out>/a/room_depth.png`` and ``<out>/b/room_depth.png``), two images of
one folder with the same stem keep their suffix (``room.jpg``, ``room.png`` → ``room_jpg_depth.png``,
``room_png_depth.png``), and a file given twice is predicted once.

Only a code-free model (torch.export's pt2, what every depthbench run logs) is loaded; a pickled one, or one with
code paths, runs its code as it loads and is refused unless ``--trust-model-code`` (``tracking.load_model``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from depthbench import command
from depthbench.data import images
from depthbench.data.preprocess import resize_rgb
from depthbench.figures import DEPTH_CMAP
from depthbench.tracking import TRUST_HELP, load_model, ready_model_uri, resolve_uri
from depthbench.console import bar_disabled

__all__ = ["main", "check_image", "read_image", "predict_depth", "output_names", "INPUT_SIZE", "MAX_PIXELS"]

INPUT_SIZE = (228, 304)  # what every depthbench model takes (data.input_size)
# a photo claiming more pixels is refused before decoding (images.opened): its depth map, upsampled to its size, saved
# and colour-mapped, costs about 50 bytes a pixel, ~3 GB here; a 48 MP phone photo passes
MAX_PIXELS = 64_000_000


def _opened(path: Path):
    bound = f"{MAX_PIXELS // 10**6} MP: about 50 bytes a pixel while its depth is upsampled, saved and colour-mapped"
    return images.opened(path, str(path), MAX_PIXELS, bound, "pass JPEG or PNG files that exist and open in an image "
                         "viewer, at most that large (downscale a larger photo first: the model sees it at 304x228 "
                         "anyway)")


def check_image(path: Path) -> None:
    """Its header read and its size checked, nothing decoded: every image is checked so before the model loads."""
    with _opened(path):
        pass


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB, or a DepthbenchError naming the file; one too large is refused before decoding."""
    with _opened(path) as img:
        return np.array(img.convert("RGB"))


@torch.no_grad()
def predict_depth(model, rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth for one (H, W, 3) uint8 image: resized as the training frames were, predicted,
    upsampled back to (H, W)."""
    x = resize_rgb(rgb[None], INPUT_SIZE).float() / 255
    depth = model(x)
    return F.interpolate(depth, size=rgb.shape[:2], mode="bilinear", align_corners=False)[0, 0].numpy()


def output_names(paths: list[Path]) -> dict[Path, Path]:
    """Each image (once, as first given) → its outputs' name without ``_depth.png``, relative to ``--out``: its path
    below the images' common folder, without its suffix unless another image of that folder has the same stem."""
    files = {}  # resolved → as given: a file named twice (room.jpg, ./room.jpg) is one image
    for p in paths:
        files.setdefault(Path(p).resolve(), Path(p))
    root = Path(os.path.commonpath([f.parent for f in files]))
    stems = [f.relative_to(root).with_suffix("") for f in files]
    return {given: stem.with_name(f"{stem.name}_{f.suffix.lstrip('.')}") if stems.count(stem) > 1 else stem
            for (f, given), stem in zip(files.items(), stems)}


def _write(depth: np.ndarray, out: Path, stem: Path) -> tuple[Path, Path]:
    png, npy = out / f"{stem}_depth.png", out / f"{stem}_depth.npy"
    png.parent.mkdir(parents=True, exist_ok=True)
    np.save(npy, depth.astype(np.float32))
    lo, hi = float(depth.min()), float(depth.max())
    plt.imsave(png, (depth - lo) / max(hi - lo, 1e-12), cmap=DEPTH_CMAP, vmin=0, vmax=1)  # one pixel per image pixel
    return png, npy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.predict", description=__doc__.split("\n\n")[0])
    parser.add_argument("model_uri", help="runs:/<run id>/model, models:/<name>@best, or models:/<model id>")
    parser.add_argument("images", nargs="+", type=Path, help="JPEG or PNG files, up to 64 MP")
    parser.add_argument("--out", type=Path, default=Path("predictions"), help="output folder (default: predictions/)")
    parser.add_argument("--tracking-uri", help="MLflow store the URI refers to (default: $MLFLOW_TRACKING_URI, "
                                               "else ./mlflow.db)")
    parser.add_argument("--trust-model-code", action="store_true", help=TRUST_HELP)
    return command.run(parser, _predict, argv)


def _predict(args) -> None:
    names = output_names(args.images)
    for path in names:  # every file checked before the model loads
        check_image(path)
    uri = resolve_uri(args.tracking_uri)
    model = load_model(ready_model_uri(args.model_uri, uri), uri, args.trust_model_code)  # READY, never cut off
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in tqdm(names, desc="predict", unit="image", disable=bar_disabled()):  # one image in memory at once
        written.append((path, *_write(predict_depth(model, read_image(path)), args.out, names[path])))
    for path, png, npy in written:
        print(f"{path}: {png} {npy}")

if __name__ == "__main__":
    sys.exit(main())
