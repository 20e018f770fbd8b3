"""Ground-truth camera trajectories of the room (mapping and query paths) and its surface points."""

from __future__ import annotations

import numpy as np

from stdloc.cameras import Camera
from stdloc.data.frames import PointCloud
from stdloc.data.synthetic.building import (
    DOOR_SHARE,
    door_centres,
    door_walk,
    room_centres,
    split_views,
)
from stdloc.data.synthetic.config import SyntheticConfig
from stdloc.data.synthetic.room import SyntheticRoom, _ellipse_radii
from stdloc.geometry import look_at

__all__ = ["room_point_cloud", "synthetic_cameras"]


def _path_poses(config: SyntheticConfig, which: str, n: int, outward: bool,
                rng: np.random.Generator, radii: str | None = None,
                z_offset: np.ndarray | float = 0.0,
                centre: np.ndarray | None = None) -> list[np.ndarray]:
    """Smooth closed path of ``n`` poses on an ellipse, looking outward or across the room.

    ``which`` picks the motion pattern (``"train"`` or ``"test"``), ``radii`` the ellipse
    (default: ``which``'s), ``z_offset`` shifts the heights (m) and ``centre`` the ellipse
    (a building's room, ``(x, y)``).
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
    if centre is not None:
        eyes[:, :2] += centre
    dirs = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    return [look_at(e, e + d) for e, d in zip(eyes, dirs, strict=True)]


def _room_paths(config: SyntheticConfig, n_train: int, n_test: int, rng: np.random.Generator,
                centre: np.ndarray | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """One room's mapping and query poses (:func:`_trajectories`), around ``centre``.

    Mapping views: a third on an ellipse just outside the queries' (their motion pattern,
    heights alternately 0.2 m above and below, so queries are seen from nearby at the same
    range), the rest half looking outward and half across the room from a wider ellipse.
    Queries: their own path.
    """
    n_inner = n_train // 3
    n_out = (n_train - n_inner + 1) // 2
    n_across = n_train - n_inner - n_out
    updown = 0.2 * (1.0 - 2.0 * (np.arange(n_inner) % 2))
    train = (_path_poses(config, "train", n_out, True, rng, centre=centre)
             + _path_poses(config, "train", n_across, False, rng, centre=centre)
             + _path_poses(config, "test", n_inner, True, rng, radii="inner", z_offset=updown,
                           centre=centre))
    return train, _path_poses(config, "test", n_test, True, rng, centre=centre)


def _building_paths(config: SyntheticConfig, rng: np.random.Generator
                    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A building's poses (:mod:`stdloc.data.synthetic.building`): every room's paths, in
    room order, then the walks through every door (:data:`~building.DOOR_SHARE` of the
    mapping views, at least two per door)."""
    doors = door_centres(config)
    per_door = max(2, round(DOOR_SHARE * config.num_train / max(len(doors), 1)))
    rooms = split_views(config.num_train - per_door * len(doors), config.num_rooms)
    queries = split_views(config.num_test, config.num_rooms)
    centres = room_centres(config)
    train: list[np.ndarray] = []
    test: list[np.ndarray] = []
    for centre, n_train, n_test in zip(centres, rooms, queries, strict=True):
        t, q = _room_paths(config, n_train, n_test, rng, centre)
        train += t
        test += q
    for a, b, _ in doors:
        train += [look_at(e, e + d) for e, d in door_walk(config, centres[a], centres[b],
                                                          per_door)]
    return train, test


def _trajectories(config: SyntheticConfig, room: SyntheticRoom, rng: np.random.Generator
                  ) -> tuple[list[Camera], list[Camera]]:
    """Mapping and query cameras (:func:`_room_paths`; a building's per room and through its
    doors); checks every centre keeps ``min_clearance`` to the surfaces."""
    if config.num_rooms > 1:
        if config.num_train < 3 * config.num_rooms:
            raise ValueError(f"num_train={config.num_train} is too few for "
                             f"{config.num_rooms} rooms (at least 3 per room)")
        train, test = _building_paths(config, rng)
    else:
        train, test = _room_paths(config, config.num_train, config.num_test, rng)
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


def room_point_cloud(config: SyntheticConfig = SyntheticConfig()) -> PointCloud:
    """The surface points :func:`generate` writes to the COLMAP model of ``config``."""
    rng = np.random.default_rng(config.seed)
    room = SyntheticRoom._from_rng(config, rng)
    train, _ = _trajectories(config, room, rng)
    return room.sample_points(config.total_points, train, rng)
