"""Reading and writing COLMAP models (binary or text) through ``pycolmap``.

A COLMAP dataset directory looks like::

    root/images/<name>          the images (``Frame.name`` is the name stored in the model)
    root/sparse/0/              cameras, images, points3D (.bin or .txt); also ``root/sparse/``
    root/train.txt, test.txt    optional split lists, one image name per line
    root/depths/<name stem>.npy optional ground-truth depth (camera z) per image

COLMAP's conventions match :mod:`stdloc.cameras`: ``cam_from_world`` is ``w2c`` (OpenCV axes)
and pixel centres sit at +0.5. Only undistorted pinhole cameras are supported (``PINHOLE``,
``SIMPLE_PINHOLE``, or a distorted model whose distortion parameters are all zero).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from stdloc.cameras import Camera
from stdloc.data.frames import SPLITS, Frame, PointCloud, Scene

__all__ = ["MODEL_FILES", "SUPPORTED_MODELS", "find_model_dir", "read_colmap", "write_colmap"]

logger = logging.getLogger(__name__)

#: The three files of a COLMAP model (each ``.bin`` or ``.txt``).
MODEL_FILES = ("cameras", "images", "points3D")
#: Camera models read as they are.
SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
#: Distorted models accepted when every distortion parameter is exactly zero.
_ZERO_DISTORTION_OK = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def _model_format(model_dir: Path) -> str | None:
    """``"binary"`` or ``"text"`` if ``model_dir`` holds all three model files, else None."""
    for fmt, ext in (("binary", ".bin"), ("text", ".txt")):
        if all((model_dir / f"{s}{ext}").is_file() for s in MODEL_FILES):
            return fmt
    return None


def find_model_dir(root: str | os.PathLike, sparse_dir: str | os.PathLike | None = None
                   ) -> tuple[Path, str]:
    """Locate the COLMAP model of a dataset.

    Args:
        root: dataset root.
        sparse_dir: explicit model directory (relative paths are taken relative to ``root``);
            by default ``root/sparse/0``, then ``root/sparse``, then ``root``.

    Returns:
        ``(model_dir, format)`` with format ``"binary"`` or ``"text"``.

    Raises:
        FileNotFoundError: naming the exact file(s) expected.
    """
    root = Path(root)
    if sparse_dir is not None:
        model_dir = root / sparse_dir
        fmt = _model_format(model_dir)
        if fmt is None:
            missing = [str(model_dir / f"{s}.bin") for s in MODEL_FILES
                       if not (model_dir / f"{s}.bin").is_file()
                       and not (model_dir / f"{s}.txt").is_file()]
            detail = (f"missing {', '.join(missing)} (or the .txt equivalent)" if missing else
                      "it mixes .bin and .txt files; expected all three in one format")
            raise FileNotFoundError(f"incomplete COLMAP model in {model_dir}: {detail}")
        return model_dir, fmt
    for model_dir in (root / "sparse" / "0", root / "sparse", root):
        fmt = _model_format(model_dir)
        if fmt is not None:
            return model_dir, fmt
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} does not exist")
    expected = root / "sparse" / "0"
    missing = [str(expected / f"{s}.bin") for s in MODEL_FILES
               if not (expected / f"{s}.bin").is_file() and not (expected / f"{s}.txt").is_file()]
    raise FileNotFoundError(
        f"no COLMAP model found under {root}: expected {', '.join(missing) or expected} "
        "(or .txt equivalents; also looked in sparse/ and the root itself)")


def _camera_intrinsics(camera: pycolmap.Camera) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of an undistorted COLMAP camera, or a ``ValueError`` explaining."""
    model = camera.model.name
    params = np.asarray(camera.params, dtype=np.float64)
    if model == "PINHOLE":
        fx, fy, cx, cy = params
    elif model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
    elif model in _ZERO_DISTORTION_OK and not np.any(params[camera.extra_params_idxs()]):
        fx, fy = camera.focal_length_x, camera.focal_length_y
        cx, cy = camera.principal_point_x, camera.principal_point_y
    else:
        raise ValueError(
            f"COLMAP camera {camera.camera_id} uses the {model} model with parameters "
            f"{params.tolist()}; supported: {', '.join(SUPPORTED_MODELS)} (or "
            f"{', '.join(_ZERO_DISTORTION_OK)} with zero distortion). Undistort the images "
            "first, e.g. with `colmap image_undistorter`")
    return float(fx), float(fy), float(cx), float(cy)


