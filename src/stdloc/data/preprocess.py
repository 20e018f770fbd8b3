"""Image preprocessing for mapping: CLAHE, validity masks, derived-image caches.

* **CLAHE** (contrast-limited adaptive histogram equalisation, Zuiderveld 1994), which the
  paper applies against illumination changes: :func:`clahe_rgb` equalises the *luminance* only
  (CIE L*a*b* ``L``, with ``skimage.exposure.equalize_adapthist``), so hues are kept. The
  defaults match the official preprocessing's OpenCV CLAHE (``clipLimit=2.0`` on an 8x8 tile
  grid, 256 bins): skimage's normalised clip limit is OpenCV's divided by the bin count.
  :func:`apply_clahe` writes the equalised images as PNGs into a cache folder and returns
  frames pointing at them.
* **Masks** made by any segmenter (e.g. Mask2Former for people, cars and sky): one image per
  frame in a masks folder, named like the image with ``.png`` appended (COLMAP's mask
  convention, ``a/b.jpg`` -> ``a/b.jpg.png``) or with its extension replaced by ``.png``
  (``a/b.png``). **White (any nonzero value) = valid pixel, zero = excluded.** Masks belong to
  the image the frame points to (after undistortion or compositing) and must have its size.
  :func:`attach_masks` sets ``Frame.mask_path``; :func:`load_mask` reads one as a boolean
  tensor at any resolution (nearest neighbour, pixel centres aligned).

Derived images (CLAHE output, composited RGBA) are cached by :func:`cached_image_transform`:
an ``index.json`` beside them records each output's source file (path, size, modification
time) and the transform's key, so reruns reuse what is up to date and redo the rest.
"""

from __future__ import annotations

import io
import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

from stdloc.atomic import atomic_write, atomic_write_json
from stdloc.data.frames import Frame
from stdloc.imageio import opened, read_rgb
from stdloc.progress import progress_bar

if TYPE_CHECKING:
    import torch

__all__ = [
    "CLAHE_CLIP_LIMIT",
    "CLAHE_TILES",
    "apply_clahe",
    "attach_masks",
    "cached_image_transform",
    "clahe_rgb",
    "find_mask",
    "load_mask",
    "write_png",
]

logger = logging.getLogger(__name__)

#: skimage clip limit equal to OpenCV's ``clipLimit=2.0`` with 256 bins (2 / 256).
CLAHE_CLIP_LIMIT = 2.0 / 256.0
#: Tiles per image side (OpenCV's default ``tileGridSize=(8, 8)``).
CLAHE_TILES = 8
_INDEX = "index.json"
_INDEX_VERSION = 1


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB(A) uint8 array # [H, W, 3|4] as a PNG atomically."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", compress_level=3)
    return atomic_write(path, lambda f: f.write(buf.getvalue()))


