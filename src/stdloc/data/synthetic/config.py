"""The :class:`SyntheticConfig` that defines a synthetic room dataset (seed, camera, layout)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from stdloc.cameras import Camera
from stdloc.configs import check_keys

__all__ = ["SyntheticConfig"]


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
        num_points: number of surface points per room in the COLMAP model (visible in a
            train view); a building's model holds :attr:`total_points`, so each room of it is
            as densely sampled as the single room.
        min_clearance: every camera centre keeps at least this distance to every surface (m).
        query_lighting_change: strength in ``[0, 1]`` of a deterministic global lighting change
            (darker, warmer) applied to query images; ``0`` (or ``False``) turns it off.
        rooms: ``(rows, columns)`` of a building of rooms of ``room_size`` each, joined by a
            door in every wall between neighbours (:mod:`stdloc.data.synthetic.building`);
            ``num_train`` and ``num_test`` are then split over the rooms and the doors.
            ``(1, 1)``: the single room.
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
    rooms: tuple[int, int] = (1, 1)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rooms", tuple(int(v) for v in self.rooms))
        if len(self.rooms) != 2 or min(self.rooms) < 1:
            raise ValueError(f"rooms must be (rows, columns) >= 1, got {self.rooms}")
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
    def num_rooms(self) -> int:
        """Rooms of the building (1: the single room)."""
        return self.rooms[0] * self.rooms[1]

    @property
    def total_points(self) -> int:
        """Surface points in the COLMAP model: ``num_points`` per room."""
        return self.num_points * self.num_rooms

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