def _read_list(path: Path) -> list[str]:
    """Image names in a split list (one per line; blank lines and ``#`` comments skipped)."""
    lines = (ln.strip() for ln in path.read_text().splitlines())
    return [ln for ln in lines if ln and not ln.startswith("#")]


def _assign_splits(root: Path, names: list[str]) -> dict[str, str]:
    """Split of each image name from ``root/train.txt`` and ``root/test.txt``.

    Both lists present: every name must be in exactly one. Only one present: the names not in
    it belong to the other split. Neither: everything is ``train``.
    """
    paths = {s: root / f"{s}.txt" for s in SPLITS}
    present = {s: p for s, p in paths.items() if p.is_file()}
    if not present:
        return dict.fromkeys(names, "train")
    lists = {s: _read_list(p) for s, p in present.items()}
    known = set(names)
    for s, lst in lists.items():
        unknown = sorted(set(lst) - known)
        if unknown:
            raise ValueError(f"{present[s]} lists {len(unknown)} image(s) not in the COLMAP "
                             f"model, e.g. {unknown[:3]}")
    if len(lists) == 2:
        both = sorted(set(lists["train"]) & set(lists["test"]))
        if both:
            raise ValueError(f"image(s) {both[:3]} are in both {paths['train']} and "
                             f"{paths['test']}")
    member = {n: s for s, lst in lists.items() for n in lst}
    if len(lists) == 1:
        (listed,) = lists
        other = next(s for s in SPLITS if s != listed)
        return {n: member.get(n, other) for n in names}
    missing = [n for n in names if n not in member]
    if missing:
        raise ValueError(f"image {missing[0]!r} (and {len(missing) - 1} more) is in neither "
                         f"{paths['train']} nor {paths['test']}")
    return member


def _read_points(rec: pycolmap.Reconstruction) -> PointCloud | None:
    """Points3D (sorted by id) with colours in [0, 1], or None if the model has none."""
    ids = sorted(rec.points3D.keys())
    if not ids:
        return None
    pts = [rec.points3D[i] for i in ids]
    xyz = np.array([p.xyz for p in pts], dtype=np.float64)
    rgb = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    return PointCloud(xyz, rgb)


