"""Image panels of stdloc's reports: conversion, PCA feature colours, keypoints, matches, blends.

Every image input is a float array in [0, 1], a ``uint8`` array or a torch tensor, shaped
``[H, W, 3]`` (``[H, W]`` and ``[H, W, 1]`` grey images are widened to RGB); every picture
returned is a ``uint8`` numpy array ``[H, W, 3]``. Pixel coordinates are continuous with pixel
centres at ``+0.5`` (pixel ``(i, j)`` covers ``[j, j + 1) x [i, i + 1)`` in ``(x, y)``).

* :func:`to_uint8`, :func:`upscale`: conversion and nearest-neighbour enlargement (the demo's
  160x120 images are shown 3x).
* :func:`pca_rgb`: feature maps to RGB through one joint PCA basis, so the same feature has the
  same colour in every map (query feature map vs rendered feature map).
* :func:`draw_keypoints`, :func:`draw_matches`, :func:`blend`: keypoints, match lines (inliers
  green, outliers red) and checkerboard / alpha composites.

The charts are matplotlib figures (:mod:`stdloc.report.plots`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw

from stdloc.device import to_numpy

__all__ = [
    "INLIER_COLOR",
    "MATCH_COLOR",
    "OUTLIER_COLOR",
    "blend",
    "draw_keypoints",
    "draw_matches",
    "pca_rgb",
    "to_uint8",
    "upscale",
]

ImageLike = np.ndarray | torch.Tensor
Color = tuple[int, int, int]

#: Line colour of PnP inliers in :func:`draw_matches`.
INLIER_COLOR: Color = (0, 230, 0)
#: Line colour of outliers in :func:`draw_matches`.
OUTLIER_COLOR: Color = (230, 0, 0)
#: Line colour in :func:`draw_matches` when no inlier mask is given.
MATCH_COLOR: Color = (255, 215, 0)


# --------------------------------------------------------------------------- conversion


def to_uint8(image: ImageLike) -> np.ndarray:
    """An image as ``uint8`` RGB.

    Floats are clamped to [0, 1], scaled by 255 and rounded (NaN becomes 0); ``uint8`` is kept;
    booleans become 0 / 255; other integers are clipped to [0, 255]. Grey images are repeated
    to three channels and a fourth (alpha) channel is dropped.

    Args:
        image: ``[H, W, 3]`` (or ``[H, W]``, ``[H, W, 1]``, ``[H, W, 4]``) numpy array or tensor.

    Returns:
        ``uint8`` array. # [H, W, 3]

    Raises:
        ValueError: if the shape is not an image's.
    """
    a = to_numpy(image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an image [H, W, 3] (or [H, W], [H, W, 1], [H, W, 4]), "
                         f"got shape {tuple(a.shape)}")
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.shape[2] == 4:
        a = a[:, :, :3]
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype == np.bool_:
        return np.where(a, np.uint8(255), np.uint8(0))
    if np.issubdtype(a.dtype, np.integer):
        return np.clip(a, 0, 255).astype(np.uint8)
    f = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(np.clip(f, 0.0, 1.0) * 255.0).astype(np.uint8)


def upscale(image: ImageLike, factor: int) -> np.ndarray:
    """Enlarge an image by an integer factor, nearest neighbour (each pixel becomes a block).

    Args:
        image: image (see :func:`to_uint8`). # [H, W, 3]
        factor: positive integer.

    Returns:
        ``uint8`` image. # [H * factor, W * factor, 3]

    Raises:
        ValueError: if ``factor`` is not a positive integer.
    """
    if int(factor) != factor or factor < 1:
        raise ValueError(f"upscale factor must be a positive integer, got {factor!r}")
    a = to_uint8(image)
    factor = int(factor)
    if factor == 1:
        return a
    return np.repeat(np.repeat(a, factor, axis=0), factor, axis=1)


# --------------------------------------------------------------------------- PCA


def _pca_basis(x: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, top-``k`` principal directions and their variances of the rows of ``x``.

    Each direction's sign is fixed so that its largest-magnitude entry (the first one on a tie)
    is positive; missing directions (``D < k``) are zero.

    Args:
        x: samples. # [N, D], N >= 1

    Returns:
        ``(mean [D], components [k, D], variances [k])``.
    """
    mean = x.mean(axis=0)
    xc = x - mean
    cov = xc.T @ xc / max(len(x), 1)  # [D, D]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    order = np.argsort(evals)[::-1][:k]
    comps = evecs[:, order].T  # [k', D]
    var = np.clip(evals[order], 0.0, None)
    big = np.argmax(np.abs(comps), axis=1)
    signs = np.where(comps[np.arange(len(comps)), big] < 0, -1.0, 1.0)
    comps = comps * signs[:, None]
    if len(comps) < k:
        pad = k - len(comps)
        comps = np.concatenate([comps, np.zeros((pad, x.shape[1]))], axis=0)
        var = np.concatenate([var, np.zeros(pad)])
    return mean, comps, var


