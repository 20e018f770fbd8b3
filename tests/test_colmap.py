"""Tests for COLMAP model reading and writing (stdloc.data.colmap)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from stdloc.cameras import Camera
from stdloc.data.colmap import find_model_dir, read_colmap, write_colmap
from stdloc.data.frames import Frame, PointCloud


def _random_w2c(rng: np.random.Generator) -> np.ndarray:
    w2c = np.eye(4)
    w2c[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    w2c[:3, 3] = rng.normal(size=3) * 3.0
    return w2c


def _frames(root: Path, n: int = 7, seed: int = 0) -> list[Frame]:
    """Frames with two distinct intrinsics/resolutions and random poses."""
    rng = np.random.default_rng(seed)
    intr = [(500.123456789, 498.5, 320.25, 239.75, 640, 480), (300.0, 300.0, 80.5, 60.0, 160, 120)]
    frames = []
    for i in range(n):
        fx, fy, cx, cy, w, h = intr[i % 2]
        cam = Camera.from_params(fx, fy, cx, cy, w, h, _random_w2c(rng))
        name = f"seq{i % 3}/{i:04d}.png"
        frames.append(Frame(name, root / "images" / name, cam, "train"))
    return frames


def _points(n: int = 200, seed: int = 1) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.normal(size=(n, 3)) * 5.0, rng.random((n, 3)))


def _touch_images(root: Path, frames: list[Frame]) -> None:
    for f in frames:
        f.image_path.parent.mkdir(parents=True, exist_ok=True)
        f.image_path.write_bytes(b"")


def _write_custom_model(model_dir: Path, camera: pycolmap.Camera, names: list[str]) -> None:
    """A model with one given camera and identity-ish poses, written by pycolmap directly."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for i, name in enumerate(names, start=1):
        image = pycolmap.Image(name=name, camera_id=camera.camera_id, image_id=i)
        pose = np.concatenate([np.eye(3), [[0.0], [0.0], [float(i)]]], 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose))
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(model_dir))


def test_round_trip(tmp_path: Path) -> None:
    frames, points = _frames(tmp_path), _points()
    model = write_colmap(tmp_path / "sparse" / "0", frames, points)
    assert model == tmp_path / "sparse" / "0"
    assert {p.name for p in model.iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    assert [p.name for p in (tmp_path / "sparse").iterdir()] == ["0"]  # no temp dir left
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_cameras() == 2
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}

    scene = read_colmap(tmp_path, check_images=False)
    by_name = {f.name: f for f in scene.frames}
    assert sorted(by_name) == sorted(f.name for f in frames)
    assert [f.name for f in scene.frames] == sorted(by_name)
    for f in frames:
        g = by_name[f.name]
        np.testing.assert_allclose(g.camera.w2c, f.camera.w2c, rtol=0, atol=1e-9)
        np.testing.assert_allclose(g.camera.K, f.camera.K, rtol=0, atol=1e-9)
        assert (g.camera.width, g.camera.height) == (f.camera.width, f.camera.height)
        assert g.split == "train" and g.depth_path is None
        assert g.image_path == tmp_path / "images" / f.name
    np.testing.assert_allclose(scene.points.xyz, points.xyz, rtol=0, atol=1e-9)
    np.testing.assert_allclose(scene.points.rgb, points.rgb, rtol=0, atol=0.5 / 255 + 1e-12)
    assert scene.info["model_format"] == "binary" and scene.info["num_points3D"] == 200


def test_round_trip_text_and_legacy_models(tmp_path: Path) -> None:
    frames = _frames(tmp_path, n=4)
    write_colmap(tmp_path / "bin", frames, _points(20))
    rec = pycolmap.Reconstruction(str(tmp_path / "bin"))
    (tmp_path / "txt").mkdir()
    rec.write_text(str(tmp_path / "txt"))
    text = read_colmap(tmp_path, sparse_dir="txt", check_images=False)
    assert text.info["model_format"] == "text"
    binary = read_colmap(tmp_path, sparse_dir="bin", check_images=False)
    for a, b in zip(text.frames, binary.frames, strict=True):
        assert a.name == b.name
        np.testing.assert_allclose(a.camera.w2c, b.camera.w2c, atol=1e-9)
        np.testing.assert_allclose(a.camera.K, b.camera.K, atol=1e-9)
    # a pre-rig model (COLMAP < 3.12 writes no rigs/frames files) reads the same
    for extra in ("rigs.bin", "frames.bin"):
        (tmp_path / "bin" / extra).unlink(missing_ok=True)
    legacy = read_colmap(tmp_path, sparse_dir="bin", check_images=False)
    for a, b in zip(legacy.frames, binary.frames, strict=True):
        np.testing.assert_allclose(a.camera.w2c, b.camera.w2c, atol=1e-12)


def test_model_dir_lookup_order(tmp_path: Path) -> None:
    frames = _frames(tmp_path, n=2)
    write_colmap(tmp_path / "sparse", frames)
    assert find_model_dir(tmp_path) == (tmp_path / "sparse", "binary")
    write_colmap(tmp_path / "sparse" / "0", frames)
    assert find_model_dir(tmp_path) == (tmp_path / "sparse" / "0", "binary")
    assert read_colmap(tmp_path, check_images=False).points is None


