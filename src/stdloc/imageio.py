"""Image files as they are displayed: the one place where stdloc opens an image.

Phones and many cameras store a photo in the sensor's orientation and an EXIF tag that says
how to turn it for display. Every reader here applies that tag (``ImageOps.exif_transpose``),
so mapping (feature targets, SIFT triangulation, point colours), localization, the SIFT + PnP
baseline, dataset readers and the service see one image of one size. ``tests/test_map_errors``
checks that no other module calls ``Image.open``.
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from collections.abc import Iterator

import numpy as np
from PIL import Image, ImageOps

__all__ = ["EXIF_ORIENTATION", "has_alpha", "image_size", "open_unoriented", "opened",
           "orient", "read_image", "read_rgb"]

#: The EXIF tag that says how a stored image is turned for display.
EXIF_ORIENTATION = 0x0112

#: EXIF orientations that swap width and height (rotations by 90 / 270 degrees).
_SWAPPING_ORIENTATIONS = (5, 6, 7, 8)

Source = str | os.PathLike[str] | bytes


def open_unoriented(source: Source, *, bomb_check: bool = True) -> Image.Image:
    """The image file (a path or its bytes) opened lazily, as stored: its header (size,
    format, EXIF) is read, its pixels are not. For callers that check the header before
    decoding (the service); pass it through :func:`orient` before using the pixels.
    ``bomb_check=False`` silences PIL's decompression-bomb warning (the caller bounds the
    size itself)."""
    fp = io.BytesIO(source) if isinstance(source, bytes) else source
    if bomb_check:
        return Image.open(fp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        return Image.open(fp)


def orient(im: Image.Image) -> Image.Image:
    """``im`` decoded and turned as its EXIF orientation says (a no-op without the tag)."""
    im.load()
    return ImageOps.exif_transpose(im)


@contextlib.contextmanager
def opened(source: Source) -> Iterator[Image.Image]:
    """The image (a path or its bytes) decoded and turned for display; closed on exit."""
    with open_unoriented(source) as im:
        yield orient(im)


def read_image(source: Source, mode: str = "RGB") -> np.ndarray:
    """The image as displayed, converted to PIL ``mode`` (``"RGB"``: # [H, W, 3] uint8,
    ``"L"``: # [H, W] uint8, ``"RGBA"``: # [H, W, 4] uint8)."""
    with opened(source) as im:
        return np.asarray(im if im.mode == mode else im.convert(mode))


def read_rgb(source: Source) -> np.ndarray:
    """The image as displayed, RGB uint8 # [H, W, 3]: EXIF orientation applied, grey and
    palette images converted."""
    return read_image(source, "RGB")


def image_size(source: Source) -> tuple[int, int]:
    """``(width, height)`` of the image as displayed, read from its header."""
    with open_unoriented(source) as im:
        width, height = im.size
        if im.getexif().get(EXIF_ORIENTATION, 1) in _SWAPPING_ORIENTATIONS:
            width, height = height, width
    return width, height


def has_alpha(source: Source) -> bool:
    """Whether the image has an alpha channel (or a transparent palette entry)."""
    with open_unoriented(source) as im:
        return im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
