"""The room's textures: scikit-image photographs packed into a mip-mapped atlas, and its lookups."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

__all__ = ["TEXTURE_IMAGES"]

#: scikit-image sample images used as textures; all ship inside the wheel (no download).
TEXTURE_IMAGES: tuple[str, ...] = (
    "astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "stereo_motorcycle",
    "brick", "grass", "gravel", "camera", "coins", "moon", "page", "text",
)

_MAX_TEXTURE_SIDE = 512  # level-0 texture size cap (pixels)
_MIN_MIP_SIDE = 4  # stop the mip chain before a side drops below this


@dataclass(frozen=True, eq=False)
class _TextureAtlas:
    """All mip levels of all texture images in one flat texel array.

    Attributes:
        texels: every level of every image, row-major, concatenated. # [T, 3] float32
        offset: start of level ``l`` of image ``i`` in ``texels``. # [I, L] int64
        width: level widths (levels past an image's last are copies of it). # [I, L] int64
        height: level heights. # [I, L] int64
        num_levels: number of real levels per image. # [I] int64
        size0: level-0 ``(width, height)``. # [I, 2] float64
        gray: whether the source photograph is grey-level. # [I] bool
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    num_levels: np.ndarray
    size0: np.ndarray
    gray: np.ndarray


def _load_photo(name: str) -> tuple[np.ndarray, bool]:
    """Load one scikit-image sample as float32 RGB [h, w, 3] in [0, 1] and its grey flag."""
    import skimage.data

    try:
        img = getattr(skimage.data, name)()
    except Exception as err:  # a sample that needs a download, or a changed skimage
        raise RuntimeError(f"scikit-image sample image {name!r} could not be loaded offline: "
                           f"{err}") from err
    if isinstance(img, tuple):  # stereo_motorcycle -> (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    gray = img.ndim == 2
    pil = Image.fromarray(img.astype(np.uint8)).convert("RGB")
    scale = _MAX_TEXTURE_SIDE / max(pil.size)
    if scale < 1.0:
        pil = pil.resize((max(1, round(pil.width * scale)), max(1, round(pil.height * scale))),
                         Image.Resampling.LANCZOS)
    rgb = np.asarray(pil, dtype=np.float32) / 255.0
    if gray:  # stretch contrast: several grey samples (moon) are dull
        lo, hi = np.percentile(rgb[..., 0], [1.0, 99.0])
        rgb = np.clip((rgb - lo) / max(hi - lo, 1e-3), 0.0, 1.0)
    return rgb, gray


def _mip_chain(img: np.ndarray) -> list[np.ndarray]:
    """Box-filtered mip levels of ``img`` [h, w, 3], level 0 first."""
    levels = [img]
    while min(levels[-1].shape[:2]) // 2 >= _MIN_MIP_SIDE:
        prev = levels[-1]
        h, w = prev.shape[0] // 2 * 2, prev.shape[1] // 2 * 2
        p = prev[:h, :w]
        levels.append(0.25 * (p[0::2, 0::2] + p[1::2, 0::2] + p[0::2, 1::2] + p[1::2, 1::2]))
    return levels


def _build_atlas(names: tuple[str, ...]) -> _TextureAtlas:
    """Load ``names`` and pack their mip chains into one :class:`_TextureAtlas`."""
    photos = [_load_photo(n) for n in names]
    chains = [_mip_chain(img) for img, _ in photos]
    num_levels = np.array([len(c) for c in chains], dtype=np.int64)
    L = int(num_levels.max())
    offset = np.zeros((len(chains), L), dtype=np.int64)
    width = np.zeros_like(offset)
    height = np.zeros_like(offset)
    blocks, start = [], 0
    for i, chain in enumerate(chains):
        for lvl in range(L):
            if lvl < len(chain):
                h, w = chain[lvl].shape[:2]
                offset[i, lvl], width[i, lvl], height[i, lvl] = start, w, h
                blocks.append(chain[lvl].reshape(-1, 3))
                start += h * w
            else:
                offset[i, lvl], width[i, lvl], height[i, lvl] = (
                    offset[i, lvl - 1], width[i, lvl - 1], height[i, lvl - 1])
    size0 = np.array([[c[0].shape[1], c[0].shape[0]] for c in chains], dtype=np.float64)
    return _TextureAtlas(np.concatenate(blocks).astype(np.float32), offset, width, height,
                         num_levels, size0, np.array([g for _, g in photos]))


def _sample_level(atlas: _TextureAtlas, img: np.ndarray, lvl: np.ndarray, x: np.ndarray,
                  y: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Bilinear lookup at one mip level, clamped to a crop window.

    Args:
        atlas: the textures.
        img: image index per sample. # [N]
        lvl: mip level per sample. # [N]
        x: level-0 continuous texel x (texel edges at integers, centres at +0.5). # [N]
        y: level-0 continuous texel y. # [N]
        box: level-0 crop window ``(x0, y0, x1, y1)`` to clamp to. # [N, 4]

    Returns:
        RGB. # [N, 3] float32
    """
    flat = img * atlas.offset.shape[1] + lvl
    W, H = atlas.width.ravel()[flat], atlas.height.ravel()[flat]
    scale = np.exp2(-lvl.astype(np.float64))
    lo_x = np.minimum(box[:, 0] * scale + 0.5, W - 0.5)
    lo_y = np.minimum(box[:, 1] * scale + 0.5, H - 0.5)
    xs = np.minimum(np.maximum(x * scale, lo_x), np.maximum(box[:, 2] * scale - 0.5, lo_x)) - 0.5
    ys = np.minimum(np.maximum(y * scale, lo_y), np.maximum(box[:, 3] * scale - 0.5, lo_y)) - 0.5
    x0, y0 = np.floor(xs), np.floor(ys)
    fx = (xs - x0).astype(np.float32)[:, None]
    fy = (ys - y0).astype(np.float32)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    row0 = atlas.offset.ravel()[flat] + y0 * W
    row1 = row0 + (y1 - y0) * W
    t = atlas.texels
    top = np.take(t, row0 + x0, axis=0)
    top += (np.take(t, row0 + x1, axis=0) - top) * fx
    bottom = np.take(t, row1 + x0, axis=0)
    bottom += (np.take(t, row1 + x1, axis=0) - bottom) * fx
    top += (bottom - top) * fy
    return top


def _sample_trilinear(atlas: _TextureAtlas, img: np.ndarray, x: np.ndarray, y: np.ndarray,
                      lod: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Mip-mapped (bilinear within and linear across levels) lookup; shapes as in
    :func:`_sample_level`, ``lod`` # [N] the continuous level of detail. -> # [N, 3]"""
    top = atlas.num_levels[img] - 1
    lod = np.minimum(np.maximum(lod, 0.0), top)
    l0 = lod.astype(np.int64)
    w = (lod - l0).astype(np.float32)[:, None]
    c0 = _sample_level(atlas, img, l0, x, y, box)
    c0 += (_sample_level(atlas, img, np.minimum(l0 + 1, top), x, y, box) - c0) * w
    return c0
