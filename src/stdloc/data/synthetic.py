"""A synthetic indoor benchmark room with exact ground truth.

The room is an axis-aligned box (walls, floor, ceiling) with a few axis-aligned boxes standing on
the floor. Every planar face is split into cells of at most ``max_cell_size`` metres, and each
cell shows a crop of a photograph that scikit-image ships offline (tinted, flipped, mip-mapped),
so surfaces are richly textured at any rendering resolution. Views are rendered by exact ray
casting (analytic ray/plane and ray/box intersection through pixel centres at +0.5), not by
Gaussians, so images, depth maps and poses are exact ground truth.

World frame: metres, +z up, floor at ``z = 0``, room centred on ``x = y = 0``. Cameras follow
:mod:`stdloc.cameras` (OpenCV axes, world-to-camera ``w2c``).

:func:`generate` writes a dataset that :func:`stdloc.data.colmap.read_colmap` (or
:func:`load_synthetic`) reads::

    out_dir/images/{train,test}/0000.png     RGB uint8
    out_dir/depths/{train,test}/0000.npy     camera z, float32, metres
    out_dir/sparse/0/                         COLMAP model (PINHOLE), all frames + surface points
    out_dir/train.txt, out_dir/test.txt      split lists (one image name per line)
    out_dir/synthetic.json                   format version, config, layout (written last)

Everything is deterministic given :attr:`SyntheticConfig.seed`: one ``numpy`` Generator is
created from it and drawn from in a fixed order (layout and textures, then trajectories, then
points), so the same config gives byte-identical files.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from stdloc.cameras import Camera
from stdloc.configs import check_keys
from stdloc.data.colmap import read_colmap, write_colmap
from stdloc.data.frames import Frame, PointCloud, Scene
from stdloc.geometry import lift_pixels, look_at, pixel_centers, project_points

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TEXTURE_IMAGES",
    "SyntheticConfig",
    "SyntheticRoom",
    "generate",
    "is_complete",
    "load_synthetic",
    "render_view",
    "room_point_cloud",
    "synthetic_cameras",
]

logger = logging.getLogger(__name__)

#: ``format`` field of ``synthetic.json``.
FORMAT_NAME = "stdloc-synthetic"
#: Bumped whenever the files :func:`generate` writes for a given config change.
FORMAT_VERSION = 1

#: scikit-image sample images used as textures; all ship inside the wheel (no download).
TEXTURE_IMAGES: tuple[str, ...] = (
    "astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "stereo_motorcycle",
    "brick", "grass", "gravel", "camera", "coins", "moon", "page", "text",
)

_MAX_TEXTURE_SIDE = 512  # level-0 texture size cap (pixels)
_MIN_MIP_SIDE = 4  # stop the mip chain before a side drops below this
_WALL_GAP = 0.05  # boxes keep this gap to the walls (m), so no faces coincide
_BOX_GAP = 0.15  # gap between boxes (m)
_CENTRE_KEEP_OUT = 0.3  # boxes stay this far outside the query path (m)
_POINT_COLOR_DISTANCE = 2.0  # point colours are filtered as seen from this distance (m)
_CHUNK = 1 << 15  # pixels cast per chunk (keeps temporaries in cache, bounds memory)


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that defines a synthetic dataset; same config -> byte-identical files.

    Attributes:
        seed: seed of the one ``numpy`` Generator behind layout, textures, poses and points.
        width: image width in pixels.
        height: image height in pixels.
        fov_deg: horizontal field of view in degrees (square pixels, centred principal point).
        num_train: number of mapping (train) views.
        num_test: number of query (test) views.
        room_size: room extent ``(x, y, z)`` in metres; the room spans
            ``[-x/2, x/2] x [-y/2, y/2] x [0, z]``.
        num_boxes: number of axis-aligned boxes standing on the floor.
        box_size_range: range of a box's footprint side lengths (m).
        box_height_range: range of box heights (m); keep the top below the camera heights.
        max_cell_size: faces are split into texture cells of at most this side (m).
        num_points: number of surface points in the COLMAP model (visible in a train view).
        min_clearance: every camera centre keeps at least this distance to every surface (m).
        query_lighting_change: strength in ``[0, 1]`` of a deterministic global lighting change
            (darker, warmer) applied to query images; ``0`` (or ``False``) turns it off.
    """

    seed: int = 0
    width: int = 160
    height: int = 120
    fov_deg: float = 70.0
    num_train: int = 60
    num_test: int = 20
    room_size: tuple[float, float, float] = (4.0, 3.0, 2.5)
    num_boxes: int = 4
    box_size_range: tuple[float, float] = (0.4, 0.9)
    box_height_range: tuple[float, float] = (0.3, 0.8)
    max_cell_size: float = 1.0
    num_points: int = 20000
    min_clearance: float = 0.25
    query_lighting_change: float = 0.0

    def __post_init__(self) -> None:
        for name in ("room_size", "box_size_range", "box_height_range"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        object.__setattr__(self, "query_lighting_change", float(self.query_lighting_change))
        if len(self.room_size) != 3 or min(self.room_size) <= 0:
            raise ValueError(f"room_size must be three positive lengths, got {self.room_size}")
        for name in ("box_size_range", "box_height_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 < lo <= hi, got {(lo, hi)}")
        checks = {
            "width": self.width > 0, "height": self.height > 0,
            "fov_deg": 10.0 <= self.fov_deg <= 150.0, "num_train": self.num_train >= 1,
            "num_test": self.num_test >= 0, "num_boxes": self.num_boxes >= 0,
            "max_cell_size": self.max_cell_size > 0, "num_points": self.num_points >= 0,
            "min_clearance": self.min_clearance >= 0,
            "query_lighting_change": 0.0 <= self.query_lighting_change <= 1.0,
        }
        bad = [f"{k}={getattr(self, k)!r}" for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid SyntheticConfig values: {', '.join(bad)}")

    @property
    def focal(self) -> float:
        """Focal length in pixels at ``width`` x ``height``."""
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2.0)

    def camera(self, w2c: np.ndarray | None = None) -> Camera:
        """A camera with this config's intrinsics and resolution and the pose ``w2c`` [4, 4]."""
        f = self.focal
        return Camera.from_params(f, f, self.width / 2.0, self.height / 2.0,
                                  self.width, self.height, w2c)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SyntheticConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        check_keys(cls, data)
        return cls(**data)


# --------------------------------------------------------------------------------------------
# Textures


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


# --------------------------------------------------------------------------------------------
# The room


@dataclass(frozen=True, eq=False)
class _Faces:
    """Planar faces (room interior faces first, then 6 per box) and their texture cells.

    Face ``f`` is ``origin + a * axis_a + b * axis_b`` for ``a in [0, extent_a]``,
    ``b in [0, extent_b]``; since faces are axis-aligned, ``a = a_sign * p[a_axis] + a_shift``
    (same for ``b``). It is cut into ``cells_a x cells_b`` cells, cell ``(i, j)`` at index
    ``cell_start + i * cells_b + j`` of the cell arrays; in a cell with local coordinates
    ``(u, v)`` in [0, 1]^2 the level-0 texel coordinate is ``x = x_start + u * x_step`` (and
    ``y`` likewise), which folds in the cell's crop and flips.

    Attributes:
        origin: # [F, 3]    axis_a: # [F, 3]    axis_b: # [F, 3]
        normal: unit normal towards the free space. # [F, 3]
        extent: ``(extent_a, extent_b)``. # [F, 2]
        axis_index: coordinate index of ``axis_a`` / ``axis_b``. # [F, 2] int64
        axis_sign: sign of ``axis_a`` / ``axis_b``. # [F, 2]
        axis_shift: ``-sign * origin[index]``. # [F, 2]
        cells: ``(cells_a, cells_b)``. # [F, 2] int64
        inv_cell: ``cells / extent`` (1 / cell size in m). # [F, 2]
        cell_start: # [F] int64
        sampled: whether the face can be seen (box bottoms cannot). # [F] bool
        cell_image: texture image of each cell. # [C] int64
        cell_box: level-0 crop window ``(x0, y0, x1, y1)``. # [C, 4]
        cell_xy: ``(x_start, x_step, y_start, y_step)``. # [C, 4]
        cell_log_texel: log2 of the metres per level-0 texel. # [C]
        cell_color: RGB multiplier (tint times the face's flat shading). # [C, 3] float32
    """

    origin: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    normal: np.ndarray
    extent: np.ndarray
    axis_index: np.ndarray
    axis_sign: np.ndarray
    axis_shift: np.ndarray
    cells: np.ndarray
    inv_cell: np.ndarray
    cell_start: np.ndarray
    sampled: np.ndarray
    cell_image: np.ndarray
    cell_box: np.ndarray
    cell_xy: np.ndarray
    cell_log_texel: np.ndarray
    cell_color: np.ndarray


def _face_frame(lo: np.ndarray, hi: np.ndarray, axis: int, side: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """Origin, in-plane axes and extents of face ``(axis, side)`` of the box ``[lo, hi]``.

    Vertical faces run ``a`` horizontally and ``b`` downwards from the top edge, so texture rows
    go down like image rows.
    """
    e = np.eye(3)
    plane = hi[axis] if side else lo[axis]
    if axis == 2:
        origin = np.array([lo[0], lo[1], plane])
        return origin, e[0], e[1], (hi[0] - lo[0], hi[1] - lo[1])
    h = 1 - axis
    origin = np.zeros(3)
    origin[axis], origin[h], origin[2] = plane, lo[h], hi[2]
    return origin, e[h], -e[2], (hi[h] - lo[h], hi[2] - lo[2])


_ROOM_SHADE = {(0, 0): 0.9, (0, 1): 0.9, (1, 0): 1.0, (1, 1): 1.0, (2, 0): 0.8, (2, 1): 0.95}
_BOX_SHADE = {(0, 0): 0.75, (0, 1): 0.75, (1, 0): 0.87, (1, 1): 0.87, (2, 0): 0.6, (2, 1): 1.0}


def _build_faces(room_lo: np.ndarray, room_hi: np.ndarray, boxes: np.ndarray,
                 atlas: _TextureAtlas, max_cell: float, rng: np.random.Generator) -> _Faces:
    """Faces of the room and of ``boxes`` [B, 2, 3] with random texture cells."""
    rows: list[tuple] = []
    for lo, hi, inside in [(room_lo, room_hi, True)] + [(b[0], b[1], False) for b in boxes]:
        for axis in range(3):
            for side in (0, 1):
                origin, a, b, ext = _face_frame(lo, hi, axis, side)
                normal = np.eye(3)[axis] * ((1 if side == 0 else -1) if inside else
                                            (-1 if side == 0 else 1))
                shade = (_ROOM_SHADE if inside else _BOX_SHADE)[(axis, side)]
                sampled = inside or (axis, side) != (2, 0)
                rows.append((origin, a, b, normal, ext, shade, sampled))
    cells = np.array([[max(1, math.ceil(r[4][0] / max_cell - 1e-9)),
                       max(1, math.ceil(r[4][1] / max_cell - 1e-9))] for r in rows], np.int64)
    counts = cells.prod(1)
    cell_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    extent = np.array([r[4] for r in rows], dtype=np.float64)
    cell_size = np.repeat(extent / cells, counts, axis=0)  # [C, 2] metres
    n_cells = int(counts.sum())
    u = rng.random((n_cells, 8))  # fixed number of draws per cell keeps the stream stable
    image = np.minimum((u[:, 0] * len(atlas.size0)).astype(np.int64), len(atlas.size0) - 1)
    size0 = atlas.size0[image]  # [C, 2] (w, h)
    aspect = cell_size[:, 0] / cell_size[:, 1]  # crop keeps the cell's aspect ratio
    crop_h = (0.55 + 0.45 * u[:, 1]) * np.minimum(size0[:, 1], size0[:, 0] / aspect)
    crop_w = crop_h * aspect
    x0 = u[:, 2] * (size0[:, 0] - crop_w)
    y0 = u[:, 3] * (size0[:, 1] - crop_h)
    box = np.stack([x0, y0, x0 + crop_w, y0 + crop_h], 1)
    vertical = np.repeat(np.abs([r[3][2] for r in rows]) < 0.5, counts)
    flip = np.stack([u[:, 4] < 0.5, (u[:, 5] < 0.5) & ~vertical], 1)  # walls stay upright
    tint_gray = 0.3 + 0.7 * rng.random((n_cells, 3))
    tint_gray /= tint_gray.max(1, keepdims=True)
    tint_color = 0.8 + 0.2 * u[:, 6:7] * np.array([1.0, 0.9, 0.8]) + 0.05 * u[:, 7:8]
    tint = np.where(atlas.gray[image][:, None], tint_gray, np.minimum(tint_color, 1.0))
    shade = np.repeat([r[5] for r in rows], counts)
    x_start = np.where(flip[:, 0], box[:, 2], box[:, 0])
    y_start = np.where(flip[:, 1], box[:, 3], box[:, 1])
    x_step = np.where(flip[:, 0], -crop_w, crop_w)
    y_step = np.where(flip[:, 1], -crop_h, crop_h)
    origin = np.array([r[0] for r in rows])
    axes = np.stack([[r[1] for r in rows], [r[2] for r in rows]], 1)  # [F, 2, 3]
    axis_index = np.abs(axes).argmax(2)
    axis_sign = np.take_along_axis(axes, axis_index[..., None], 2)[..., 0]
    axis_shift = -axis_sign * np.take_along_axis(origin, axis_index, 1)
    return _Faces(
        origin=origin, axis_a=axes[:, 0], axis_b=axes[:, 1],
        normal=np.array([r[3] for r in rows], float), extent=extent,
        axis_index=axis_index, axis_sign=axis_sign, axis_shift=axis_shift,
        cells=cells, inv_cell=cells / extent, cell_start=cell_start,
        sampled=np.array([r[6] for r in rows]), cell_image=image, cell_box=box,
        cell_xy=np.stack([x_start, x_step, y_start, y_step], 1),
        cell_log_texel=np.log2(cell_size[:, 0] / crop_w),
        cell_color=(tint * shade[:, None]).astype(np.float32),
    )


def _ellipse_radii(config: SyntheticConfig, which: str) -> np.ndarray:
    """Semi-axes ``(rx, ry)`` of the mapping (``"train"``, ``"inner"``) or query (``"test"``)
    paths (m)."""
    frac = {"train": 0.3, "inner": 0.235, "test": 0.17}[which]
    return frac * np.asarray(config.room_size[:2])


def _place_boxes(config: SyntheticConfig, rng: np.random.Generator) -> np.ndarray:
    """Random non-overlapping boxes on the floor, away from the walls and the room centre.

    Returns:
        ``boxes[:, 0]`` the min corners, ``boxes[:, 1]`` the max corners. # [B, 2, 3]
    """
    half = np.asarray(config.room_size[:2]) / 2.0
    keep_out = _ellipse_radii(config, "test") + _CENTRE_KEEP_OUT
    s = np.linspace(0.0, 1.0, 9)
    boxes: list[np.ndarray] = []
    for b in range(config.num_boxes):
        for _ in range(2000):
            u = rng.random(5)
            size = config.box_size_range[0] + u[:2] * np.diff(config.box_size_range)
            height = config.box_height_range[0] + u[2] * np.diff(config.box_height_range)[0]
            room = half - _WALL_GAP - size / 2.0
            if np.any(room <= 0):
                continue
            centre = -room + u[3:5] * 2.0 * room
            lo, hi = centre - size / 2.0, centre + size / 2.0
            edge = np.concatenate([np.stack([lo[0] + s * size[0], np.full(9, y)], 1)
                                   for y in (lo[1], hi[1])]
                                  + [np.stack([np.full(9, x), lo[1] + s * size[1]], 1)
                                     for x in (lo[0], hi[0])])
            outside = np.all(((edge / keep_out) ** 2).sum(1) > 1.0) and not np.all(
                np.abs(centre) < size / 2.0)
            apart = all(np.any((lo > o[1][:2] + _BOX_GAP) | (hi < o[0][:2] - _BOX_GAP))
                        for o in boxes)
            if outside and apart:
                boxes.append(np.array([[lo[0], lo[1], 0.0], [hi[0], hi[1], height]]))
                break
        else:
            raise ValueError(f"could not place box {b + 1} of {config.num_boxes} in a "
                             f"{config.room_size} room; use fewer or smaller boxes")
    return np.array(boxes, dtype=np.float64).reshape(-1, 2, 3)


@dataclass(frozen=True, eq=False)
class SyntheticRoom:
    """The textured room of a :class:`SyntheticConfig`, ready to ray-cast.

    Build it with :meth:`from_config`; it holds no mutable state.

    Attributes:
        config: the config it was built from.
        lo: room min corner. # [3]
        hi: room max corner. # [3]
        boxes: boxes on the floor, ``[:, 0]`` min and ``[:, 1]`` max corners. # [B, 2, 3]
    """

    config: SyntheticConfig
    lo: np.ndarray
    hi: np.ndarray
    boxes: np.ndarray
    _faces: _Faces
    _atlas: _TextureAtlas

    @classmethod
    def from_config(cls, config: SyntheticConfig) -> SyntheticRoom:
        """Build the room of ``config`` (a fresh Generator from ``config.seed``)."""
        return cls._from_rng(config, np.random.default_rng(config.seed))

    @classmethod
    def _from_rng(cls, config: SyntheticConfig, rng: np.random.Generator) -> SyntheticRoom:
        """Build the room drawing layout and texture cells from ``rng`` (in that order)."""
        size = np.asarray(config.room_size)
        lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
        hi = np.array([size[0] / 2, size[1] / 2, size[2]])
        boxes = _place_boxes(config, rng)
        atlas = _build_atlas(TEXTURE_IMAGES)
        faces = _build_faces(lo, hi, boxes, atlas, config.max_cell_size, rng)
        return cls(config, lo, hi, boxes, faces, atlas)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance of ``points`` [N, 3] to the nearest surface (negative outside the free
        space: outside the room or inside a box). -> # [N]"""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = np.minimum(p - self.lo, self.hi - p).min(1)
        for lo, hi in self.boxes:
            q = np.maximum(lo - p, p - hi)  # [N, 3] per-axis distance outside the box
            sdf = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)
            d = np.minimum(d, sdf)
        return d

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First surface hit of rays from ``origin`` (inside the free space).

        Args:
            origin: common ray origin. # [3]
            dirs: ray directions (any length). # [N, 3]

        Returns:
            ``(t, face)``: hit parameter along ``dirs`` (the hit is ``origin + t * dirs``) # [N]
            and face index # [N] int64.
        """
        o = np.asarray(origin, dtype=np.float64)[:, None]
        D = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).T)  # [3, N], per-axis rows
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / D
            t_axis = np.maximum((self.lo[:, None] - o) * inv, (self.hi[:, None] - o) * inv)
            t = np.minimum(np.minimum(t_axis[0], t_axis[1]), t_axis[2])
            axis = np.where(t_axis[0] == t, 0, np.where(t_axis[1] == t, 1, 2))
            face = 2 * axis + (np.choose(axis, D) > 0)  # moving up an axis exits at its max
            for b, (lo, hi) in enumerate(self.boxes):
                t1, t2 = (lo[:, None] - o) * inv, (hi[:, None] - o) * inv
                near, far = np.minimum(t1, t2), np.maximum(t1, t2)
                t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
                t_far = np.minimum(np.minimum(far[0], far[1]), far[2])
                hit = np.flatnonzero((t_near <= t_far) & (t_near > 1e-9) & (t_near < t))
                if len(hit) == 0:
                    continue
                tn, nh = t_near[hit], near[:, hit]
                ax = np.where(nh[0] == tn, 0, np.where(nh[1] == tn, 1, 2))
                side = np.choose(ax, D[:, hit]) < 0  # entering through the max face going down
                t[hit] = tn
                face[hit] = 6 + 6 * b + 2 * ax + side
        return t, face.astype(np.int64)

    def surface_color(self, face: np.ndarray, points: np.ndarray,
                      footprint: np.ndarray) -> np.ndarray:
        """Texture colour of surface points.

        Args:
            face: face index of each point. # [N] int64
            points: points on those faces. # [N, 3]
            footprint: side (m) of the surface patch to filter over (e.g. one pixel). # [N]

        Returns:
            Linear RGB in [0, 1]. # [N, 3] float32
        """
        p = np.asarray(points, dtype=np.float64)
        return self._color(face, (p[:, 0], p[:, 1], p[:, 2]), np.log2(footprint))

    def _color(self, face: np.ndarray, p: tuple[np.ndarray, np.ndarray, np.ndarray],
               log_footprint: np.ndarray) -> np.ndarray:
        """:meth:`surface_color` with the points as coordinate columns ``(x, y, z)`` # 3 x [N]
        and the footprint as ``log2`` metres # [N]."""
        F = self._faces
        idx, sign, shift = F.axis_index[face], F.axis_sign[face], F.axis_shift[face]
        cells, inv = F.cells[face], F.inv_cell[face]
        a = (np.choose(idx[:, 0], p) * sign[:, 0] + shift[:, 0]) * inv[:, 0]  # in cell units
        b = (np.choose(idx[:, 1], p) * sign[:, 1] + shift[:, 1]) * inv[:, 1]
        ca = np.minimum(np.maximum(a.astype(np.int64), 0), cells[:, 0] - 1)
        cb = np.minimum(np.maximum(b.astype(np.int64), 0), cells[:, 1] - 1)
        cell = F.cell_start[face] + ca * cells[:, 1] + cb
        u = np.minimum(np.maximum(a - ca, 0.0), 1.0)
        v = np.minimum(np.maximum(b - cb, 0.0), 1.0)
        xy = F.cell_xy[cell]
        x = xy[:, 0] + u * xy[:, 1]
        y = xy[:, 2] + v * xy[:, 3]
        lod = log_footprint - F.cell_log_texel[cell]
        rgb = _sample_trilinear(self._atlas, F.cell_image[cell], x, y, lod, F.cell_box[cell])
        rgb *= F.cell_color[cell]
        return np.minimum(np.maximum(rgb, 0.0), 1.0)

    def render(self, camera: Camera, lighting: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast one view through pixel centres.

        Args:
            camera: any pinhole camera whose centre lies in the room's free space.
            lighting: strength in [0, 1] of the query lighting change (0: none).

        Returns:
            ``(rgb, depth)``: colours in [0, 1] # [H, W, 3] float32 and camera z in metres
            # [H, W] float32.
        """
        if self.clearance(camera.center[None])[0] <= 0:
            raise ValueError(f"camera centre {camera.center.tolist()} is not in the room's "
                             "free space (outside the room or inside a box)")
        H, W = camera.height, camera.width
        uv = pixel_centers(W, H, np.zeros(0)).reshape(-1, 2)
        centre = camera.center
        focal = math.sqrt(camera.fx * camera.fy)
        rgb = np.empty((H * W, 3), dtype=np.float32)
        depth = np.empty(H * W, dtype=np.float32)
        for s in range(0, H * W, _CHUNK):
            sl = slice(s, s + _CHUNK)
            # camera-frame points at z = 1, so t along the world rays is the camera z of the hit
            rays = lift_pixels(uv[sl], np.ones(len(uv[sl])), camera.K, np.eye(4)) @ camera.R
            t, face = self.cast(centre, rays)
            D = np.ascontiguousarray(rays.T)  # [3, n]
            norm = np.sqrt(D[0] * D[0] + D[1] * D[1] + D[2] * D[2])
            cos = np.abs(np.choose(face % 6 // 2, D)) / norm  # all faces are axis-aligned
            log_fp = np.log2(t / (focal * norm)) - 0.5 * np.log2(np.maximum(cos, 0.05))
            hit = tuple(centre[k] + t * D[k] for k in range(3))
            rgb[sl] = self._color(face, hit, log_fp)
            depth[sl] = t
        rgb = rgb.reshape(H, W, 3)
        if lighting:
            rgb = _apply_lighting(rgb, lighting)
        return rgb, depth.reshape(H, W)

    def sample_points(self, num: int, cameras: list[Camera],
                      rng: np.random.Generator) -> PointCloud:
        """Points uniform (area-weighted) on the surfaces seen by at least one of ``cameras``.

        Args:
            num: number of points.
            cameras: views that must see each point (in frustum, not occluded).
            rng: the generator to draw from.

        Returns:
            Points with their texture colour (filtered as seen from 2 m at the config's
            resolution).
        """
        F = self._faces
        faces = np.flatnonzero(F.sampled)
        area = F.extent[faces].prod(1)
        xyz_parts, face_parts, have = [], [], 0
        for _ in range(100):
            if have >= num:
                break
            m = max(2 * (num - have), 64)
            face = faces[np.minimum(np.searchsorted(np.cumsum(area) / area.sum(),
                                                    rng.random(m)), len(faces) - 1)]
            ab = rng.random((m, 2)) * F.extent[face]
            p = F.origin[face] + ab[:, :1] * F.axis_a[face] + ab[:, 1:] * F.axis_b[face]
            keep = self._seen(p + 1e-5 * F.normal[face], cameras)
            xyz_parts.append(p[keep])
            face_parts.append(face[keep])
            have += int(keep.sum())
        else:
            raise RuntimeError("the cameras see too little surface to sample points from")
        xyz = np.concatenate(xyz_parts)[:num] if num else np.zeros((0, 3))
        face = np.concatenate(face_parts)[:num] if num else np.zeros(0, np.int64)
        footprint = np.full(len(xyz), _POINT_COLOR_DISTANCE / self.config.focal)
        rgb = self.surface_color(face, xyz, footprint) if num else np.zeros((0, 3))
        return PointCloud(xyz, rgb.astype(np.float64))

    def _seen(self, points: np.ndarray, cameras: list[Camera]) -> np.ndarray:
        """Whether each point [N, 3] is in the frustum of, and unoccluded from, some camera."""
        seen = np.zeros(len(points), dtype=bool)
        for cam in cameras:
            idx = np.flatnonzero(~seen)
            if len(idx) == 0:
                break
            p = points[idx]
            uv, z = project_points(p, cam.K, cam.w2c)
            ok = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
                uv[:, 1] < cam.height)
            seg = cam.center - p  # segment p -> camera, parameter in (0, 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / seg
                for lo, hi in self.boxes:
                    t1, t2 = (lo - p) * inv, (hi - p) * inv
                    t_near = np.minimum(t1, t2).max(1)
                    t_far = np.maximum(t1, t2).min(1)
                    ok &= ~((t_near < t_far) & (t_far > 0) & (t_near < 1))
            seen[idx[ok]] = True
        return seen


def _apply_lighting(rgb: np.ndarray, strength: float) -> np.ndarray:
    """Deterministic global lighting change: darker and warmer with ``strength`` in [0, 1].

    ``rgb * (1 - strength * (0.25, 0.35, 0.45)) + strength * (0.08, 0.04, 0.0)``, clipped.
    """
    gain = 1.0 - strength * np.array([0.25, 0.35, 0.45], dtype=np.float32)
    shift = strength * np.array([0.08, 0.04, 0.0], dtype=np.float32)
    return np.clip(rgb * gain + shift, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Trajectories


def _path_poses(config: SyntheticConfig, which: str, n: int, outward: bool,
                rng: np.random.Generator, radii: str | None = None,
                z_offset: np.ndarray | float = 0.0) -> list[np.ndarray]:
    """Smooth closed path of ``n`` poses on an ellipse, looking outward or across the room.

    ``which`` picks the motion pattern (``"train"`` or ``"test"``), ``radii`` the ellipse
    (default: ``which``'s) and ``z_offset`` shifts the heights (m).
    """
    L, W, H = config.room_size
    rx, ry = _ellipse_radii(config, radii or which)
    ph = rng.uniform(0.0, 2.0 * np.pi, size=4)
    theta = ph[0] + 2.0 * np.pi * (np.arange(n) + (0.0 if outward else 0.5)) / max(n, 1)
    if which == "train":
        z = (0.56 + 0.12 * np.sin(2 * theta + ph[1])) * H
        yaw = theta + (0.0 if outward else np.pi) + 0.5 * np.sin(3 * theta + ph[2])
        pitch = -0.3 + 0.15 * np.sin(3 * theta + ph[3])
    else:
        z = (0.56 + 0.06 * np.sin(3 * theta + ph[1])) * H
        yaw = theta + 0.7 * np.sin(2 * theta + ph[2])
        pitch = -0.27 + 0.1 * np.sin(2 * theta + ph[3])
    eyes = np.stack([rx * np.cos(theta), ry * np.sin(theta), z + z_offset], 1)
    dirs = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    return [look_at(e, e + d) for e, d in zip(eyes, dirs, strict=True)]


def _trajectories(config: SyntheticConfig, room: SyntheticRoom, rng: np.random.Generator
                  ) -> tuple[list[Camera], list[Camera]]:
    """Mapping and query cameras; checks every centre keeps ``min_clearance`` to the surfaces.

    Mapping views: a third on an ellipse just outside the queries' (their motion pattern,
    heights alternately 0.2 m above and below, so queries are seen from nearby at the same
    range), the rest half
    looking outward and half across the room from a wider ellipse. Queries: their own path.
    """
    n_inner = config.num_train // 3
    n_out = (config.num_train - n_inner + 1) // 2
    n_across = config.num_train - n_inner - n_out
    updown = 0.2 * (1.0 - 2.0 * (np.arange(n_inner) % 2))
    train = (_path_poses(config, "train", n_out, True, rng)
             + _path_poses(config, "train", n_across, False, rng)
             + _path_poses(config, "test", n_inner, True, rng, radii="inner", z_offset=updown))
    test = _path_poses(config, "test", config.num_test, True, rng)
    cams = {"train": [config.camera(p) for p in train], "test": [config.camera(p) for p in test]}
    for split, cs in cams.items():
        if not cs:
            continue
        clear = room.clearance(np.array([c.center for c in cs]))
        if clear.min() < config.min_clearance:
            i = int(np.argmin(clear))
            raise ValueError(f"{split} camera {i} is {clear[i]:.3f} m from a surface "
                             f"(< min_clearance={config.min_clearance}); change room_size, "
                             "box_height_range or min_clearance")
    return cams["train"], cams["test"]


def synthetic_cameras(config: SyntheticConfig) -> dict[str, list[Camera]]:
    """The ground-truth cameras of ``config`` per split: ``{"train": [...], "test": [...]}``."""
    rng = np.random.default_rng(config.seed)
    room = SyntheticRoom._from_rng(config, rng)
    train, test = _trajectories(config, room, rng)
    return {"train": train, "test": test}


def render_view(camera: Camera, config: SyntheticConfig = SyntheticConfig(),
                lighting: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Render any camera of the room of ``config`` (any resolution).

    Builds the room each call; to render many views build a :class:`SyntheticRoom` once.

    Returns:
        ``(rgb, depth)``: # [H, W, 3] float32 in [0, 1] and camera z # [H, W] float32.
    """
    return SyntheticRoom.from_config(config).render(camera, lighting)


def room_point_cloud(config: SyntheticConfig = SyntheticConfig()) -> PointCloud:
    """The surface points :func:`generate` writes to the COLMAP model of ``config``."""
    rng = np.random.default_rng(config.seed)
    room = SyntheticRoom._from_rng(config, rng)
    train, _ = _trajectories(config, room, rng)
    return room.sample_points(config.num_points, train, rng)


# --------------------------------------------------------------------------------------------
# Writing a dataset


def _frame_name(split: str, i: int) -> str:
    return f"{split}/{i:04d}.png"


def _depth_rel(name: str) -> Path:
    """Depth file of image ``name`` relative to the dataset root (``depths/<name>.npy``)."""
    return Path("depths") / Path(name).with_suffix(".npy")


def _expected_files(root: Path, names: list[str]) -> list[Path]:
    model = [root / "sparse" / "0" / f"{s}.bin" for s in ("cameras", "images", "points3D")]
    return model + [p for n in names for p in (root / "images" / n, root / _depth_rel(n))]


def is_complete(root: str | os.PathLike, config: SyntheticConfig) -> bool:
    """Whether ``root`` holds a complete dataset that :func:`generate` wrote for ``config``."""
    root = Path(root)
    try:
        meta = json.loads((root / "synthetic.json").read_text())
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            return False
        if SyntheticConfig.from_dict(meta["config"]) != config:
            return False
        names = {s: (root / f"{s}.txt").read_text().split() for s in ("train", "test")}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if len(names["train"]) != config.num_train or len(names["test"]) != config.num_test:
        return False
    return all(p.is_file() for p in _expected_files(root, names["train"] + names["test"]))


def _write_dataset(tmp: Path, final: Path, config: SyntheticConfig) -> None:
    """Render and write every file of the dataset into ``tmp`` (``synthetic.json`` last)."""
    rng = np.random.default_rng(config.seed)
    room = SyntheticRoom._from_rng(config, rng)
    train, test = _trajectories(config, room, rng)
    frames: list[Frame] = []
    views = [("train", i, c) for i, c in enumerate(train)] + [
        ("test", i, c) for i, c in enumerate(test)]
    for split, i, cam in tqdm(views, desc="synthetic views", unit="view", disable=None):
        name = _frame_name(split, i)
        rgb, depth = room.render(cam, config.query_lighting_change if split == "test" else 0.0)
        img_path, depth_path = tmp / "images" / name, tmp / _depth_rel(name)
        img_path.parent.mkdir(parents=True, exist_ok=True)
        depth_path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.round(rgb * 255.0).astype(np.uint8)).save(img_path, compress_level=3)
        np.save(depth_path, depth.astype(np.float32))
        frames.append(Frame(name, final / "images" / name, cam, split, final / _depth_rel(name)))
    logger.info("sampling %d surface points", config.num_points)
    points = room.sample_points(config.num_points, train, rng)
    write_colmap(tmp / "sparse" / "0", frames, points)
    for split in ("train", "test"):
        names = [f.name for f in frames if f.split == split]
        (tmp / f"{split}.txt").write_text("".join(n + "\n" for n in names))
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "config": config.to_dict(),
        "room": {"min": room.lo.tolist(), "max": room.hi.tolist()},
        "boxes": [{"min": b[0].tolist(), "max": b[1].tolist()} for b in room.boxes],
        "textures": list(TEXTURE_IMAGES), "depth": "camera z, float32, metres",
    }
    (tmp / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")


def _move_into_place(tmp: Path, out_dir: Path, config: SyntheticConfig) -> None:
    """Rename the finished ``tmp`` to ``out_dir``, replacing an outdated synthetic dataset."""
    old = None
    if out_dir.exists():
        if out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        else:
            old = out_dir.with_name(f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}")
            os.rename(out_dir, old)
    try:
        os.rename(tmp, out_dir)
    except OSError:
        if old is None and is_complete(out_dir, config):  # a concurrent run finished first
            shutil.rmtree(tmp, ignore_errors=True)
            return
        if old is not None and not out_dir.exists():
            os.rename(old, out_dir)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def generate(out_dir: str | os.PathLike, config: SyntheticConfig = SyntheticConfig()) -> Path:
    """Write the synthetic dataset of ``config`` to ``out_dir`` (see the module docstring).

    The files are written into a hidden temporary sibling directory that is renamed into place
    at the end, so an interrupted run never leaves a half-written ``out_dir``. If ``out_dir``
    already holds a complete dataset of the same config it is returned untouched; a synthetic
    dataset of another config (or format version) is replaced; any other non-empty ``out_dir``
    raises ``FileExistsError``.

    Returns:
        ``out_dir`` as an absolute path.
    """
    out_dir = Path(out_dir).absolute()
    if is_complete(out_dir, config):
        logger.info("synthetic dataset %s is complete for this config; reusing it", out_dir)
        return out_dir
    if (out_dir.exists() and not (out_dir / "synthetic.json").is_file()
            and (not out_dir.is_dir() or any(out_dir.iterdir()))):
        raise FileExistsError(f"{out_dir} exists and is not a stdloc synthetic dataset; "
                              "refusing to overwrite it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stale = sorted(out_dir.parent.glob(f".{out_dir.name}.tmp-*"))
    if stale:
        logger.warning("ignoring leftover temporary directories of interrupted runs: %s",
                       ", ".join(str(s) for s in stale))
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    logger.info("generating synthetic dataset %s (%d train + %d test views at %dx%d)",
                out_dir, config.num_train, config.num_test, config.width, config.height)
    try:
        _write_dataset(tmp, out_dir, config)
        _move_into_place(tmp, out_dir, config)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def load_synthetic(root: str | os.PathLike) -> Scene:
    """Read a dataset written by :func:`generate` (frames with depth paths, points, splits).

    ``Scene.info["synthetic"]`` holds the parsed ``synthetic.json``.
    """
    root = Path(root)
    meta_path = root / "synthetic.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"not a complete synthetic dataset: {meta_path} is missing")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: expected format {FORMAT_NAME!r} version {FORMAT_VERSION}, "
                         f"got {meta.get('format')!r} version {meta.get('version')!r}")
    scene = read_colmap(root)
    return Scene(scene.root, scene.frames, scene.points, {**scene.info, "synthetic": meta})
