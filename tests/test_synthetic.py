"""Tests for the synthetic benchmark room (stdloc.data.synthetic)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from stdloc.data.colmap import read_colmap
from stdloc.data.synthetic import (
    FORMAT_VERSION,
    SyntheticConfig,
    SyntheticRoom,
    generate,
    is_complete,
    load_synthetic,
    render_view,
    room_point_cloud,
    synthetic_cameras,
)
from stdloc.data.synthetic import dataset as synthetic_dataset
from stdloc.geometry import lift_depth_map, look_at, project_points

# ---------------------------------------------------------------------------------------------
# helpers


def _files(root: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``root``."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _in_view(uv: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    return (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (
        uv[:, 1] < height)


def _depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth of the pixel containing each continuous ``uv`` (pixel (u, v) covers [u, u+1))."""
    ui = np.floor(uv).astype(int)
    return depth[ui[:, 1], ui[:, 0]]


@pytest.fixture(scope="module")
def room(tiny_synthetic_config: SyntheticConfig) -> SyntheticRoom:
    return SyntheticRoom.from_config(tiny_synthetic_config)


@pytest.fixture(scope="module")
def cameras(tiny_synthetic_config: SyntheticConfig) -> dict:
    return synthetic_cameras(tiny_synthetic_config)


# ---------------------------------------------------------------------------------------------
# config


def test_config_validation() -> None:
    cfg = SyntheticConfig()
    # a bool (or int) strength is stored as a float: the JSON of the config stays 0.0
    off = SyntheticConfig(query_lighting_change=False).query_lighting_change
    assert type(off) is float and off == 0.0
    with pytest.raises(TypeError):
        SyntheticConfig(widht=10)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="unknown SyntheticConfig keys.*widht"):
        SyntheticConfig.from_dict({"widht": 10})
    with pytest.raises(ValueError, match="width"):
        SyntheticConfig(width=0)
    with pytest.raises(ValueError, match="query_lighting_change"):
        SyntheticConfig(query_lighting_change=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.width = 3  # type: ignore[misc]


def test_config_json_round_trip() -> None:
    cfg = SyntheticConfig(seed=7, room_size=(5.0, 4.0, 3.0), query_lighting_change=0.3)
    again = SyntheticConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert isinstance(again.room_size, tuple)


def test_config_camera_intrinsics() -> None:
    cam = SyntheticConfig(width=160, height=120, fov_deg=90.0).camera()
    assert cam.fx == pytest.approx(80.0) and cam.fy == pytest.approx(80.0)
    assert (cam.cx, cam.cy, cam.width, cam.height) == (80.0, 60.0, 160, 120)


def test_too_many_boxes_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="could not place box"):
        SyntheticRoom.from_config(SyntheticConfig(num_boxes=60))


# ---------------------------------------------------------------------------------------------
# the generated dataset


def test_dataset_layout_and_read_back(tiny_synthetic_dataset: Path,
                                      tiny_synthetic_config: SyntheticConfig) -> None:
    root, cfg = tiny_synthetic_dataset, tiny_synthetic_config
    assert is_complete(root, cfg)
    meta = json.loads((root / "synthetic.json").read_text())
    assert meta["version"] == FORMAT_VERSION and SyntheticConfig.from_dict(meta["config"]) == cfg
    train = (root / "train.txt").read_text().split()
    test = (root / "test.txt").read_text().split()
    assert train == [f"train/{i:04d}.png" for i in range(cfg.num_train)]
    assert test == [f"test/{i:04d}.png" for i in range(cfg.num_test)]

    scene = read_colmap(root)
    assert len(scene.split("train")) == cfg.num_train
    assert len(scene.split("test")) == cfg.num_test
    assert {f.name for f in scene.split("train")} == set(train)
    assert {f.name for f in scene.split("test")} == set(test)
    assert scene.points is not None and len(scene.points) == cfg.num_points
    truth = synthetic_cameras(cfg)
    for f in scene.frames:
        split, idx = f.name.split("/")
        gt = truth[split][int(idx[:4])]
        np.testing.assert_allclose(f.camera.w2c, gt.w2c, atol=1e-9)
        np.testing.assert_allclose(f.camera.K, gt.K, atol=1e-9)
        assert f.image_path == root / "images" / f.name and f.image_path.is_file()
        assert f.depth_path == root / "depths" / split / (idx[:4] + ".npy")
    frame = scene.frames[0]
    img = np.asarray(Image.open(frame.image_path))
    depth = np.load(frame.depth_path)
    assert img.shape == (cfg.height, cfg.width, 3) and img.dtype == np.uint8
    assert depth.shape == (cfg.height, cfg.width) and depth.dtype == np.float32
    assert img.std() > 20  # textured, not flat
    loaded = load_synthetic(root)
    assert len(loaded.frames) == len(scene.frames)
    assert loaded.info["synthetic"]["config"] == cfg.to_dict()