def read_colmap(
    root: str | os.PathLike,
    images_dir: str | os.PathLike | None = None,
    sparse_dir: str | os.PathLike | None = None,
    *,
    depths_dir: str | os.PathLike | None = None,
    check_images: bool = True,
) -> Scene:
    """Read a COLMAP dataset into :class:`~stdloc.data.frames.Frame` records.

    Args:
        root: dataset root (split lists ``train.txt``/``test.txt`` are looked up here).
        images_dir: image folder (default ``root/images``; relative to ``root``).
        sparse_dir: model folder (default: ``root/sparse/0``, ``root/sparse`` or ``root``).
        depths_dir: depth folder (default ``root/depths``): image ``a/b.png`` gets
            ``depth_path = depths_dir/a/b.npy`` when that file exists.
        check_images: raise ``FileNotFoundError`` if an image file is missing.

    Returns:
        A :class:`Scene`: frames sorted by name, K at each camera's native resolution, ``w2c``
        from ``cam_from_world``; points3D as the point cloud (None if there are none).

    Raises:
        FileNotFoundError: a model file or image is missing (the message names the path).
        ValueError: an unsupported (distorted) camera model, or split lists that disagree
            with the model.
    """
    root = Path(root).absolute()
    model_dir, fmt = find_model_dir(root, sparse_dir)
    images_root = root / images_dir if images_dir is not None else root / "images"
    depths_root = root / depths_dir if depths_dir is not None else root / "depths"
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if fmt == "binary" else rec.read_text)(str(model_dir))
    except Exception as err:  # pycolmap raises plain RuntimeError / ValueError
        raise ValueError(f"could not read the {fmt} COLMAP model in {model_dir}: {err}") from err

    images = sorted(rec.images.values(), key=lambda im: im.name)
    unposed = [im.name for im in images if not im.has_pose]
    if unposed:
        logger.warning("skipping %d unregistered image(s) without a pose in %s, e.g. %s",
                       len(unposed), model_dir, unposed[:3])
    images = [im for im in images if im.has_pose]
    splits = _assign_splits(root, [im.name for im in images])
    intrinsics: dict[int, tuple[float, float, float, float]] = {}
    frames = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in intrinsics:
            intrinsics[im.camera_id] = _camera_intrinsics(cam)
        w2c = np.eye(4)
        w2c[:3, :] = im.cam_from_world().matrix()
        camera = Camera.from_params(*intrinsics[im.camera_id], cam.width, cam.height, w2c)
        image_path = images_root / im.name
        if check_images and not image_path.is_file():
            raise FileNotFoundError(f"image {im.name!r} of the COLMAP model {model_dir} not "
                                    f"found: expected {image_path}")
        depth_path = depths_root / Path(im.name).with_suffix(".npy")
        frames.append(Frame(im.name, image_path, camera, splits[im.name],
                            depth_path if depth_path.is_file() else None))
    points = _read_points(rec)
    info = {"format": "colmap", "model_dir": str(model_dir), "model_format": fmt,
            "num_points3D": 0 if points is None else len(points), "unposed_images": unposed}
    logger.info("read %d frames (%s) and %d points from %s", len(frames),
                ", ".join(f"{s}: {sum(f.split == s for f in frames)}" for s in SPLITS),
                info["num_points3D"], model_dir)
    return Scene(root, frames, points, info)


def _intrinsics_key(camera: Camera) -> tuple[float, ...]:
    K = camera.K
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        raise ValueError(f"COLMAP's PINHOLE model cannot store K={K.tolist()} (skew or a "
                         "non-standard last row)")
    return (camera.fx, camera.fy, camera.cx, camera.cy, float(camera.width),
            float(camera.height))


def write_colmap(out_dir: str | os.PathLike, frames: Sequence[Frame],
                 points: PointCloud | None = None) -> Path:
    """Write frames (and points) as a binary COLMAP model through ``pycolmap``.

    One ``PINHOLE`` camera per distinct intrinsics + resolution (ids from 1 in first-use
    order), image ids from 1 in ``frames`` order, ``cam_from_world = w2c``; points3D get empty
    tracks and colours ``round(255 * rgb)``. The model is written into a temporary sibling
    directory and each file is then renamed into ``out_dir``.

    Args:
        out_dir: the model directory (e.g. ``dataset/sparse/0``), created if needed.
        frames: the posed images; names must be unique.
        points: optional point cloud.

    Returns:
        ``out_dir``.
    """
    out_dir = Path(out_dir)
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate image names in frames: {dup[:3]}")
    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple[float, ...], int] = {}
    for image_id, frame in enumerate(frames, start=1):
        cam = frame.camera
        key = _intrinsics_key(cam)
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                camera_id=camera_ids[key], model="PINHOLE", width=cam.width, height=cam.height,
                params=[cam.fx, cam.fy, cam.cx, cam.cy]))
        image = pycolmap.Image(name=frame.name, camera_id=camera_ids[key], image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam.w2c[:3, :]))
    if points is not None:
        colors = np.clip(np.round(points.rgb * 255.0), 0, 255).astype(np.uint8)
        for xyz, color in zip(points.xyz, colors, strict=True):
            rec.add_point3D(xyz, pycolmap.Track(), color)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        rec.write_binary(str(tmp))
        for path in sorted(tmp.iterdir()):
            os.replace(path, out_dir / path.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    logger.info("wrote COLMAP model with %d camera(s), %d images, %d points to %s",
                len(camera_ids), len(frames), 0 if points is None else len(points), out_dir)
    return out_dir
