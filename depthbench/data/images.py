"""The one way depthbench opens an image file (a prediction PNG, a DenseDepth frame, a photo to predict on): its size
is read from the header and checked against a bound before a single pixel is decoded.

A PNG of a few hundred kilobytes can claim 20,000 x 20,000 pixels, all zeros deflated a thousand to one (a
decompression bomb): decoding it takes 400 MB to gigabytes before any check on the array could refuse it. PIL's
``Image.open`` reads only the header, so ``.size`` is known first; PIL's own guard (``Image.MAX_IMAGE_PIXELS``, 89 M
pixels: a warning, an error past twice that) is far above what any frame here has, and its warning alone would let
the decoding go on. Both end here in one sentence naming the file, the size it claims and the bound.
"""
from __future__ import annotations

import io
import re
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from depthbench.errors import DepthbenchError

__all__ = ["opened"]


@contextmanager
def opened(source: str | Path | bytes, name: str, max_pixels: int, bound: str, fix: str) -> Iterator:
    """PIL's image of ``source`` (a path, or the bytes of a file inside a zip), its header read and nothing decoded,
    for the caller to decode inside the ``with``; refused before that when it claims more than ``max_pixels`` pixels
    (``bound`` says where that number comes from: "4 times a 480x640 frame"). Anything PIL raises inside the ``with``
    (not an image, a truncated or damaged file, its own bomb guard) is a DepthbenchError naming ``name``, then
    ``fix``."""
    from PIL import Image

    def bomb(size: str) -> DepthbenchError:
        return DepthbenchError(
            f"{name} claims {size} pixels, more than the {max_pixels:,} ({bound}) depthbench decodes: it was refused "
            f"before decoding (a small file that decodes that large is a decompression bomb, or not the file meant); "
            f"{fix}.")

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)  # PIL would warn, then decode it anyway
            with Image.open(io.BytesIO(source) if isinstance(source, bytes) else source) as img:
                width, height = img.size
                if width * height > max_pixels:
                    raise bomb(f"{width} x {height} = {width * height:,}")
                yield img
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:  # past PIL's own limit, in open
        claimed = re.search(r"\((\d+) pixels\)", str(e))
        raise bomb(f"{int(claimed[1]):,}" if claimed else "more") from None
    except (OSError, ValueError, SyntaxError, EOFError) as e:  # PIL's UnidentifiedImageError is an OSError
        raise DepthbenchError(f"cannot read {name} as an image ({type(e).__name__}: {e}): {fix}.") from None
