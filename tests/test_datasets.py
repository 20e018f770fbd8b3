"""Tests for the real-dataset readers, NVM conversion, preprocessing and alignment.

Fixtures are the tiny synthetic room exported in each real file format (stdloc.data.export),
plus small hand-written files that pin the axis conventions independently of the exporters.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from stdloc.cameras import Camera
from stdloc.data import FORMATS, Frame, detect_format, load_dataset, load_mask
from stdloc.data.align import (
    apply_similarity,
    robust_similarity_align,
    similarity_align,
    transform_w2c,
)
from stdloc.data.blender import load_json, random_frustum_points, read_blender
from stdloc.data.cambridge import read_cambridge, read_cambridge_list
from stdloc.data.colmap import UNDISTORT_MARKER, read_colmap, write_colmap
from stdloc.data.export import (
    default_alpha,
    export_7scenes,
    export_blender,
    export_cambridge,
    nvm_distort,
)
from stdloc.data.frames import Scene
from stdloc.data.nvm import (
    NvmFormatError,
    colmap_radial_from_nvm,
    nvm_to_colmap,
    read_nvm,
    write_nvm,
)
from stdloc.data.preprocess import apply_clahe, attach_masks, clahe_rgb
from stdloc.data.sevenscenes import PSEUDO_GT_URL, read_7scenes
from stdloc.data.synthetic import load_synthetic
from stdloc.geometry import lift_pixels, project_points, rotmat_to_quat
from stdloc.imageio import read_rgb

# ---------------------------------------------------------------------------------------------
# helpers


@pytest.fixture(scope="module")
def room(tiny_synthetic_dataset: Path) -> Scene:
    return load_synthetic(tiny_synthetic_dataset)


def _assert_same_frames(got: list[Frame], want: list[Frame], names: dict[str, str],
                        atol: float = 1e-6) -> None:
    """``got`` holds every frame of ``want`` (renamed by ``names``) with equal cameras."""
    by_name = {f.name: f for f in got}
    assert sorted(by_name) == sorted(names[f.name] for f in want)
    for w in want:
        g = by_name[names[w.name]]
        assert g.split == w.split
        assert (g.camera.width, g.camera.height) == (w.camera.width, w.camera.height)
        np.testing.assert_allclose(g.camera.K, w.camera.K, rtol=0, atol=atol)
        np.testing.assert_allclose(g.camera.w2c, w.camera.w2c, rtol=0, atol=atol)
        assert g.image_path.is_file()


def _assert_sees_depth_points(gt: Frame, camera: Camera, n: int = 40) -> None:
    """World points lifted from ``gt``'s depth map project back to their pixels in ``camera``."""
    depth = np.load(gt.depth_path).astype(np.float64)
    rng = np.random.default_rng(0)
    v, u = rng.integers(0, depth.shape[0], n), rng.integers(0, depth.shape[1], n)
    uv = np.stack([u + 0.5, v + 0.5], 1)
    X = lift_pixels(uv, depth[v, u], gt.camera.K, gt.camera.w2c)
    uv2, z = project_points(X, camera.K, camera.w2c)
    np.testing.assert_allclose(uv2, uv, rtol=0, atol=1e-6)
    np.testing.assert_allclose(z, depth[v, u], rtol=1e-6)


def _line_of(path: Path, needle: str) -> int:
    """1-based number of the first line of ``path`` containing ``needle``."""
    return next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if needle in ln)


# ---------------------------------------------------------------------------------------------
# 7-Scenes


def test_7scenes_round_trip(tmp_path: Path, room: Scene) -> None:
    names = export_7scenes(room, tmp_path / "chess")
    assert names[room.split("test")[0].name] == "seq-03/frame-000000.color.png"
    assert detect_format(tmp_path / "chess") == "7scenes"
    scene = load_dataset(tmp_path / "chess")
    _assert_same_frames(scene.frames, room.frames, names)
    assert scene.info["format"] == "7scenes"
    assert scene.info["sequences"] == {"train": ["seq-01", "seq-02"], "test": ["seq-03"]}
    np.testing.assert_allclose(scene.points.xyz, room.points.xyz, rtol=0, atol=1e-9)
    by_name = {f.name: f for f in scene.frames}
    for gt in (room.split("train")[3], room.split("test")[2]):
        _assert_sees_depth_points(gt, by_name[names[gt.name]].camera)

    # the binary model in the download's sfm_gt folder is found too; a sequence in no list
    # is left out
    shutil.rmtree(tmp_path / "chess" / "sparse")
    write_colmap(tmp_path / "chess" / "sfm_gt", scene.frames, scene.points)
    (tmp_path / "chess" / "TrainSplit.txt").write_text("Sequence1\n")
    scene = read_7scenes(tmp_path / "chess")
    assert {f.name.split("/")[0] for f in scene.split("train")} == {"seq-01"}
    assert len(scene.split("test")) == len(room.split("test"))


