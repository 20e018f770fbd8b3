"""A building of rooms joined by doors (``SyntheticConfig.rooms = (rows, columns)``).

The building is ``rows x columns`` rooms of ``room_size`` each, centred on ``x = y = 0``
(columns along +x, rows along +y; room ``(r, c)`` is index ``r * columns + c``). Each wall
between two neighbouring rooms is a floor-to-ceiling slab of :data:`WALL_THICKNESS` with a
door of :data:`DOOR_WIDTH` x :data:`DOOR_HEIGHT` in its middle: three boxes (the two sides and
the lintel), so the ray caster of :class:`~stdloc.data.synthetic.room.SyntheticRoom` needs
nothing new. Every room has ``num_boxes`` boxes on its floor, placed as in the single room.

Cameras (:func:`stdloc.data.synthetic.trajectories.synthetic_cameras`): every room has the
single room's three mapping paths and its query path around its own centre; every door is
walked through in both directions by :func:`door_walk` views, which see both rooms (the
overlap that joins a chunked map's pieces). The same config gives the same building, views
and files.
"""

from __future__ import annotations

import numpy as np

from stdloc.data.synthetic.config import SyntheticConfig

__all__ = ["DOOR_HEIGHT", "DOOR_WIDTH", "WALL_THICKNESS", "building_extent", "door_centres",
           "room_centres", "room_of", "split_views", "wall_boxes"]

WALL_THICKNESS = 0.1
DOOR_WIDTH = 1.0
DOOR_HEIGHT = 2.0
#: Share of the mapping views that walk through the doors.
DOOR_SHARE = 0.1


def building_extent(config: SyntheticConfig) -> tuple[np.ndarray, np.ndarray]:
    """The building's min and max corners. # [3], [3]"""
    rows, cols = config.rooms
    lx, ly, h = config.room_size
    return (np.array([-cols * lx / 2, -rows * ly / 2, 0.0]),
            np.array([cols * lx / 2, rows * ly / 2, h]))


def room_centres(config: SyntheticConfig) -> np.ndarray:
    """Each room's floor centre ``(x, y)``, room ``r * columns + c``. # [R * C, 2]"""
    rows, cols = config.rooms
    lx, ly, _ = config.room_size
    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([(c.ravel() + 0.5) * lx - cols * lx / 2,
                     (r.ravel() + 0.5) * ly - rows * ly / 2], 1)


def room_of(config: SyntheticConfig, xy: np.ndarray) -> np.ndarray:
    """The room each point ``(x, y)`` # [N, 2] stands in (a point on a wall: either). # [N]"""
    rows, cols = config.rooms
    lx, ly, _ = config.room_size
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c = np.clip(np.floor((xy[:, 0] + cols * lx / 2) / lx), 0, cols - 1).astype(np.int64)
    r = np.clip(np.floor((xy[:, 1] + rows * ly / 2) / ly), 0, rows - 1).astype(np.int64)
    return r * cols + c


def door_centres(config: SyntheticConfig) -> list[tuple[int, int, np.ndarray]]:
    """Every door: ``(room_a, room_b, centre (x, y))``, the walls along x first."""
    rows, cols = config.rooms
    centres = room_centres(config)
    doors = []
    for r in range(rows):
        for c in range(cols - 1):
            a, b = r * cols + c, r * cols + c + 1
            doors.append((a, b, (centres[a] + centres[b]) / 2))
    for r in range(rows - 1):
        for c in range(cols):
            a, b = r * cols + c, (r + 1) * cols + c
            doors.append((a, b, (centres[a] + centres[b]) / 2))
    return doors


def wall_boxes(config: SyntheticConfig) -> np.ndarray:
    """The walls between the rooms, three boxes per door (side, side, lintel). # [W, 2, 3]"""
    lx, ly, h = config.room_size
    half_t, half_d = WALL_THICKNESS / 2, DOOR_WIDTH / 2
    centres = room_centres(config)
    boxes = []
    for a, b, (x, y) in door_centres(config):
        # along: a wall at x = const running along y (the rooms side by side in x)
        along = abs(centres[b][0] - centres[a][0]) > 1e-9
        length = ly if along else lx
        lo_end, hi_end = (y - length / 2, y + length / 2) if along else (x - length / 2,
                                                                          x + length / 2)
        centre = y if along else x
        for s0, s1, z0 in ((lo_end, centre - half_d, 0.0), (centre + half_d, hi_end, 0.0),
                           (centre - half_d, centre + half_d, DOOR_HEIGHT)):
            if along:
                boxes.append([[x - half_t, s0, z0], [x + half_t, s1, h]])
            else:
                boxes.append([[s0, y - half_t, z0], [s1, y + half_t, h]])
    return np.array(boxes, dtype=np.float64).reshape(-1, 2, 3)


def split_views(total: int, parts: int) -> list[int]:
    """``total`` views over ``parts`` (the first ones get the remainder)."""
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


def door_walk(config: SyntheticConfig, a: np.ndarray, b: np.ndarray, n: int
              ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` views walking from room centre ``a`` to ``b`` # [2] and back through their door
    (from a quarter to three quarters of the way, alternately in each direction, looking along
    the walk with a slow sway): ``(eye # [3], direction # [3])`` each."""
    h = config.room_size[2]
    out = []
    for i in range(n):
        forward = i % 2 == 0
        s = 0.25 + 0.5 * (i // 2 + 0.5) / max((n + 1) // 2, 1)
        start, end = (a, b) if forward else (b, a)
        xy = start + s * (end - start)
        heading = np.arctan2(*(end - start)[::-1]) + 0.35 * np.sin(2.7 * i)
        pitch = -0.22 + 0.06 * np.sin(1.3 * i)
        eye = np.array([xy[0], xy[1], 0.56 * h + 0.1 * np.sin(0.9 * i)])
        out.append((eye, np.array([np.cos(heading) * np.cos(pitch),
                                   np.sin(heading) * np.cos(pitch), np.sin(pitch)])))
    return out
