"""The room's geometry: box placement, textured faces, and the ray caster :class:`SyntheticRoom`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stdloc.cameras import Camera
from stdloc.data.frames import PointCloud
from stdloc.data.synthetic.building import building_extent, room_centres, room_of, wall_boxes
from stdloc.data.synthetic.config import SyntheticConfig
from stdloc.data.synthetic.textures import (
    TEXTURE_IMAGES,
    _build_atlas,
    _sample_trilinear,
    _TextureAtlas,
)
from stdloc.geometry import lift_pixels, pixel_centers, project_points

__all__ = ["SyntheticRoom", "render_view"]

_WALL_GAP = 0.05  # boxes keep this gap to the walls (m), so no faces coincide
_BOX_GAP = 0.15  # gap between boxes (m)
_CENTRE_KEEP_OUT = 0.3  # boxes stay this far outside the query path (m)
_POINT_COLOR_DISTANCE = 2.0  # point colours are filtered as seen from this distance (m)
_CHUNK = 1 << 15  # pixels cast per chunk (keeps temporaries in cache, bounds memory)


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
        """Build the room (or building) drawing layout and texture cells from ``rng`` (in
        that order)."""
        if config.num_rooms > 1:
            lo, hi = building_extent(config)
            furniture = [_place_boxes(config, rng) + np.append(c, 0.0)
                         for c in room_centres(config)]
            boxes = np.concatenate(furniture + [wall_boxes(config)])
        else:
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

    def cast(self, origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """First surface hit of rays from ``origin`` (inside the free space).

        Args:
            origin: common ray origin. # [3]
            dirs: ray directions (any length). # [N, 3]
            boxes: indices of the boxes the rays can reach (None: all); the others are not
                tested (:meth:`_boxes_in_view`).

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
            for b in range(len(self.boxes)) if boxes is None else boxes:
                lo, hi = self.boxes[b]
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
        in_view = self._boxes_in_view(camera)
        centre = camera.center
        focal = math.sqrt(camera.fx * camera.fy)
        rgb = np.empty((H * W, 3), dtype=np.float32)
        depth = np.empty(H * W, dtype=np.float32)
        for s in range(0, H * W, _CHUNK):
            sl = slice(s, s + _CHUNK)
            # camera-frame points at z = 1, so t along the world rays is the camera z of the hit
            rays = lift_pixels(uv[sl], np.ones(len(uv[sl])), camera.K, np.eye(4)) @ camera.R
            t, face = self.cast(centre, rays, in_view)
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

    def _boxes_in_view(self, camera: Camera) -> np.ndarray:
        """Indices of the boxes that may meet the camera's view frustum (:func:`_in_frustum`:
        no ray through a pixel reaches the others, so the render is the same). # [B'] int64"""
        if len(self.boxes) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.nonzero(_in_frustum(self.boxes, camera))[0]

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
        """Whether each point [N, 3] is in the frustum of, and unoccluded from, some camera.

        A building's points are taken room by room (:func:`room_of`), each room's with only
        the cameras whose frustum meets the room, nearest first: the answer does not depend
        on the order, and the nearest cameras see most points, so few are tested often."""
        if self.config.num_rooms == 1 or not cameras:
            return self._seen_by(points, cameras)
        seen = np.zeros(len(points), dtype=bool)
        rooms = room_of(self.config, points[:, :2])
        half = np.append(np.asarray(self.config.room_size[:2]) / 2 + 0.01, 0.0)
        mids = np.pad(room_centres(self.config), ((0, 0), (0, 1)))  # [R, 3] floor centres
        boxes = np.stack([mids - half + [0, 0, self.lo[2] - 0.01],
                          mids + half + [0, 0, self.hi[2] + 0.01]], axis=1)  # [R, 2, 3]
        meets = np.stack([_in_frustum(boxes, c) for c in cameras])  # [V, R]
        centres = np.array([c.center for c in cameras])  # [V, 3]
        for r in np.unique(rooms):
            idx = np.flatnonzero(rooms == r)
            dist = np.linalg.norm(centres - boxes[r].mean(0), axis=1)
            near = [i for i in np.argsort(dist, kind="stable") if meets[i, r]]
            seen[idx] = self._seen_by(points[idx], [cameras[i] for i in near])
        return seen

    def _seen_by(self, points: np.ndarray, cameras: list[Camera]) -> np.ndarray:
        """:meth:`_seen` by testing the cameras in turn: each camera tests only the points not
        yet seen, the occlusion only for those in its frustum and only against the boxes
        that meet the frustum (the segment from the camera to a point in its frustum lies in
        the frustum). # [N] bool"""
        seen = np.zeros(len(points), dtype=bool)
        for cam in cameras:
            idx = np.flatnonzero(~seen)
            if len(idx) == 0:
                break
            uv, z = project_points(points[idx], cam.K, cam.w2c)
            ok = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
                uv[:, 1] < cam.height)
            idx = idx[ok]
            boxes = self._boxes_in_view(cam) if len(idx) else ()
            centre = cam.center
            if len(boxes):  # nearest boxes first: they hide the most
                mid = self.boxes[boxes].mean(1)
                boxes = boxes[np.argsort(np.linalg.norm(mid - centre, axis=1))]
            with np.errstate(divide="ignore", invalid="ignore"):
                for b in boxes:
                    p = points[idx]
                    inv = 1.0 / (centre - p)  # segment p -> camera, parameter in (0, 1)
                    lo, hi = self.boxes[b]
                    t1, t2 = (lo - p) * inv, (hi - p) * inv
                    t_near = np.minimum(t1, t2).max(1)
                    t_far = np.maximum(t1, t2).min(1)
                    idx = idx[~((t_near < t_far) & (t_far > 0) & (t_near < 1))]
                    if len(idx) == 0:
                        break
            seen[idx] = True
        return seen


