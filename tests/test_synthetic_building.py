"""The synthetic building (``SyntheticConfig.rooms``): deterministic files, walls with doors,
views in every room and through every door, and the frustum culling that keeps its renders
exact."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from stdloc.cli import main
from stdloc.data.synthetic import SyntheticConfig, SyntheticRoom, generate, load_synthetic
from stdloc.data.synthetic.building import (
    DOOR_HEIGHT,
    WALL_THICKNESS,
    door_centres,
    room_centres,
    room_of,
)
from stdloc.data.synthetic.trajectories import synthetic_cameras
from stdloc.geometry import look_at

BUILDING = SyntheticConfig(seed=1, width=80, height=60, num_train=40, num_test=6,
                           num_points=200, rooms=(2, 2))


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_building_files_are_deterministic_and_its_rooms_differ(tmp_path: Path) -> None:
    a = generate(tmp_path / "a", BUILDING)
    assert main(["synth", str(tmp_path / "b"), "--rooms", "2x2", "--seed", "1", "--width",
                 "80", "--height", "60", "--num-train", "40", "--num-test", "6",
                 "--num-points", "200"]) == 0
    assert _digest(a) == _digest(tmp_path / "b")
    scene = load_synthetic(a)
    assert scene.info["synthetic"]["config"]["rooms"] == [2, 2]
    assert len(scene.split("train")) == 40 and len(scene.split("test")) == 6
    # num_points is per room: every room is sampled about as densely as the single room
    assert len(scene.points) == BUILDING.total_points == 4 * 200
    per_room = np.bincount(room_of(BUILDING, scene.points.xyz[:, :2]), minlength=4)
    assert per_room.min() > 0.5 * BUILDING.num_points, per_room
    other = generate(tmp_path / "c", SyntheticConfig(**{**BUILDING.to_dict(), "seed": 2}))
    assert _digest(other) != _digest(a)


def test_bad_rooms_are_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"rooms must be \(rows, columns\) >= 1"):
        SyntheticConfig(rooms=(0, 2))
    with pytest.raises(ValueError, match="too few for 4 rooms"):
        synthetic_cameras(SyntheticConfig(num_train=8, rooms=(2, 2)))
    with pytest.raises(SystemExit):
        main(["synth", "/nonexistent", "--rooms", "2by2"])


def test_walls_block_the_view_except_through_their_doors() -> None:
    room = SyntheticRoom.from_config(BUILDING)
    centres = room_centres(BUILDING)
    a, b, door = door_centres(BUILDING)[0]  # rooms 0 and 1, side by side in x
    origin = np.array([*centres[a], 1.0])
    toward = np.array([*(centres[b] - centres[a]), 0.0])
    t, _ = room.cast(origin, toward[None])
    assert t[0] > 1.0  # through the door: past the wall, half-way between the centres
    beside = np.array([*(door + np.array([0.0, 1.0]) - centres[a]), 0.0])  # 1 m off the door
    t, face = room.cast(origin, beside[None])
    expected = (abs(beside[0]) - WALL_THICKNESS / 2) / abs(beside[0])
    assert t[0] == pytest.approx(expected) and face[0] >= 6
    up = np.array([*(centres[b] - centres[a]), 2 * (DOOR_HEIGHT + 0.3 - 1.0)])
    assert room.cast(origin, up[None])[0][0] < 0.51  # the lintel above the door


def test_every_room_has_queries_and_every_door_is_walked_through() -> None:
    cams = synthetic_cameras(BUILDING)
    test_rooms = room_of(BUILDING, np.array([c.center[:2] for c in cams["test"]]))
    assert sorted(set(test_rooms.tolist())) == [0, 1, 2, 3]
    train_xy = np.array([c.center[:2] for c in cams["train"]])
    for _, _, door in door_centres(BUILDING):
        assert np.linalg.norm(train_xy - door, axis=1).min() < 0.5
    assert len(set(room_of(BUILDING, train_xy).tolist())) == 4


def test_frustum_culling_leaves_renders_unchanged() -> None:
    room = SyntheticRoom.from_config(BUILDING)
    cams = synthetic_cameras(BUILDING)
    culled = [len(room._boxes_in_view(c)) for c in cams["train"]]
    assert min(culled) < len(room.boxes)  # some boxes are left out of some views
    centres = room_centres(BUILDING)
    views = cams["train"][::9] + [BUILDING.camera(look_at(np.array([*centres[0], 1.4]),
                                                          np.array([*centres[1], 1.2])))]
    for cam in views:
        every = np.arange(len(room.boxes))
        rgb, depth = room.render(cam)
        object.__setattr__(room, "_boxes_in_view", lambda _c, every=every: every)
        try:
            rgb_all, depth_all = room.render(cam)
        finally:
            object.__delattr__(room, "_boxes_in_view")
        np.testing.assert_array_equal(rgb, rgb_all)
        np.testing.assert_array_equal(depth, depth_all)