def test_7scenes_errors(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "fire"
    export_7scenes(room, root)
    (root / "TestSplit.txt").unlink()
    with pytest.raises(FileNotFoundError, match=rf"missing {re.escape(str(root))}/TestSplit"):
        read_7scenes(root)
    (root / "TestSplit.txt").write_text("sequence3\n\nseq4\n")
    with pytest.raises(ValueError, match=r"TestSplit\.txt:3: expected a sequence name like "
                                         r"'sequence1', got 'seq4'"):
        read_7scenes(root)
    (root / "TestSplit.txt").write_text("sequence2\n")
    with pytest.raises(ValueError, match=r"sequence2 is in both .*TrainSplit\.txt and "
                                         r".*TestSplit\.txt"):
        read_7scenes(root)
    (root / "TestSplit.txt").write_text("sequence3\n")
    shutil.rmtree(root / "sparse")
    with pytest.raises(FileNotFoundError, match=rf"no COLMAP reference model .*sfm_gt.*"
                                                rf"{re.escape(PSEUDO_GT_URL)}"):
        read_7scenes(root)
    frames = [Frame("seq-01/img.png", root / "x.png", room.frames[0].camera, "train")]
    write_colmap(root / "sparse" / "0", frames)
    with pytest.raises(ValueError, match=r"'seq-01/img\.png' .* not named "
                                         r"'seq-XX/frame-XXXXXX\.color\.png'"):
        read_7scenes(root, check_images=False)


# ---------------------------------------------------------------------------------------------
# Cambridge Landmarks and NVM


def test_cambridge_round_trip(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "ShopFacade"
    names = export_cambridge(room, root)
    assert detect_format(root) == "cambridge"
    scene = load_dataset(root)
    _assert_same_frames(scene.frames, room.frames, names)
    assert [f.split for f in scene.frames] == ["train"] * 16 + ["test"] * 6
    np.testing.assert_allclose(scene.points.xyz, room.points.xyz, rtol=0, atol=1e-12)
    np.testing.assert_allclose(scene.points.rgb, room.points.rgb, rtol=0, atol=0.5 / 255 + 1e-9)
    by_name = {f.name: f for f in scene.frames}
    for gt in (room.split("train")[0], room.split("test")[5]):
        _assert_sees_depth_points(gt, by_name[names[gt.name]].camera)
    # the list stores the camera centre and the world-to-camera quaternion (the NVM ones)
    gt = room.split("test")[1]
    line = (root / "dataset_test.txt").read_text().splitlines()[4]
    fields = line.split()
    assert fields[0] == "seq2/frame00002.png"
    np.testing.assert_allclose([float(v) for v in fields[1:4]], gt.camera.center, atol=1e-12)
    np.testing.assert_allclose([float(v) for v in fields[4:]], rotmat_to_quat(gt.camera.R),
                               atol=1e-12)
    nvm = read_nvm(root / "reconstruction.nvm").camera_by_name()["seq2/frame00002.jpg"]
    np.testing.assert_allclose(nvm.w2c, gt.camera.w2c, atol=1e-9)

    # a COLMAP model converted from the NVM, built on a 2x copy of the images, works as well
    model = nvm_to_colmap(root / "reconstruction.nvm", root / "sparse" / "0", image_size=(80, 60))
    rec = pycolmap.Reconstruction(str(model))
    for cam in rec.cameras.values():
        cam.rescale(160, 120)
    rec.write_binary(str(model))
    (root / "reconstruction.nvm").unlink()
    scene = read_cambridge(root)
    assert scene.info["reconstruction"] == str(model)
    _assert_same_frames(scene.frames, room.frames, names, atol=1e-9)
    np.testing.assert_allclose(scene.points.xyz, room.points.xyz, rtol=0, atol=1e-12)


def test_cambridge_convention_by_hand(tmp_path: Path) -> None:
    """Position is the camera centre, the quaternion the world-to-camera rotation."""
    R = Rotation.from_euler("xyz", [10.0, -20.0, 30.0], degrees=True).as_matrix()
    q = [float(v) for v in Rotation.from_matrix(R).as_quat()]  # x, y, z, w
    c = np.array([1.0, 2.0, 3.0])
    (tmp_path / "seq1").mkdir()
    Image.new("RGB", (64, 48)).save(tmp_path / "seq1" / "frame00001.png")
    pose = " ".join(repr(float(v)) for v in (*c, q[3], *q[:3]))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    (tmp_path / "dataset_train.txt").write_text(f"{header}seq1/frame00001.png {pose}\n")
    (tmp_path / "dataset_test.txt").write_text(header)
    (tmp_path / "reconstruction.nvm").write_text(
        f"NVM_V3\n\n1\nseq1/frame00001.jpg 50 {q[3]!r} {q[0]!r} {q[1]!r} {q[2]!r} 1 2 3 0 0\n"
        "\n0\n\n0\n")
    (frame,) = read_cambridge(tmp_path).frames
    np.testing.assert_allclose(frame.camera.center, c, atol=1e-12)
    np.testing.assert_allclose(frame.camera.R, R, atol=1e-12)
    ahead = c + R.T @ np.array([0.0, 0.0, 2.0])  # 2 units along the optical axis
    uv, z = project_points(ahead[None], frame.camera.K, frame.camera.w2c)
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-9)
    np.testing.assert_allclose(z, [2.0], atol=1e-12)
    assert read_cambridge(tmp_path).points is None


def test_cambridge_errors(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "KingsCollege"
    export_cambridge(room, root, radial=0.02)
    nvm = root / "reconstruction.nvm"
    with pytest.raises(ValueError, match=rf"{re.escape(str(nvm))}:4: camera "
                                         r"'seq1/frame00001\.jpg' has distortion \(RADIAL .*; 22 "
                                         r"of 22 listed images are distorted\).*undistort_dir"):
        read_cambridge(root)
    test_list = root / "dataset_test.txt"
    lines = test_list.read_text().splitlines()
    test_list.write_text("\n".join(lines[:5] + ["seq2/frame00099.png 1 2 3"] + lines[5:]))
    with pytest.raises(ValueError, match=rf"{re.escape(str(test_list))}:6: expected '<image> "
                                         r"X Y Z W P Q R'.*'seq2/frame00099\.png 1 2 3'"):
        read_cambridge(root)
    test_list.write_text("\n".join(lines + [lines[3]]))
    with pytest.raises(ValueError, match=r"dataset_test\.txt:10: image 'seq2/frame00001\.png' "
                                         r"is listed twice \(first on line 4\)"):
        read_cambridge_list(test_list)
    test_list.write_text("\n".join(lines + ["seq3/frame00001.png 0 0 0 1 0 0 0"]))
    with pytest.raises(ValueError, match=r"dataset_test\.txt:10: image 'seq3/frame00001\.png' "
                                         r"has no camera in .*reconstruction\.nvm"):
        read_cambridge(root)
    test_list.write_text("\n".join(lines))
    (root / "seq2" / "frame00003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"seq2/frame00003\.png not found"):
        read_cambridge(root, undistort_dir=tmp_path / "und")


def test_cambridge_undistorted(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "OldHospital"
    names = export_cambridge(room, root, radial=0.02)
    und = tmp_path / "undistorted"
    scene = load_dataset(root, undistort_dir=und)
    assert scene.info["format"] == "cambridge" and scene.info["undistorted"]
    assert [f.name for f in scene.frames] == [names[f.name] for f in
                                              room.split("train") + room.split("test")]
    by_name = {f.name: f for f in room.frames}
    inverse = {v: k for k, v in names.items()}
    for f in scene.frames:
        gt = by_name[inverse[f.name]]
        assert f.split == gt.split
        np.testing.assert_allclose(f.camera.w2c, gt.camera.w2c, atol=1e-9)
        assert f.image_path == und / "images" / f.name
        with Image.open(f.image_path) as im:
            assert im.size == (f.camera.width, f.camera.height)
        assert abs(f.camera.fx / gt.camera.fx - 1) < 0.05
    rec = pycolmap.Reconstruction(str(und / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    stamp = (und / UNDISTORT_MARKER).stat().st_mtime_ns
    again = load_dataset(root, undistort_dir=und)  # resumed: nothing redone
    assert (und / UNDISTORT_MARKER).stat().st_mtime_ns == stamp
    assert [f.name for f in again.frames] == [f.name for f in scene.frames]


def test_nvm_round_trip_and_colmap_conversion(tmp_path: Path, room: Scene) -> None:
    export_cambridge(room, tmp_path / "scene")
    model = read_nvm(tmp_path / "scene" / "reconstruction.nvm")
    assert len(model.cameras) == 22 and len(model.xyz) == 3000 and len(model.obs_xy) > 1000
    write_nvm(tmp_path / "copy.nvm", model)
    copy = read_nvm(tmp_path / "copy.nvm")
    for a, b in zip(model.cameras, copy.cameras, strict=True):
        assert (a.name, a.focal, a.radial) == (b.name, b.focal, b.radial)
        np.testing.assert_array_equal(a.w2c, b.w2c)
    for key in ("xyz", "rgb", "obs_point", "obs_camera", "obs_feature", "obs_xy"):
        np.testing.assert_array_equal(getattr(copy, key), getattr(model, key))

    names = {c.name: c.name[:-4] + ".png" for c in model.cameras}
    out = nvm_to_colmap(model, tmp_path / "sparse" / "0", image_size=(80, 60), names=names)
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_cameras() == 1 and rec.cameras[1].model.name == "SIMPLE_PINHOLE"
    np.testing.assert_allclose(rec.cameras[1].params, [model.cameras[0].focal, 40.0, 30.0])
    by_name = {im.name: im for im in rec.images.values()}
    for cam in model.cameras:
        im = by_name[names[cam.name]]
        np.testing.assert_allclose(im.cam_from_world().matrix(), cam.w2c[:3], atol=1e-9)
    assert rec.num_points3D() == 3000
    checked = 0
    for pid in sorted(rec.points3D)[:200]:
        p = rec.points3D[pid]
        np.testing.assert_allclose(p.xyz, model.xyz[pid - 1], atol=1e-12)
        for el in p.track.elements:
            im = rec.images[el.image_id]
            xy = im.points2D[el.point2D_idx].xy
            proj = rec.cameras[im.camera_id].img_from_cam(
                im.cam_from_world().matrix() @ np.append(p.xyz, 1.0))
            np.testing.assert_allclose(proj, xy, atol=1e-6)  # measurement + image centre
            checked += 1
    assert checked > 100
    # COLMAP reads the converted model like any other (poses, intrinsics, points)
    scene = read_colmap(tmp_path, check_images=False)
    np.testing.assert_allclose(scene.points.xyz, model.xyz, atol=1e-12)


def test_nvm_distortion_conversion(tmp_path: Path, room: Scene) -> None:
    """RADIAL (k1=-k, k2=3k^2) reproduces VisualSFM's inverse distortion well below 0.01 px."""
    k = 0.02
    export_cambridge(room, tmp_path / "s", radial=k)
    model = read_nvm(tmp_path / "s" / "reconstruction.nvm")
    rec = pycolmap.Reconstruction(str(nvm_to_colmap(model, tmp_path / "m", image_size=(80, 60))))
    assert {c.model.name for c in rec.cameras.values()} == {"RADIAL"}
    np.testing.assert_allclose(rec.cameras[1].params[3:], colmap_radial_from_nvm(k))
    cam = rec.cameras[1]
    f = cam.params[0]
    u = np.random.default_rng(1).uniform(-0.7, 0.7, (500, 2))  # normalised, image corners
    measured = nvm_distort(u, k) * f + [40.0, 30.0]
    errors = np.abs(cam.img_from_cam(np.c_[u, np.ones(len(u))]) - measured).max()
    first_order = pycolmap.Camera(camera_id=1, model="RADIAL", width=80, height=60,
                                  params=[f, 40.0, 30.0, -k, 0.0])
    errors1 = np.abs(first_order.img_from_cam(np.c_[u, np.ones(len(u))]) - measured).max()
    assert errors < 0.01 < errors1


def test_nvm_errors(tmp_path: Path) -> None:
    path = tmp_path / "m.nvm"
    cam = "a.jpg 50 1 0 0 0 0 0 0 0 0"
    cases = [
        ("NVM_V2\n", r"m\.nvm:1: expected the header 'NVM_V3', got 'NVM_V2'"),
        ("NVM_V3_R9T\n", r"m\.nvm:1: .*R9T variant is not supported"),
        ("NVM_V3 FixedK 1 2 3 4\n", r"m\.nvm:1: unsupported NVM header .*FixedK"),
        ("NVM_V3\n\ntwo\n", r"m\.nvm:3: expected the number of cameras .*got 'two'"),
        ("NVM_V3\n2\n" + cam + "\n", r"m\.nvm:4: unexpected end of file: expected camera 1"),
        ("NVM_V3\n1\na.jpg 50 1 0 0 0 0 0\n", r"m\.nvm:3: camera 0: expected 11 fields"),
        ("NVM_V3\n1\na.jpg -5 1 0 0 0 0 0 0 0 0\n", r"m\.nvm:3: camera 0 \(a\.jpg\): focal "
                                                     r"length must be positive"),
        ("NVM_V3\n1\n" + cam + "\n1\n0 0 1 9 9 9 1 0 0 1.5\n",
         r"m\.nvm:5: point 0: expected .*got 10 fields"),
        ("NVM_V3\n1\n" + cam + "\n1\n0 0 1 9 9 9 1 3 0 1.5 2\n",
         r"m\.nvm:5: point 0: measurement image index outside \[0, 0\]"),
        ("NVM_V3\n1\n" + cam + "\n1\n0 0 1 300 9 9 0\n", r"m\.nvm:5: point 0: colour"),
    ]
    for text, message in cases:
        path.write_text(text)
        with pytest.raises(NvmFormatError, match=message):
            read_nvm(path)
    path.write_text("NVM_V3\n1\n" + cam + "\n1\n0 0 1 9 9 9 1 0 7 1.5 2\n\n0\n")
    model = read_nvm(path)
    assert model.obs_feature.tolist() == [7] and model.obs_xy.tolist() == [[1.5, 2.0]]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_nvm(tmp_path / "none.nvm")


# ---------------------------------------------------------------------------------------------
# Blender / nerfstudio


def test_blender_round_trip_rgba(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "lego"
    names = export_blender(room, root)
    assert names[room.split("train")[2].name] == "train/r_2.png"
    assert '"file_path": "./train/r_2"' in (root / "transforms_train.json").read_text()
    assert detect_format(root) == "blender"
    bg = (0.0, 0.25, 1.0)
    scene = read_blender(root, background=bg, cache_dir=tmp_path / "cache",
                         num_random_points=300, seed=5)
    _assert_same_frames(scene.frames, room.frames, names, atol=1e-9)
    by_name = {f.name: f for f in scene.frames}
    for gt in (room.split("train")[7], room.split("test")[0]):
        got = by_name[names[gt.name]]
        _assert_sees_depth_points(gt, got.camera)
        assert got.image_path.is_relative_to(tmp_path / "cache")
        a = default_alpha(80, 60)[..., None] / 255.0
        want = np.round((read_rgb(gt.image_path) / 255.0 * a + np.array(bg) * (1 - a)) * 255)
        np.testing.assert_array_equal(read_rgb(got.image_path), want.astype(np.uint8))
    assert scene.info["points"] == "random" and len(scene.points) == 300
    again = read_blender(root, background=bg, cache_dir=tmp_path / "cache",
                         num_random_points=300, seed=5)  # composites reused, same points
    np.testing.assert_array_equal(again.points.xyz, scene.points.xyz)


def test_blender_axes_by_hand(tmp_path: Path) -> None:
    """OpenGL camera-to-world (camera at +5 z looking down -z, y up) read as OpenCV."""
    Image.new("RGBA", (40, 30), (255, 0, 0, 255)).save(tmp_path / "a.png")
    c2w = np.eye(4)
    c2w[2, 3] = 5.0
    frames = [{"file_path": "a", "transform_matrix": c2w.tolist()}]
    doc = {"camera_angle_x": 2 * np.arctan(20 / 30), "frames": frames}
    (tmp_path / "transforms_train.json").write_text(json.dumps(doc))
    (tmp_path / "transforms_test.json").write_text(json.dumps(doc | {"frames": frames}))
    with pytest.raises(ValueError, match="more than one frame"):
        read_blender(tmp_path)
    (tmp_path / "transforms_test.json").unlink()
    scene = read_blender(tmp_path, num_random_points=50, cache_dir=tmp_path / "c")
    cam = scene.frames[0].camera
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [30, 30, 20, 15], atol=1e-9)
    uv, z = project_points(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), cam.K, cam.w2c)
    np.testing.assert_allclose(uv[0], [20, 15], atol=1e-9)
    np.testing.assert_allclose(z, 5.0, atol=1e-12)
    assert uv[1, 0] > 20 and uv[2, 1] < 15  # world +x appears right, world +y (up) above
    assert read_rgb(scene.frames[0].image_path)[0, 0].tolist() == [255, 0, 0]


def test_nerfstudio_split_lists_points_and_clahe(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "ns"
    names = export_blender(room, root, layout="nerfstudio", alpha=None, with_points=True)
    assert detect_format(root) == "blender"
    scene = load_dataset(root, clahe=True, cache_dir=tmp_path / "cache")
    _assert_same_frames(scene.frames, room.frames, names, atol=1e-9)
    assert scene.info["layout"] == "nerfstudio" and scene.info["preprocess"] == ["clahe"]
    np.testing.assert_allclose(scene.points.xyz, room.points.xyz, atol=1e-12)
    np.testing.assert_allclose(scene.points.rgb, room.points.rgb, atol=0.5 / 255 + 1e-9)
    f = scene.frames[0]
    assert f.image_path == tmp_path / "cache" / "clahe" / f.name
    src = read_rgb(root / f.name)
    np.testing.assert_array_equal(read_rgb(f.image_path), clahe_rgb(src))
    # no split lists: every 8th frame (by path) is a query
    doc = json.loads((root / "transforms.json").read_text())
    del doc["train_filenames"], doc["test_filenames"]
    (root / "transforms.json").write_text(json.dumps(doc))
    scene = read_blender(root)
    assert {f.name for f in scene.split("test")} == set(sorted(names.values())[::8])


def test_transforms_errors(tmp_path: Path) -> None:
    Image.new("RGB", (40, 30)).save(tmp_path / "a.png")
    path = tmp_path / "transforms.json"
    good = np.eye(4).tolist()
    path.write_text('{\n  "fl_x": 30,\n  "frames": [\n    {"file_path": "a.png"\n  ]\n}\n')
    with pytest.raises(ValueError, match=r"transforms\.json:5:3: invalid JSON"):
        read_blender(tmp_path)
    text = ('{\n  "fl_x": 30,\n  "frames": [\n    {"file_path": "a.png",\n'
            f'     "transform_matrix": {json.dumps(good)}}},\n'
            '    {"file_path": "a.png"}\n  ]\n}\n')
    path.write_text(text)
    with pytest.raises(ValueError, match=r"transforms\.json: frames\[1\]: missing "
                                         r"'transform_matrix'"):
        read_blender(tmp_path)
    path.write_text(text.replace('{"file_path": "a.png"}', '{"file_path": "b"}'))
    with pytest.raises(FileNotFoundError, match=r"transforms\.json: frames\[1\]: image 'b' "
                                                r"not found"):
        read_blender(tmp_path)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    for frame, message in [
        ({"transform_matrix": bad.tolist()}, r"not a rigid camera-to-world transform"),
        ({"transform_matrix": good, "k1": 0.1}, r"lens distortion \{'k1': 0\.1\}"),
        ({"transform_matrix": good, "camera_model": "OPENCV_FISHEYE"}, r"not a pinhole model"),
        ({"transform_matrix": good, "w": 80, "h": 30}, r"image is 40x30 but the intrinsics "
                                                       r"are for 80x30"),
        ({"transform_matrix": [[1, 2]]}, r"must be a 4x4"),
    ]:
        doc = {"fl_x": 30, "frames": [{"file_path": "a.png"} | frame]}
        path.write_text(json.dumps(doc, indent=1))
        with pytest.raises(ValueError, match=r"transforms\.json: frames\[0\]: .*" + message):
            read_blender(tmp_path)
    path.write_text(json.dumps({"frames": [{"file_path": "a.png", "transform_matrix": good}]}))
    with pytest.raises(ValueError, match=r"transforms\.json: frames\[0\]: no focal length"):
        read_blender(tmp_path)
    # a half-size copy of the images rescales K with it
    path.write_text(json.dumps({"fl_x": 60, "w": 80, "h": 60,
                                "frames": [{"file_path": "a.png", "transform_matrix": good}]}))
    (frame,) = read_blender(tmp_path, num_random_points=10).frames
    np.testing.assert_allclose([frame.camera.fx, frame.camera.cx, frame.camera.cy], [30, 20, 15])
    assert load_json(path)["fl_x"] == 60
    # a top-level value is named as such
    path.write_text(json.dumps({"fl_x": "wide", "frames": [{"file_path": "a.png",
                                                            "transform_matrix": good}]}))
    with pytest.raises(ValueError, match=r"transforms\.json: top level: 'fl_x' must be a "
                                         r"finite number, got 'wide'"):
        read_blender(tmp_path)


def test_random_frustum_points(room: Scene) -> None:
    cams = [f.camera for f in room.split("train")]
    pts = random_frustum_points(cams, 400, seed=1, min_fraction=0.1)
    assert len(pts) == 400 and np.all(pts.rgb == 0.5)
    np.testing.assert_array_equal(random_frustum_points(cams, 400, seed=1,
                                                        min_fraction=0.1).xyz, pts.xyz)
    inside = np.zeros(len(pts), dtype=int)
    for c in cams:
        uv, z = project_points(pts.xyz, c.K, c.w2c)
        inside += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < c.height)
    assert inside.min() >= 2  # ceil(0.1 * 16)


# ---------------------------------------------------------------------------------------------
# COLMAP undistortion


def test_colmap_undistort_option(tmp_path: Path, room: Scene) -> None:
    root = tmp_path / "ds"
    frames = room.split("train")[:5]
    rec = pycolmap.Reconstruction()
    cam0 = frames[0].camera
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        camera_id=1, model="SIMPLE_RADIAL", width=80, height=60,
        params=[cam0.fx, cam0.cx, cam0.cy, 0.05]))
    for i, f in enumerate(frames, start=1):
        (root / "images" / f.name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f.image_path, root / "images" / f.name)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f.name, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(f.camera.w2c[:3]))
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_text(str(root / "sparse" / "0"))
    with pytest.raises(ValueError, match=r"camera 1 uses the SIMPLE_RADIAL model.*"
                                         r"undistort_dir"):
        load_dataset(root)
    und = tmp_path / "und"
    scene = load_dataset(root, undistort_dir=und)
    assert scene.info["undistorted_from"] == str(root / "sparse" / "0")
    for f, gt in zip(scene.frames, frames, strict=True):
        assert f.name == gt.name and f.depth_path is None
        assert f.image_path == und / "images" / f.name and f.image_path.is_file()
        np.testing.assert_allclose(f.camera.w2c, gt.camera.w2c, atol=1e-9)
    stamp = (und / UNDISTORT_MARKER).stat().st_mtime_ns
    load_dataset(root, undistort_dir=und)
    assert (und / UNDISTORT_MARKER).stat().st_mtime_ns == stamp
    rec.cameras[1].params = [cam0.fx, cam0.cx, cam0.cy, 0.02]  # another model: redone
    rec.write_text(str(root / "sparse" / "0"))
    load_dataset(root, undistort_dir=und)
    assert (und / UNDISTORT_MARKER).stat().st_mtime_ns != stamp
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not written by undistort_colmap"):
        load_dataset(root, undistort_dir=tmp_path / "other")


# ---------------------------------------------------------------------------------------------
# formats, preprocessing


def test_detect_format_and_dispatch(tmp_path: Path, tiny_synthetic_dataset: Path) -> None:
    assert detect_format(tiny_synthetic_dataset) == "synthetic"
    assert set(FORMATS) == {"colmap", "7scenes", "cambridge", "blender", "synthetic"}
    scene = load_dataset(tiny_synthetic_dataset, format="colmap")
    assert scene.info["format"] == "colmap" and len(scene.frames) == 22
    with pytest.raises(FileNotFoundError, match=r"cannot tell the dataset format .*"
                                                r"synthetic\.json.*transforms_train\.json.*"
                                                r"dataset_train\.txt.*TrainSplit\.txt.*sparse/0"):
        detect_format(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        detect_format(tmp_path / "nothing")
    with pytest.raises(ValueError, match=r"unknown dataset format 'nerf'"):
        load_dataset(tiny_synthetic_dataset, format="nerf")


def test_masks(tmp_path: Path, tiny_synthetic_dataset: Path, room: Scene) -> None:
    masks = tmp_path / "masks"
    want = {}
    rng = np.random.default_rng(0)
    for i, f in enumerate(room.frames):
        m = rng.random((60, 80)) > 0.3
        want[f.name] = m
        img = np.zeros((60, 80, 3), np.uint8)
        img[m, 2] = 1  # any nonzero channel marks a valid pixel
        # COLMAP's "<name>.png" for even frames, the extension replaced for odd ones
        path = masks / (f.name + ".png" if i % 2 == 0 else Path(f.name).with_suffix(".png"))
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(path)
    scene = load_dataset(tiny_synthetic_dataset, masks_dir=masks)
    assert scene.info["preprocess"] == ["masks"]
    for f in scene.frames:
        mask = load_mask(f)
        assert mask.dtype == torch.bool and mask.shape == (60, 80)
        np.testing.assert_array_equal(mask.numpy(), want[f.name])
    f = scene.frames[1]
    small = load_mask(f, (40, 30))
    # nearest-exact: output pixel j samples source index floor((j + 0.5) * 2) = 2j + 1
    np.testing.assert_array_equal(small.numpy(), want[f.name][1::2, 1::2])
    assert load_mask(room.frames[0], (20, 10)).all()  # no mask: everything valid
    name = room.frames[4].name  # an even frame: its mask is "<name>.png"
    os.remove(masks / (name + ".png"))
    with pytest.raises(FileNotFoundError, match=rf"no mask for image '{name}': expected "
                                                rf".*/masks/{name}\.png or .*/masks/{name} "
                                                r"\(1 of 22 frames lack one\)"):
        attach_masks(room.frames, masks)
    Image.new("L", (8, 8)).save(masks / name)
    with pytest.raises(ValueError, match=rf"{name} is 8x8 pixels but its image '{name}' is "
                                         r"80x60"):
        load_mask(attach_masks(room.frames, masks)[4])


def test_clahe_and_cache(tmp_path: Path, room: Scene) -> None:
    rgb = read_rgb(room.frames[0].image_path)
    flat = (rgb.astype(np.float64) * 0.3 + 80).astype(np.uint8)  # low contrast
    out = clahe_rgb(flat)
    assert out.shape == flat.shape and out.dtype == np.uint8
    assert out.mean(-1).std() > 1.5 * flat.mean(-1).std()
    grey = np.repeat(flat[..., :1], 3, axis=-1)
    eq = clahe_rgb(grey).astype(int)
    assert np.abs(eq - eq[..., :1]).max() <= 1  # luminance only: grey stays grey
    frames = room.frames[:3]
    cache = tmp_path / "clahe"
    done = apply_clahe(frames, cache)
    stamps = [f.image_path.stat().st_mtime_ns for f in done]
    assert [f.image_path for f in apply_clahe(frames, cache)] == [f.image_path for f in done]
    assert [f.image_path.stat().st_mtime_ns for f in done] == stamps  # reused
    apply_clahe(frames, cache, clip_limit=0.02)  # other parameters: redone
    assert done[0].image_path.stat().st_mtime_ns != stamps[0]


# ---------------------------------------------------------------------------------------------
# similarity alignment


def test_similarity_align_known_transforms() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    for seed, s in ((1, 0.3), (2, 1.0), (3, 17.0)):
        R = Rotation.random(random_state=seed).as_matrix()
        t = rng.normal(size=3) * 5
        s2, R2, t2 = similarity_align(src, apply_similarity(src, s, R, t))
        assert abs(s2 - s) < 1e-9 * s
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-8)
    # a mirrored target is not reachable: the result is still a proper rotation
    _, R3, _ = similarity_align(src, src * [1, 1, -1])
    assert np.linalg.det(R3) > 0.999
    s4, _, _ = similarity_align(src, 2 * src, with_scale=False)
    assert s4 == 1.0
    # outliers are trimmed by the robust variant
    R = Rotation.random(random_state=4).as_matrix()
    dst = apply_similarity(src, 2.0, R, [1.0, 2.0, 3.0]) + rng.normal(size=(20, 3)) * 1e-4
    dst[[3, 11]] += 5.0
    s5, R5, _, inliers = robust_similarity_align(src, dst)
    assert inliers.sum() == 18 and not inliers[3] and not inliers[11]
    assert abs(s5 - 2.0) < 1e-3
    np.testing.assert_allclose(R5, R, atol=1e-3)
    with pytest.raises(ValueError, match=r"same shape \[N, 3\]"):
        similarity_align(src, src[:, :2])
    with pytest.raises(ValueError, match="at least 3"):
        similarity_align(src[:2], src[:2])
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        similarity_align(line, line)


def test_transform_w2c_keeps_the_image(room: Scene) -> None:
    cam = room.frames[0].camera
    s, R, t = 2.5, Rotation.random(random_state=7).as_matrix(), np.array([0.3, -1.0, 4.0])
    pts = np.random.default_rng(2).normal(size=(30, 3)) + cam.center + 2 * cam.R[2]
    uv, z = project_points(pts, cam.K, cam.w2c)
    w2c = transform_w2c(cam.w2c, s, R, t)
    uv2, z2 = project_points(apply_similarity(pts, s, R, t), cam.K, w2c)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, s * z, atol=1e-9)
    np.testing.assert_allclose(Camera(cam.K, w2c, 80, 60).center,
                               apply_similarity(cam.center[None], s, R, t)[0], atol=1e-12)


def test_frame_constructor_is_backward_compatible(room: Scene) -> None:
    f = room.frames[0]
    g = Frame(f.name, f.image_path, f.camera, f.split, f.depth_path)
    assert g.mask_path is None and g.depth_path == f.depth_path