def test_generate_is_deterministic(tmp_path: Path) -> None:
    cfg = SyntheticConfig(seed=1, width=48, height=36, num_train=4, num_test=2, num_points=500,
                          query_lighting_change=0.5)
    a = _files(generate(tmp_path / "a", cfg))
    b = _files(generate(tmp_path / "b", cfg))
    assert a.keys() == b.keys() and len(a) > 10
    for name in a:
        assert a[name] == b[name], name
    c = _files(generate(tmp_path / "c", dataclasses.replace(cfg, seed=2)))
    assert c["images/train/0000.png"] != a["images/train/0000.png"]


def test_generate_reuses_complete_dataset(tiny_synthetic_dataset: Path,
                                          tiny_synthetic_config: SyntheticConfig,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("regenerated a complete dataset")

    monkeypatch.setattr(synthetic_dataset, "_write_dataset", boom)
    assert generate(tiny_synthetic_dataset, tiny_synthetic_config) == tiny_synthetic_dataset


def test_generate_replaces_other_config_and_refuses_foreign_dirs(tmp_path: Path) -> None:
    cfg = SyntheticConfig(width=32, height=24, num_train=3, num_test=1, num_points=100)
    root = generate(tmp_path / "ds", cfg)
    cfg2 = dataclasses.replace(cfg, num_train=2)
    generate(root, cfg2)
    assert is_complete(root, cfg2) and not is_complete(root, cfg)
    assert len((root / "train.txt").read_text().split()) == 2
    assert not (root / "images" / "train" / "0002.png").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temp or old dirs left

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a stdloc synthetic dataset"):
        generate(foreign, cfg)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_an_interrupted_generate_resumes_with_the_same_files(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run killed after some views leaves no ``out_dir``, only its hidden partial folder;
    the next run of the same config renders just the views that were missing, and the
    dataset equals an uninterrupted run's (rendered in 2 processes), file for file."""
    cfg = SyntheticConfig(width=32, height=24, num_train=40, num_test=4, num_points=100)
    want = _files(generate(tmp_path / "whole", cfg, workers=2))
    rendered: list[str] = []
    real_write = synthetic_dataset._write_view

    def killed_after_five(room, root, view, config) -> None:
        if len(rendered) == 5:
            raise KeyboardInterrupt
        rendered.append(view[0])
        real_write(room, root, view, config)

    monkeypatch.setattr(synthetic_dataset, "_write_view", killed_after_five)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        generate(out, cfg)
    assert not out.exists()
    (partial,) = [p for p in tmp_path.iterdir() if p.name.startswith(".ds.partial-")]
    assert len(list((partial / "images").rglob("*.png"))) == 5

    rendered.clear()
    monkeypatch.setattr(synthetic_dataset, "_write_view",
                        lambda room, root, view, config: (rendered.append(view[0]),
                                                          real_write(room, root, view, config)))
    generate(out, cfg)
    assert len(rendered) == 44 - 5
    assert _files(out) == want
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "whole"]


def test_leftover_temp_dir_and_partial_dataset(tmp_path: Path) -> None:
    cfg = SyntheticConfig(width=32, height=24, num_train=3, num_test=1, num_points=100)
    out = tmp_path / "ds"
    # a killed run's temporary directory, complete but for the rename (it even has the json)
    generate(tmp_path / "donor", cfg)
    leftover = tmp_path / ".ds.tmp-killed"
    shutil.copytree(tmp_path / "donor", leftover)
    assert not is_complete(out, cfg)
    generate(out, cfg)
    assert is_complete(out, cfg)
    assert leftover.exists()  # untouched: it may belong to a run still in progress

    # a complete-looking dataset with a file missing is not complete and gets regenerated
    (out / "images" / "test" / "0000.png").unlink()
    assert not is_complete(out, cfg)
    generate(out, cfg)
    assert is_complete(out, cfg)
    assert (out / "images" / "test" / "0000.png").read_bytes() == (
        tmp_path / "donor" / "images" / "test" / "0000.png").read_bytes()


# ---------------------------------------------------------------------------------------------
# geometry of the ground truth


def test_depth_maps_lie_on_surfaces_and_agree_across_views(
        tiny_synthetic_dataset: Path, room: SyntheticRoom) -> None:
    scene = read_colmap(tiny_synthetic_dataset)
    frames = scene.split("train")
    lo, hi = room.lo, room.hi
    for fa in frames[::3]:
        ca = fa.camera
        pts = lift_depth_map(np.load(fa.depth_path).astype(np.float64), ca.K, ca.w2c)
        pts = pts.reshape(-1, 3)
        assert np.all(pts >= lo - 1e-4) and np.all(pts <= hi + 1e-4)
        assert np.abs(room.clearance(pts)).max() < 1e-4  # on a wall, the floor or a box
        # compare with the other view that sees most of these points
        overlap = [_in_view(*project_points(pts, f.camera.K, f.camera.w2c), f.camera.width,
                            f.camera.height).mean() if f is not fa else 0.0 for f in frames]
        fb = frames[int(np.argmax(overlap))]
        cb, db = fb.camera, np.load(fb.depth_path)
        uv, z = project_points(pts, cb.K, cb.w2c)
        vis = _in_view(uv, z, cb.width, cb.height)
        assert vis.mean() > 0.3
        rel = np.abs(_depth_at(db, uv[vis]) - z[vis]) / z[vis]
        assert np.median(rel) < 0.01
        assert (rel < 0.03).mean() > 0.75  # the rest: occlusions and depth edges


def test_depth_is_exact_camera_z() -> None:
    cfg = SyntheticConfig(width=64, height=48, num_boxes=0)
    eye = np.array([0.0, 0.0, 1.5])
    cam = cfg.camera(look_at(eye, eye + [1.0, 0.0, 0.0]))  # facing the wall x = +2
    _, depth = render_view(cam, cfg)
    centre_rows = depth[cfg.height // 2 - 1: cfg.height // 2 + 1]
    np.testing.assert_allclose(centre_rows, 2.0, atol=1e-5)  # plane facing the camera


def test_colmap_points_agree_with_depth_and_colour(tiny_synthetic_dataset: Path,
                                                   room: SyntheticRoom) -> None:
    scene = read_colmap(tiny_synthetic_dataset)
    xyz, rgb = scene.points.xyz, scene.points.rgb
    assert np.abs(room.clearance(xyz)).max() < 1e-6  # every point is on a surface
    for frame in scene.frames[::5]:
        cam = frame.camera
        depth = np.load(frame.depth_path)
        image = np.asarray(Image.open(frame.image_path), dtype=np.float64) / 255.0
        uv, z = project_points(xyz, cam.K, cam.w2c)
        vis = _in_view(uv, z, cam.width, cam.height)
        assert vis.sum() > 30
        d = _depth_at(depth, uv[vis])
        rel = (z[vis] - d) / d
        agree = np.abs(rel) < 0.02
        assert agree.mean() > 0.75  # the rest are occluded in this view
        assert (rel < -0.05).mean() < 0.05  # a point cannot float in front of the surface
        ui = np.floor(uv[vis][agree]).astype(int)
        assert np.abs(image[ui[:, 1], ui[:, 0]] - rgb[vis][agree]).mean() < 0.08


def test_point_cloud_is_on_visible_surfaces(tiny_synthetic_config: SyntheticConfig,
                                            tiny_synthetic_dataset: Path,
                                            room: SyntheticRoom) -> None:
    pc = room_point_cloud(tiny_synthetic_config)
    assert len(pc) == tiny_synthetic_config.num_points
    assert pc.rgb.min() >= 0 and pc.rgb.max() <= 1 and pc.rgb.std() > 0.05
    stored = read_colmap(tiny_synthetic_dataset).points
    np.testing.assert_allclose(stored.xyz, pc.xyz, atol=1e-12)
    np.testing.assert_allclose(stored.rgb, pc.rgb, atol=0.5 / 255 + 1e-9)
    on_floor = np.abs(pc.xyz[:, 2]) < 1e-9
    assert on_floor.sum() > 100
    for lo, hi in room.boxes:  # no point on the floor hidden under a box
        under = on_floor & np.all((pc.xyz[:, :2] > lo[:2]) & (pc.xyz[:, :2] < hi[:2]), axis=1)
        assert not under.any()


def test_queries_are_new_poses_inside_the_mapped_region(
        tiny_synthetic_dataset: Path, cameras: dict, room: SyntheticRoom,
        tiny_synthetic_config: SyntheticConfig) -> None:
    train, test = cameras["train"], cameras["test"]
    ctr = np.array([c.center for c in train])
    cte = np.array([c.center for c in test])
    dist = np.linalg.norm(cte[:, None] - ctr[None], axis=2)
    assert dist.min() > 0.2  # not copies of mapping poses
    assert np.all(cte[:, :2] > ctr[:, :2].min(0)) and np.all(cte[:, :2] < ctr[:, :2].max(0))
    assert room.clearance(np.concatenate([ctr, cte])).min() >= (
        tiny_synthetic_config.min_clearance)
    # each query's surface is mostly observed (unoccluded) by some mapping view
    root = tiny_synthetic_dataset
    train_depth = [np.load(root / "depths" / "train" / f"{i:04d}.npy") for i in range(len(train))]
    for j, q in enumerate(test):
        dq = np.load(root / "depths" / "test" / f"{j:04d}.npy").astype(np.float64)
        pts = lift_depth_map(dq, q.K, q.w2c).reshape(-1, 3)
        seen = np.zeros(len(pts), dtype=bool)
        for cam, depth in zip(train, train_depth, strict=True):
            uv, z = project_points(pts, cam.K, cam.w2c)
            vis = _in_view(uv, z, cam.width, cam.height)
            idx = np.flatnonzero(vis)
            seen[idx[np.abs(_depth_at(depth, uv[vis]) - z[vis]) < 0.02 * z[vis]]] = True
        assert seen.mean() > 0.85, f"query {j} is only {seen.mean():.0%} covered"


# ---------------------------------------------------------------------------------------------
# rendering


def test_render_view_matches_dataset_and_scales_with_resolution(
        tiny_synthetic_dataset: Path, cameras: dict, room: SyntheticRoom) -> None:
    cam = cameras["test"][2]
    rgb1, depth1 = room.render(cam)
    stored = np.asarray(Image.open(tiny_synthetic_dataset / "images" / "test" / "0002.png"))
    assert np.array_equal(np.round(rgb1 * 255).astype(np.uint8), stored)
    np.testing.assert_array_equal(depth1, np.load(
        tiny_synthetic_dataset / "depths" / "test" / "0002.npy"))

    W, H = cam.width, cam.height
    rgb2, depth2 = room.render(cam.rescaled(2 * W, 2 * H))
    assert rgb2.shape == (2 * H, 2 * W, 3) and depth2.shape == (2 * H, 2 * W)
    down = rgb2.reshape(H, 2, W, 2, 3).mean((1, 3))
    err = np.abs(down - rgb1).mean()
    assert err < 0.04
    assert np.corrcoef(down.ravel(), rgb1.ravel())[0, 1] > 0.95
    d_down = depth2.reshape(H, 2, W, 2).mean((1, 3))
    assert np.median(np.abs(d_down - depth1)) < 1e-3
    # the check is sharp enough to see a one-pixel principal-point error
    K = cam.K.copy()
    K[0, 2] += 1.0
    shifted, _ = room.render(type(cam)(K, cam.w2c, W, H))
    assert np.abs(down - shifted).mean() > 1.5 * err


def test_render_view_function_and_lighting(cameras: dict,
                                           tiny_synthetic_config: SyntheticConfig) -> None:
    cam = cameras["test"][0]
    rgb, depth = render_view(cam, tiny_synthetic_config)
    assert rgb.dtype == np.float32 and rgb.min() >= 0 and rgb.max() <= 1
    assert np.isfinite(depth).all() and depth.min() > 0.2
    lit, lit_depth = render_view(cam, tiny_synthetic_config, lighting=1.0)
    np.testing.assert_array_equal(depth, lit_depth)
    assert lit.mean() < rgb.mean() - 0.05  # darker
    assert (lit[..., 0] - lit[..., 2]).mean() > (rgb[..., 0] - rgb[..., 2]).mean()  # warmer


def test_query_lighting_change_only_affects_queries(tmp_path: Path) -> None:
    cfg = SyntheticConfig(width=32, height=24, num_train=2, num_test=2, num_points=100)
    plain = generate(tmp_path / "plain", cfg)
    lit = generate(tmp_path / "lit", dataclasses.replace(cfg, query_lighting_change=0.8))
    for name in ("train/0000.png", "train/0001.png"):
        assert (plain / "images" / name).read_bytes() == (lit / "images" / name).read_bytes()
    a = np.asarray(Image.open(plain / "images" / "test" / "0000.png"), dtype=float)
    b = np.asarray(Image.open(lit / "images" / "test" / "0000.png"), dtype=float)
    assert b.mean() < a.mean() - 10


def test_render_rejects_cameras_outside_the_free_space(room: SyntheticRoom,
                                                       tiny_synthetic_config: SyntheticConfig
                                                       ) -> None:
    outside = tiny_synthetic_config.camera(look_at([10.0, 0.0, 1.0], [0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="free space"):
        room.render(outside)
    lo, hi = room.boxes[0]
    inside_box = (lo + hi) / 2
    cam = tiny_synthetic_config.camera(look_at(inside_box, inside_box + [1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="free space"):
        room.render(cam)
