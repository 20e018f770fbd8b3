"""Cambridge Landmarks (PoseNet, Kendall et al. 2015) scenes.

A scene folder as downloaded from the University of Cambridge repository::

    KingsCollege/dataset_train.txt     mapping images with their poses
    KingsCollege/dataset_test.txt      query images with their poses
    KingsCollege/reconstruction.nvm    the VisualSFM reconstruction (intrinsics, points)
    KingsCollege/seq1/frame00001.png   the images (1920x1080)

``dataset_*.txt`` start with three header lines (``Visual Landmark Dataset V1``,
``ImageFile, Camera Position [X Y Z W P Q R]`` and a blank line), then one image per line::

    seq1/frame00001.png X Y Z W P Q R

Pose convention (the NVM convention the files were exported from; the same reading as hloc's
``colmap_from_nvm``, the official STDLoc converter and other public Cambridge loaders):
``X Y Z`` is the camera **centre** ``c`` in world coordinates and ``W P Q R`` is the
``(w, x, y, z)`` quaternion of the **world-to-camera** rotation ``R``, so
``w2c = [R | -R c]`` with OpenCV camera axes.

Intrinsics come from ``reconstruction.nvm`` (whose image names end in ``.jpg`` where the lists
say ``.png``: images are matched by name without extension): the per-image focal length, the
principal point at the image centre, and VisualSFM's radial distortion (as a COLMAP ``RADIAL``
camera, see :mod:`stdloc.data.nvm`) - or from a COLMAP model converted from it. The image size
is read from each image file. Cameras with distortion must be undistorted (``undistort_dir``:
the cameras are written as a COLMAP model and undistorted with ``pycolmap.undistort_images``);
without it they are rejected naming the NVM line (or the COLMAP camera). The reconstruction's
points are the initial point cloud. The poses always come from the lists.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import pycolmap

from stdloc.cameras import Camera
from stdloc.data.colmap import (
    find_model_dir,
    is_pinhole,
    load_reconstruction,
    pinhole_intrinsics,
    read_colmap,
    undistort_colmap,
    write_reconstruction,
)
from stdloc.data.frames import Frame, PointCloud, Scene
from stdloc.data.nvm import NvmCamera, NvmModel, colmap_radial_from_nvm, read_nvm
from stdloc.data.summary import log_scene
from stdloc.geometry import quat_to_rotmat
from stdloc.imageio import image_size

__all__ = ["LIST_FILES", "CambridgePose", "read_cambridge", "read_cambridge_list"]

logger = logging.getLogger(__name__)

#: Split list of each split.
LIST_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
_HEADER_LINES = 3  # lines at the top that may be header text instead of data


@dataclass(frozen=True, eq=False)
class CambridgePose:
    """One line of a ``dataset_*.txt`` file.

    Attributes:
        name: image path relative to the scene folder.
        center: camera centre in world coordinates. # [3]
        qvec: world-to-camera rotation, unit ``(w, x, y, z)``. # [4]
        line: 1-based line number in its file.
    """

    name: str
    center: np.ndarray
    qvec: np.ndarray
    line: int

    @property
    def w2c(self) -> np.ndarray:
        """World-to-camera transform ``[R | -R c]``. # [4, 4]"""
        R = quat_to_rotmat(self.qvec)
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ self.center
        return w2c


def read_cambridge_list(path: str | os.PathLike) -> list[CambridgePose]:
    """Parse a ``dataset_train.txt`` / ``dataset_test.txt`` file (module docstring format).

    Up to three leading lines that are not data are taken as the header; after them every
    non-blank line must be ``<image> X Y Z W P Q R``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a malformed line, a zero quaternion or a duplicate image; the message
            starts with ``path:line:``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Cambridge Landmarks list {path} does not exist")
    poses: list[CambridgePose] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        values = None
        if len(tokens) == 8:
            try:
                values = np.array([float(t) for t in tokens[1:]])
            except ValueError:
                values = None
        if values is None:
            if lineno <= _HEADER_LINES and not poses:
                continue  # header text
            raise ValueError(f"{path}:{lineno}: expected '<image> X Y Z W P Q R' (an image name "
                             f"and 7 numbers), got {raw.strip()!r}")
        if not np.isfinite(values).all():
            raise ValueError(f"{path}:{lineno}: non-finite pose for {tokens[0]!r}")
        if np.linalg.norm(values[3:]) < 1e-12:
            raise ValueError(f"{path}:{lineno}: zero quaternion for {tokens[0]!r}")
        if tokens[0] in seen:
            raise ValueError(f"{path}:{lineno}: image {tokens[0]!r} is listed twice (first on "
                             f"line {seen[tokens[0]]})")
        seen[tokens[0]] = lineno
        q = values[3:] / np.linalg.norm(values[3:])
        poses.append(CambridgePose(tokens[0], values[:3], q, lineno))
    return poses


def _stem(name: str) -> str:
    return str(PurePosixPath(name).with_suffix(""))


def _image_size(path: Path, fallback: tuple[int, int] | None, check: bool) -> tuple[int, int]:
    if path.is_file():
        return image_size(path)
    if check or fallback is None:
        raise FileNotFoundError(f"Cambridge Landmarks image {path} not found"
                                + ("" if check else " (and no image_size given)"))
    return fallback


@dataclass(frozen=True)
class _Entry:
    """A listed image with its split, pose and intrinsics at the image's own size."""

    split: str
    pose: CambridgePose
    camera: pycolmap.Camera
    where: str  # where the intrinsics come from, for error messages