def pca_rgb(maps: Sequence[np.ndarray | torch.Tensor],
            valid: Sequence[np.ndarray | torch.Tensor | None] | None = None
            ) -> list[np.ndarray]:
    """Feature maps to RGB through one joint PCA, so one feature has one colour in every map.

    The valid pixels of all maps are pooled; their mean-centred top-3 principal components
    (sign fixed so each component's largest-magnitude loading is positive, which makes the
    colours independent of the eigensolver and of the order of the maps) give the R, G, B
    channels. Each channel maps the 1st-99th percentile of the pooled projections to [0, 1]
    (clamped outside); a component with no spread (e.g. ``D < 3`` or rank-deficient features)
    gives a constant 0.5. Invalid and non-finite pixels are black.

    Args:
        maps: feature maps, sizes may differ, same ``D``. # each [H_i, W_i, D]
        valid: per map a boolean mask (``None``: all pixels valid). # each [H_i, W_i]

    Returns:
        one ``uint8`` image per map. # each [H_i, W_i, 3]

    Raises:
        ValueError: on mismatched shapes or feature dimensions.
    """
    arrays = [to_numpy(m) for m in maps]
    if valid is None:
        valid = [None] * len(arrays)
    if len(valid) != len(arrays):
        raise ValueError(f"got {len(arrays)} maps but {len(valid)} valid masks")
    if not arrays:
        return []
    dim = None
    feats, masks = [], []
    for i, (a, v) in enumerate(zip(arrays, valid, strict=True)):
        if a.ndim != 3:
            raise ValueError(f"map {i}: expected a feature map [H, W, D], got shape "
                             f"{tuple(a.shape)}")
        if dim is None:
            dim = a.shape[2]
        elif a.shape[2] != dim:
            raise ValueError(f"map {i} has feature dimension {a.shape[2]}, map 0 has {dim}")
        f = a.astype(np.float64).reshape(-1, a.shape[2])  # [H*W, D]
        m = np.isfinite(f).all(axis=1)
        if v is not None:
            vm = to_numpy(v)
            if vm.shape != a.shape[:2]:
                raise ValueError(f"map {i}: valid mask shape {tuple(vm.shape)} does not match "
                                 f"the map's {tuple(a.shape[:2])}")
            m &= vm.astype(bool).reshape(-1)
        feats.append(f)
        masks.append(m)
    pooled = np.concatenate([f[m] for f, m in zip(feats, masks, strict=True)], axis=0)
    out = [np.zeros((*a.shape[:2], 3), np.uint8) for a in arrays]
    if len(pooled) == 0:
        return out
    mean, comps, var = _pca_basis(pooled, 3)
    proj = (pooled - mean) @ comps.T  # [N, 3]
    lo = np.percentile(proj, 1.0, axis=0)
    hi = np.percentile(proj, 99.0, axis=0)
    # spread below round-off of the data's own scale is no spread
    tol = 1e-9 * max(float(np.abs(pooled - mean).max()), 1e-300)
    flat = (hi - lo) <= tol
    span = np.where(flat, 1.0, hi - lo)
    for img, f, m in zip(out, feats, masks, strict=True):
        p = (f[m] - mean) @ comps.T
        c = np.clip((p - lo) / span, 0.0, 1.0)
        c[:, flat] = 0.5
        flat_img = img.reshape(-1, 3)
        flat_img[m] = np.rint(c * 255.0).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- drawing