def _in_frustum(boxes: np.ndarray, camera: Camera) -> np.ndarray:
    """Whether each box # [B, 2, 3] (min, max corners) may meet the camera's view frustum: a
    box whose eight corners all lie behind the camera or outside one side of the image does
    not. # [B] bool"""
    corner = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])
    pts = np.where(corner[None].astype(bool), boxes[:, 1:2], boxes[:, :1])  # [B, 8, 3]
    cam = pts @ camera.R.T + camera.t  # [B, 8, 3] camera frame
    x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
    outside = ((z <= 0).all(1)
               | (x * camera.fx < -camera.cx * z).all(1)
               | (x * camera.fx > (camera.width - camera.cx) * z).all(1)
               | (y * camera.fy < -camera.cy * z).all(1)
               | (y * camera.fy > (camera.height - camera.cy) * z).all(1))
    return ~outside


def _apply_lighting(rgb: np.ndarray, strength: float) -> np.ndarray:
    """Deterministic global lighting change: darker and warmer with ``strength`` in [0, 1].

    ``rgb * (1 - strength * (0.25, 0.35, 0.45)) + strength * (0.08, 0.04, 0.0)``, clipped.
    """
    gain = 1.0 - strength * np.array([0.25, 0.35, 0.45], dtype=np.float32)
    shift = strength * np.array([0.08, 0.04, 0.0], dtype=np.float32)
    return np.clip(rgb * gain + shift, 0.0, 1.0).astype(np.float32)


def render_view(camera: Camera, config: SyntheticConfig = SyntheticConfig(),
                lighting: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Render any camera of the room of ``config`` (any resolution).

    Builds the room each call; to render many views build a :class:`SyntheticRoom` once.

    Returns:
        ``(rgb, depth)``: # [H, W, 3] float32 in [0, 1] and camera z # [H, W] float32.
    """
    return SyntheticRoom.from_config(config).render(camera, lighting)