#: image name, lazily read image size -> (camera at that size, where it is from), or None
_Lookup = Callable[[str, Callable[[], tuple[int, int]]], "tuple[pycolmap.Camera, str] | None"]


def _nvm_intrinsics(nvm: NvmModel, nvm_file: Path) -> _Lookup:
    """Cameras of the NVM model by image name (without extension)."""
    by_stem: dict[str, NvmCamera] = {}
    for cam in nvm.cameras:
        by_stem.setdefault(_stem(cam.name), cam)

    def lookup(name: str, size: Callable[[], tuple[int, int]]
               ) -> tuple[pycolmap.Camera, str] | None:
        cam = by_stem.get(_stem(name))
        if cam is None:
            return None
        w, h = size()
        if cam.radial == 0.0:
            model, params = "SIMPLE_PINHOLE", [cam.focal, w / 2.0, h / 2.0]
        else:
            model = "RADIAL"
            params = [cam.focal, w / 2.0, h / 2.0, *colmap_radial_from_nvm(cam.radial)]
        return (pycolmap.Camera(camera_id=1, model=model, width=w, height=h, params=params),
                f"{nvm_file}:{cam.line}: camera {cam.name!r}")

    return lookup


def _colmap_intrinsics(rec: pycolmap.Reconstruction, model_dir: Path) -> _Lookup:
    """Cameras of a COLMAP model by image name (without extension), rescaled to the image."""
    by_stem = {_stem(im.name): im for im in rec.images.values()}

    def lookup(name: str, size: Callable[[], tuple[int, int]]
               ) -> tuple[pycolmap.Camera, str] | None:
        im = by_stem.get(_stem(name))
        if im is None:
            return None
        cam = pycolmap.Camera(rec.cameras[im.camera_id].todict())
        w, h = size()
        where = f"{model_dir}: camera {im.camera_id} of image {im.name!r}"
        if (cam.width, cam.height) != (w, h):
            if abs(cam.width * h - cam.height * w) > max(w, h):
                raise ValueError(f"{where} is {cam.width}x{cam.height} but the image is "
                                 f"{w}x{h} (another aspect ratio)")
            cam.rescale(w, h)  # e.g. a model built on downscaled images
        return cam, where

    return lookup