def _xy_array(xy: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    """Points as float64 ``[K, 2]``; raises ValueError on another shape."""
    a = to_numpy(xy).astype(np.float64)
    if a.size == 0:
        return a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name}: expected points [K, 2], got shape {tuple(a.shape)}")
    return a


def _color(color: Sequence[int]) -> Color:
    c = tuple(int(v) for v in color)
    if len(c) != 3 or not all(0 <= v <= 255 for v in c):
        raise ValueError(f"expected an RGB colour of three ints in [0, 255], got {color!r}")
    return c  # type: ignore[return-value]


def _paint_disks(canvas: np.ndarray, centres: np.ndarray, radius: float, color: Color) -> None:
    """Fill, in place, every pixel whose centre is within ``radius`` of a point.

    The pixel containing the point is always painted, so ``radius=0`` marks one pixel.

    Args:
        canvas: image. # [H, W, 3] uint8
        centres: continuous pixel coordinates (non-finite rows skipped). # [K, 2]
        radius: disk radius in pixels.
        color: RGB.
    """
    pts = centres[np.isfinite(centres).all(axis=1)]
    if len(pts) == 0:
        return
    h, w = canvas.shape[:2]
    r = int(math.ceil(max(radius, 0.0))) + 1
    d = np.arange(-r, r + 1)
    oy, ox = np.meshgrid(d, d, indexing="ij")
    oy, ox = oy.reshape(-1), ox.reshape(-1)  # [O]
    base = np.floor(pts).astype(np.int64)  # [K, 2]
    px = base[:, :1] + ox[None]  # [K, O]
    py = base[:, 1:] + oy[None]
    dist2 = (px + 0.5 - pts[:, :1]) ** 2 + (py + 0.5 - pts[:, 1:]) ** 2
    keep = (dist2 <= radius * radius) | ((ox == 0) & (oy == 0))[None]
    keep &= (px >= 0) & (px < w) & (py >= 0) & (py < h)
    canvas[py[keep], px[keep]] = color


def draw_keypoints(image: ImageLike, xy: np.ndarray | torch.Tensor,
                   color: Sequence[int] = (255, 64, 0), radius: int = 1,
                   scale: int = 1) -> np.ndarray:
    """Keypoints as filled disks on an (upscaled) copy of an image.

    Args:
        image: the image (see :func:`to_uint8`). # [H, W, 3]
        xy: keypoints, continuous pixel coordinates of ``image`` (pixel centres at +0.5);
            non-finite rows are skipped. # [K, 2]
        color: RGB disk colour.
        radius: disk radius in output pixels (every pixel whose centre is within it is filled;
            the pixel containing the point always is).
        scale: the image is first enlarged by this factor (:func:`upscale`) and the points
            drawn at ``xy * scale``.

    Returns:
        ``uint8`` image. # [H * scale, W * scale, 3]
    """
    canvas = upscale(image, scale).copy()
    _paint_disks(canvas, _xy_array(xy, "xy") * scale, float(radius), _color(color))
    return canvas


def _select_matches(inliers: np.ndarray, max_lines: int, seed: int) -> np.ndarray:
    """Indices of the matches to draw: all, or a seeded subset of ``max_lines`` (inliers first)."""
    m = len(inliers)
    if m <= max_lines:
        return np.arange(m)
    rng = np.random.default_rng(seed)
    inl, outl = np.flatnonzero(inliers), np.flatnonzero(~inliers)
    if len(inl) >= max_lines:
        pick = rng.choice(inl, max_lines, replace=False)
    else:
        pick = np.concatenate([inl, rng.choice(outl, max_lines - len(inl), replace=False)])
    return np.sort(pick)