def test_simple_pinhole_and_zero_distortion(tmp_path: Path) -> None:
    cam = pycolmap.Camera(camera_id=5, model="SIMPLE_PINHOLE", width=100, height=80,
                          params=[90.0, 50.0, 40.0])
    _write_custom_model(tmp_path / "a", cam, ["x.png"])
    (frame,) = read_colmap(tmp_path, sparse_dir="a", check_images=False).frames
    np.testing.assert_allclose(frame.camera.K, [[90, 0, 50], [0, 90, 40], [0, 0, 1]])
    np.testing.assert_allclose(frame.camera.center, [0.0, 0.0, -1.0], atol=1e-12)
    cam = pycolmap.Camera(camera_id=2, model="OPENCV", width=100, height=80,
                          params=[90.0, 91.0, 50.0, 40.0, 0.0, 0.0, 0.0, 0.0])
    _write_custom_model(tmp_path / "b", cam, ["y.png"])
    (frame,) = read_colmap(tmp_path, sparse_dir="b", check_images=False).frames
    assert (frame.camera.fx, frame.camera.fy) == (90.0, 91.0)


@pytest.mark.parametrize("model,params", [
    ("SIMPLE_RADIAL", [90.0, 50.0, 40.0, 0.1]),
    ("OPENCV", [90.0, 90.0, 50.0, 40.0, 0.1, 0.0, 0.0, 0.0]),
    ("OPENCV_FISHEYE", [90.0, 90.0, 50.0, 40.0, 0.0, 0.0, 0.0, 0.0]),
])
def test_distorted_camera_is_a_clear_error(tmp_path: Path, model: str,
                                           params: list[float]) -> None:
    cam = pycolmap.Camera(camera_id=7, model=model, width=100, height=80, params=params)
    _write_custom_model(tmp_path / "sparse" / "0", cam, ["a.png"])
    with pytest.raises(ValueError, match=rf"camera 7 uses the {model} model.*PINHOLE"):
        read_colmap(tmp_path, check_images=False)


def test_missing_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_colmap(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"sparse/0/cameras\.bin"):
        read_colmap(tmp_path)
    frames = _frames(tmp_path, n=3)
    model = write_colmap(tmp_path / "sparse" / "0", frames)
    (model / "images.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"sparse/0/images\.bin"):
        read_colmap(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"sparse/0/images\.bin"):
        read_colmap(tmp_path, sparse_dir="sparse/0")
    write_colmap(model, frames)
    _touch_images(tmp_path, frames[:2])
    with pytest.raises(FileNotFoundError, match=str(frames[2].image_path)):
        read_colmap(tmp_path)
    _touch_images(tmp_path, frames)
    assert len(read_colmap(tmp_path).frames) == 3


def test_split_lists(tmp_path: Path) -> None:
    frames = _frames(tmp_path, n=5)
    write_colmap(tmp_path / "sparse" / "0", frames)
    names = sorted(f.name for f in frames)
    (tmp_path / "test.txt").write_text(f"# queries\n{names[1]}\n\n{names[3]}\n")
    scene = read_colmap(tmp_path, check_images=False)  # only test.txt: the rest is train
    assert [f.name for f in scene.split("test")] == [names[1], names[3]]
    assert len(scene.split("train")) == 3

    (tmp_path / "train.txt").write_text("\n".join([names[0], names[2], names[4]]) + "\n")
    scene = read_colmap(tmp_path, check_images=False)
    assert [f.name for f in scene.split("test")] == [names[1], names[3]]

    (tmp_path / "train.txt").write_text("\n".join([names[0], names[2]]) + "\n")
    with pytest.raises(ValueError, match=rf"{names[4]}.*neither.*train\.txt.*test\.txt"):
        read_colmap(tmp_path, check_images=False)

    (tmp_path / "train.txt").write_text("\n".join([names[0], names[2], names[4], "ghost.png"]))
    with pytest.raises(ValueError, match=r"train\.txt lists 1 image.*ghost\.png"):
        read_colmap(tmp_path, check_images=False)

    (tmp_path / "train.txt").write_text("\n".join([names[0], names[1], names[2], names[4]]))
    with pytest.raises(ValueError, match=rf"{names[1]}.*in both"):
        read_colmap(tmp_path, check_images=False)


def test_depth_paths_and_custom_dirs(tmp_path: Path) -> None:
    frames = _frames(tmp_path, n=2)
    write_colmap(tmp_path / "model", frames)
    depth = tmp_path / "gt_depth" / Path(frames[0].name).with_suffix(".npy")
    depth.parent.mkdir(parents=True)
    np.save(depth, np.zeros((2, 2), np.float32))
    scene = read_colmap(tmp_path, images_dir="rgb", sparse_dir="model", depths_dir="gt_depth",
                        check_images=False)
    by_name = {f.name: f for f in scene.frames}
    assert by_name[frames[0].name].depth_path == depth
    assert by_name[frames[1].name].depth_path is None
    assert by_name[frames[1].name].image_path == tmp_path / "rgb" / frames[1].name


def test_write_rejects_what_colmap_cannot_store(tmp_path: Path) -> None:
    frames = _frames(tmp_path, n=2)
    with pytest.raises(ValueError, match="duplicate image names"):
        write_colmap(tmp_path / "m", [frames[0], frames[0]])
    K = frames[0].camera.K.copy()
    K[0, 1] = 0.5
    skewed = Frame("s.png", tmp_path / "s.png", Camera(K, np.eye(4), 640, 480), "train")
    with pytest.raises(ValueError, match="skew"):
        write_colmap(tmp_path / "m", [skewed])