def clahe_rgb(rgb: np.ndarray, *, clip_limit: float = CLAHE_CLIP_LIMIT,
              tiles: int = CLAHE_TILES) -> np.ndarray:
    """CLAHE on the luminance of an RGB image.

    Args:
        rgb: image, uint8 or float in [0, 1]. # [H, W, 3]
        clip_limit: skimage's normalised clip limit (see :data:`CLAHE_CLIP_LIMIT`).
        tiles: tiles per image side (kernel size ``ceil(H / tiles) x ceil(W / tiles)``).

    Returns:
        The equalised image, uint8. # [H, W, 3]
    """
    from skimage.color import lab2rgb, rgb2lab
    from skimage.exposure import equalize_adapthist

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"clahe_rgb expects an RGB image [H, W, 3], got {rgb.shape}")
    img = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
    H, W = img.shape[:2]
    lab = rgb2lab(img)
    kernel = (max(1, -(-H // tiles)), max(1, -(-W // tiles)))
    L = equalize_adapthist(np.clip(lab[..., 0] / 100.0, 0.0, 1.0), kernel_size=kernel,
                           clip_limit=clip_limit, nbins=256)
    lab[..., 0] = L * 100.0
    out = np.clip(lab2rgb(lab), 0.0, 1.0)
    return np.round(out * 255.0).astype(np.uint8)


def _png_name(name: str) -> str:
    p = PurePosixPath(name)
    return str(p if p.suffix.lower() == ".png" else p.with_suffix(".png"))


def _source_stamp(path: Path) -> dict:
    st = path.stat()
    return {"source": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def cached_image_transform(
    frames: Sequence[Frame],
    out_dir: str | os.PathLike,
    transform: Callable[[Path], np.ndarray],
    key: str,
    *,
    select: Callable[[Frame], bool] | None = None,
    desc: str = "preprocessing",
) -> list[Frame]:
    """Apply ``transform`` to frames' images, cached as PNGs under ``out_dir``.

    Output of frame ``a/b.jpg`` is ``out_dir/a/b.png`` (written atomically); ``out_dir/index.json``
    records, per frame name, the source file stamp and ``key``. An output whose record matches
    is reused.

    Args:
        frames: the frames (order kept).
        out_dir: cache folder.
        transform: source image path -> uint8 RGB image # [H, W, 3] of the same size.
        key: identifies the transform and its parameters (a change invalidates the cache).
        select: only frames for which this is true are transformed (others are kept as
            they are); default all.
        desc: progress-bar label.

    Returns:
        The frames with ``image_path`` pointing to the outputs.
    """
    out_dir = Path(out_dir).absolute()
    index_path = out_dir / _INDEX
    try:
        index = json.loads(index_path.read_text())
        entries = index["entries"] if index.get("version") == _INDEX_VERSION else {}
    except (OSError, ValueError, KeyError, TypeError):
        entries = {}
    todo = [f for f in frames if select is None or select(f)]
    outputs = {f.name: out_dir / _png_name(f.name) for f in todo}
    if len(set(outputs.values())) != len(outputs):
        raise ValueError(f"frames map to the same output file in {out_dir} (names differing "
                         "only by extension)")
    done = 0
    for frame in progress_bar(todo, desc=desc, unit="image"):
        stamp = {**_source_stamp(frame.image_path), "key": key}
        out = outputs[frame.name]
        if entries.get(frame.name) == stamp and out.is_file():
            continue
        rgb = transform(frame.image_path)
        frame.camera.check_image_size(rgb.shape[1], rgb.shape[0], f"{desc} output of "
                                                                   f"{frame.image_path}")
        write_png(out, rgb)
        entries[frame.name] = stamp
        done += 1
    if done or not index_path.is_file():
        atomic_write_json(index_path, {"version": _INDEX_VERSION, "entries": entries})
    logger.info("%s: %d image(s) written, %d reused, in %s", desc, done, len(todo) - done,
                out_dir)
    return [replace(f, image_path=outputs[f.name]) if f.name in outputs else f for f in frames]


def apply_clahe(frames: Sequence[Frame], out_dir: str | os.PathLike, *,
                clip_limit: float = CLAHE_CLIP_LIMIT, tiles: int = CLAHE_TILES) -> list[Frame]:
    """CLAHE every frame's image (:func:`clahe_rgb`) into ``out_dir``; frames point there.

    Query (test) frames are equalised too: the localizer must see queries as the map saw its
    images.
    """
    key = f"clahe-luminance:clip={clip_limit!r}:tiles={tiles}"
    return cached_image_transform(
        frames, out_dir, lambda p: clahe_rgb(read_rgb(p), clip_limit=clip_limit, tiles=tiles),
        key, desc="CLAHE")


def find_mask(masks_dir: str | os.PathLike, name: str) -> Path | None:
    """The mask file of image ``name`` in ``masks_dir`` (``name + '.png'``, then ``name`` with
    its extension replaced by ``.png``), or None."""
    masks_dir = Path(masks_dir)
    for cand in (masks_dir / f"{name}.png", masks_dir / _png_name(name)):
        if cand.is_file():
            return cand
    return None


def attach_masks(frames: Sequence[Frame], masks_dir: str | os.PathLike) -> list[Frame]:
    """Set ``mask_path`` of every frame from ``masks_dir`` (see the module docstring).

    Raises:
        FileNotFoundError: ``masks_dir`` does not exist, or a frame has no mask (the message
            names the files looked for and how many frames lack one).
    """
    masks_dir = Path(masks_dir).absolute()
    if not masks_dir.is_dir():
        raise FileNotFoundError(f"masks folder {masks_dir} does not exist")
    out, lacking = [], []
    for f in frames:
        path = find_mask(masks_dir, f.name)
        if path is None:
            lacking.append(f)
        out.append(replace(f, mask_path=path))
    if lacking:
        f = lacking[0]
        raise FileNotFoundError(
            f"no mask for image {f.name!r}: expected {masks_dir / (f.name + '.png')} or "
            f"{masks_dir / _png_name(f.name)} ({len(lacking)} of {len(frames)} frames lack one)")
    logger.info("attached %d masks from %s", len(out), masks_dir)
    return out


def load_mask(frame: Frame, size: tuple[int, int] | None = None) -> torch.Tensor:
    """The validity mask of ``frame`` as a bool tensor # [H, W] (True = valid pixel).

    Args:
        frame: a frame; without ``mask_path`` every pixel is valid.
        size: ``(width, height)`` to resize to (nearest neighbour with pixel centres aligned,
            ``nearest-exact``), e.g. the working resolution of ``frame.camera.rescaled``;
            default the image's native size.

    Returns:
        ``mask`` with ``H, W = size[1], size[0]``; nonzero mask pixels (in any channel) are
        True.

    Raises:
        ValueError: the mask's size is not the frame's image size.
    """
    import torch  # here, so that reading datasets does not import torch

    W0, H0 = frame.camera.width, frame.camera.height
    W, H = size if size is not None else (W0, H0)
    if frame.mask_path is None:
        return torch.ones(int(H), int(W), dtype=torch.bool)
    with opened(frame.mask_path) as im:
        if im.size != (W0, H0):
            raise ValueError(f"mask {frame.mask_path} is {im.size[0]}x{im.size[1]} pixels but "
                             f"its image {frame.name!r} is {W0}x{H0}")
        if im.mode in ("1", "L", "I", "I;16", "F"):
            valid = np.asarray(im) != 0
        else:
            valid = np.asarray(im.convert("RGB")).any(axis=-1)
    mask = torch.from_numpy(np.ascontiguousarray(valid))
    if (W, H) != (W0, H0):
        mask = torch.nn.functional.interpolate(mask[None, None].float(), size=(int(H), int(W)),
                                               mode="nearest-exact")[0, 0] > 0.5
    return mask