def draw_matches(left: ImageLike, right: ImageLike, xy_left: np.ndarray | torch.Tensor,
                 xy_right: np.ndarray | torch.Tensor,
                 inliers: np.ndarray | torch.Tensor | None = None, max_lines: int = 150,
                 scale: int = 1, seed: int = 0) -> np.ndarray:
    """Two images side by side with a line per match.

    Lines (1 px, with a small dot at each end) are :data:`INLIER_COLOR` for inliers and
    :data:`OUTLIER_COLOR` for outliers (drawn first, so inliers are on top), or
    :data:`MATCH_COLOR` when ``inliers`` is None. With more than ``max_lines`` matches a seeded
    random subset is drawn, inliers preferred. The shorter image is padded with black below.

    Args:
        left: left image (see :func:`to_uint8`). # [H1, W1, 3]
        right: right image. # [H2, W2, 3]
        xy_left: matched points in ``left`` (continuous, centres at +0.5). # [M, 2]
        xy_right: the corresponding points in ``right``. # [M, 2]
        inliers: which matches are inliers (``None``: unknown). # [M] bool
        max_lines: most lines drawn (0: none).
        scale: both images are enlarged by this factor first; points drawn at ``xy * scale``.
        seed: seed of the subset choice.

    Returns:
        ``uint8`` image. # [max(H1, H2) * scale, (W1 + W2) * scale, 3]

    Raises:
        ValueError: on mismatched match counts or a negative ``max_lines``.
    """
    a, b = upscale(left, scale), upscale(right, scale)
    pl, pr = _xy_array(xy_left, "xy_left"), _xy_array(xy_right, "xy_right")
    if len(pl) != len(pr):
        raise ValueError(f"xy_left has {len(pl)} points but xy_right has {len(pr)}")
    if max_lines < 0:
        raise ValueError(f"max_lines must be >= 0, got {max_lines}")
    if inliers is None:
        inl, known = np.ones(len(pl), bool), False
    else:
        inl, known = to_numpy(inliers).astype(bool).reshape(-1), True
        if len(inl) != len(pl):
            raise ValueError(f"inliers has {len(inl)} entries but there are {len(pl)} matches")
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    idx = _select_matches(inl, max_lines, seed)
    p0 = pl[idx] * scale
    p1 = pr[idx] * scale + np.array([a.shape[1], 0.0])
    ok = np.isfinite(p0).all(axis=1) & np.isfinite(p1).all(axis=1)
    sel = inl[idx]
    im = Image.fromarray(canvas)
    draw = ImageDraw.Draw(im)
    groups = ([(~sel & ok, OUTLIER_COLOR), (sel & ok, INLIER_COLOR)] if known
              else [(ok, MATCH_COLOR)])
    for mask, color in groups:
        # PIL puts pixel centres at integer coordinates, ours at +0.5
        for q0, q1 in zip(p0[mask] - 0.5, p1[mask] - 0.5, strict=True):
            draw.line([(float(q0[0]), float(q0[1])), (float(q1[0]), float(q1[1]))],
                      fill=color, width=1)
    out = np.array(im)
    for mask, color in groups:
        _paint_disks(out, np.concatenate([p0[mask], p1[mask]]), 1.0, color)
    return out


def blend(query: ImageLike, render: ImageLike, mode: str = "checker",
          tiles: int = 8) -> np.ndarray:
    """A composite of two same-size images, to judge their alignment.

    ``"checker"``: square tiles of side ``ceil(max(H, W) / tiles)``, alternating from the
    top-left tile (``query``) like a chessboard; ``"alpha"``: the 50/50 mean.

    Args:
        query: first image (see :func:`to_uint8`). # [H, W, 3]
        render: second image, same size. # [H, W, 3]
        mode: ``"checker"`` or ``"alpha"``.
        tiles: number of tiles along the longer side (checker).

    Returns:
        ``uint8`` image. # [H, W, 3]

    Raises:
        ValueError: if the sizes differ, on an unknown mode or ``tiles < 1``.
    """
    q, r = to_uint8(query), to_uint8(render)
    if q.shape != r.shape:
        raise ValueError(f"blend needs images of the same size: query {tuple(q.shape)}, "
                         f"render {tuple(r.shape)}")
    if mode == "alpha":
        return ((q.astype(np.uint16) + r.astype(np.uint16) + 1) // 2).astype(np.uint8)
    if mode != "checker":
        raise ValueError(f"unknown blend mode {mode!r} (expected 'checker' or 'alpha')")
    if tiles < 1:
        raise ValueError(f"tiles must be >= 1, got {tiles}")
    h, w = q.shape[:2]
    side = max(1, math.ceil(max(h, w) / tiles))
    parity = (np.arange(h)[:, None] // side + np.arange(w)[None, :] // side) % 2  # [H, W]
    return np.where(parity[:, :, None] == 0, q, r)