def read_cambridge(
    root: str | os.PathLike,
    *,
    nvm_path: str | os.PathLike | None = None,
    model_dir: str | os.PathLike | None = None,
    undistort_dir: str | os.PathLike | None = None,
    check_images: bool = True,
    image_size: tuple[int, int] | None = None,
) -> Scene:
    """Read a Cambridge Landmarks scene (see the module docstring).

    The reconstruction that gives intrinsics and points is the NVM file, or a COLMAP model
    converted from it (e.g. with :func:`stdloc.data.nvm.nvm_to_colmap`, or a re-triangulated
    one): ``nvm_path`` or ``model_dir`` when given, else ``root/reconstruction.nvm``, else a
    COLMAP model in ``root/sparse/0``, ``root/sparse`` or ``root``. COLMAP cameras are rescaled
    to the image size when the model was built on a uniformly scaled copy. Images are matched
    to the reconstruction by name without extension.

    Args:
        root: the scene folder.
        nvm_path: the NVM reconstruction (relative to ``root``).
        model_dir: a COLMAP model folder instead (relative to ``root``).
        undistort_dir: where to undistort the images when the cameras have distortion
            (resumable, see :func:`stdloc.data.colmap.undistort_colmap`); frames then point
            to the undistorted images and their PINHOLE intrinsics.
        check_images: require every listed image to exist (its size is read from it).
        image_size: ``(width, height)`` used for missing images when ``check_images`` is off.

    Returns:
        A :class:`Scene` with frames in list order (train, then test), poses from the lists,
        intrinsics and points from the reconstruction; ``info["format"] == "cambridge"``.

    Raises:
        FileNotFoundError: a list, the reconstruction or an image is missing.
        ValueError: a malformed list or NVM (``path:line:``), an image without a camera in the
            reconstruction, or distortion without ``undistort_dir``.
    """
    root = Path(root).absolute()
    missing = [root / f for f in LIST_FILES.values() if not (root / f).is_file()]
    if missing:
        raise FileNotFoundError(f"not a Cambridge Landmarks scene: missing "
                                f"{', '.join(str(m) for m in missing)}")
    lists = {s: read_cambridge_list(root / f) for s, f in LIST_FILES.items()}
    if nvm_path is None and (model_dir is not None
                             or not (root / "reconstruction.nvm").is_file()):
        try:
            model, fmt = find_model_dir(root, model_dir)
        except FileNotFoundError as err:
            if model_dir is not None:
                raise
            raise FileNotFoundError(f"no reconstruction for the Cambridge Landmarks scene "
                                    f"{root}: expected {root / 'reconstruction.nvm'} or a "
                                    f"COLMAP model ({err})") from None
        rec = load_reconstruction(model, fmt)
        lookup, source = _colmap_intrinsics(rec, model), str(model)
        xyz = np.array([rec.points3D[i].xyz for i in sorted(rec.points3D)]).reshape(-1, 3)
        rgb = np.array([rec.points3D[i].color for i in sorted(rec.points3D)]).reshape(-1, 3)
        points = PointCloud(xyz, rgb / 255.0) if len(xyz) else None
        num_cameras = rec.num_images()
    else:
        nvm_file = root / (nvm_path if nvm_path is not None else "reconstruction.nvm")
        nvm = read_nvm(nvm_file)
        lookup, source = _nvm_intrinsics(nvm, nvm_file), str(nvm_file)
        points = nvm.points if len(nvm.xyz) else None
        num_cameras = len(nvm.cameras)
    entries: list[_Entry] = []
    seen: dict[str, str] = {}
    for split, poses in lists.items():
        for pose in poses:
            where = f"{root / LIST_FILES[split]}:{pose.line}"
            if pose.name in seen:
                raise ValueError(f"{where}: image {pose.name!r} is also in "
                                 f"{LIST_FILES[seen[pose.name]]}")
            seen[pose.name] = split
            found = lookup(pose.name, lambda p=pose: _image_size(root / p.name, image_size,
                                                                 check_images))
            if found is None:
                raise ValueError(f"{where}: image {pose.name!r} has no camera in {source}")
            entries.append(_Entry(split, pose, *found))
    distorted = [e for e in entries if not is_pinhole(e.camera)]
    if distorted and undistort_dir is None:
        e = distorted[0]
        raise ValueError(
            f"{e.where} has distortion ({e.camera.model.name} "
            f"{np.asarray(e.camera.params).tolist()}; {len(distorted)} of {len(entries)} "
            "listed images are distorted); pass undistort_dir=DIR "
            "(load_dataset(..., undistort_dir=DIR)) to undistort them with pycolmap")
    info = {"format": "cambridge", "reconstruction": source, "num_reconstruction_images":
            num_cameras, "undistorted": bool(distorted)}
    if distorted:
        scene = _undistorted(root, entries, points, Path(undistort_dir))
        scene = Scene(root, scene.frames, scene.points, {**info, **scene.info,
                                                         "format": "cambridge"})
    else:
        frames = []
        for e in entries:
            K = pinhole_intrinsics(e.camera)
            camera = Camera.from_params(*K, e.camera.width, e.camera.height, e.pose.w2c)
            frames.append(Frame(e.pose.name, root / e.pose.name, camera, e.split))
        scene = Scene(root, frames, points, info)
    log_scene(logger, scene, f"Cambridge Landmarks scene {root} (reconstruction {source})")
    return scene


def _undistorted(root: Path, entries: list[_Entry], points: PointCloud | None,
                 undistort_dir: Path) -> Scene:
    """Write the listed images as a distorted COLMAP model, undistort it, read the result."""
    rec = pycolmap.Reconstruction()
    for image_id, e in enumerate(entries, start=1):
        cam = pycolmap.Camera(e.camera.todict())
        cam.camera_id = image_id
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=e.pose.name, camera_id=image_id, image_id=image_id),
            pycolmap.Rigid3d(e.pose.w2c[:3, :]))
    if points is not None:
        colors = np.clip(np.round(points.rgb * 255.0), 0, 255).astype(np.uint8)
        for xyz, rgb in zip(points.xyz, colors, strict=True):
            rec.add_point3D(xyz, pycolmap.Track(), rgb)
    with tempfile.TemporaryDirectory(prefix="stdloc-cambridge-") as tmp:
        model = write_reconstruction(rec, Path(tmp) / "model")
        out = undistort_colmap(model, root, undistort_dir)
    splits = {e.pose.name: e.split for e in entries}
    scene = read_colmap(out, images_dir="images", sparse_dir="sparse", splits=splits)
    order = {e.pose.name: i for i, e in enumerate(entries)}
    frames = sorted(scene.frames, key=lambda f: order[f.name])
    return Scene(root, frames, scene.points, {**scene.info, "undistort_dir": str(out)})
