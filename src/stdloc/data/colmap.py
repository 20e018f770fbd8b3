"""Reading and writing COLMAP models (binary or text) through ``pycolmap``.

A COLMAP dataset directory looks like::

    root/images/<name>          the images (``Frame.name`` is the name stored in the model)
    root/sparse/0/              cameras, images, points3D (.bin or .txt); also ``root/sparse/``
    root/train.txt, test.txt    optional split lists, one image name per line
    root/depths/<name stem>.npy optional ground-truth depth (camera z) per image

COLMAP's conventions match :mod:`stdloc.cameras`: ``cam_from_world`` is ``w2c`` (OpenCV axes)
and pixel centres sit at +0.5. Frames are pinhole cameras: ``PINHOLE``, ``SIMPLE_PINHOLE`` or a
distorted model whose distortion parameters are all zero are read as they are; a model with
real distortion is either rejected (naming the camera and its model) or, with
``read_colmap(..., undistort_dir=DIR)``, undistorted once by ``pycolmap.undistort_images`` into
``DIR`` (:func:`undistort_colmap`, resumable) and read from there.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from stdloc.atomic import atomic_write_json
from stdloc.cameras import Camera
from stdloc.data.frames import SPLITS, Frame, PointCloud, Scene
from stdloc.data.summary import describe_frames

__all__ = [
    "MODEL_FILES",
    "SUPPORTED_MODELS",
    "UNDISTORT_MARKER",
    "find_model_dir",
    "is_pinhole",
    "load_reconstruction",
    "pinhole_intrinsics",
    "read_colmap",
    "undistort_colmap",
    "write_colmap",
    "write_reconstruction",
]

logger = logging.getLogger(__name__)

#: The three files of a COLMAP model (each ``.bin`` or ``.txt``).
MODEL_FILES = ("cameras", "images", "points3D")
#: Camera models read as they are.
SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
#: Distorted models accepted when every distortion parameter is exactly zero.
_ZERO_DISTORTION_OK = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
#: Written last into an undistortion output folder; its content says what the folder holds.
UNDISTORT_MARKER = "stdloc_undistort.json"
_UNDISTORT_FORMAT = "stdloc-undistort"
_UNDISTORT_VERSION = 1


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


def is_pinhole(camera: pycolmap.Camera) -> bool:
    """Whether a COLMAP camera is a pinhole camera as stored (no distortion to remove)."""
    model = camera.model.name
    if model in SUPPORTED_MODELS:
        return True
    params = np.asarray(camera.params, dtype=np.float64)
    return model in _ZERO_DISTORTION_OK and not np.any(params[camera.extra_params_idxs()])


def pinhole_intrinsics(camera: pycolmap.Camera, model_dir: Path | None = None
                       ) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of an undistorted COLMAP camera, or a ``ValueError`` explaining.

    ``model_dir`` (optional) is named in the error message.
    """
    model = camera.model.name
    params = np.asarray(camera.params, dtype=np.float64)
    if model == "PINHOLE":
        fx, fy, cx, cy = params
    elif model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
    elif is_pinhole(camera):
        fx, fy = camera.focal_length_x, camera.focal_length_y
        cx, cy = camera.principal_point_x, camera.principal_point_y
    else:
        where = f" (model {model_dir})" if model_dir is not None else ""
        raise ValueError(
            f"COLMAP camera {camera.camera_id} uses the {model} model with parameters "
            f"{params.tolist()}{where}; supported: {', '.join(SUPPORTED_MODELS)} (or "
            f"{', '.join(_ZERO_DISTORTION_OK)} with zero distortion). Undistort the images "
            "first: pass undistort_dir=DIR to read_colmap / load_dataset (pycolmap "
            "undistortion into DIR), or run `colmap image_undistorter`")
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
    """Points3D (sorted by id) with colours in [0, 1], or None if the model has none.

    The points are copied one by one into preallocated arrays: a list of every point's
    Python objects first would hold about 500 bytes a point (1.5 GB at 2 million points)."""
    n = rec.num_points3D()
    if n == 0:
        return None
    ids = np.empty(n, dtype=np.int64)  # [N]
    xyz = np.empty((n, 3), dtype=np.float64)  # [N, 3]
    rgb = np.empty((n, 3), dtype=np.float64)  # [N, 3]
    for j, (point_id, point) in enumerate(rec.points3D.items()):
        ids[j], xyz[j], rgb[j] = point_id, point.xyz, point.color
    order = np.argsort(ids)
    return PointCloud(xyz[order], rgb[order] / 255.0)


def load_reconstruction(model_dir: str | os.PathLike, fmt: str | None = None
                        ) -> pycolmap.Reconstruction:
    """Read a binary or text model (``fmt`` default: detected), naming the folder on errors."""
    model_dir = Path(model_dir)
    if fmt is None:
        fmt = find_model_dir(model_dir, ".")[1]
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if fmt == "binary" else rec.read_text)(str(model_dir))
    except Exception as err:  # pycolmap raises plain RuntimeError / ValueError
        raise ValueError(f"could not read the {fmt} COLMAP model in {model_dir}: {err}") from err
    return rec


#: An explicit split per image name: a mapping or a function (None = leave the image out).
SplitSpec = Mapping[str, str] | Callable[[str], "str | None"]


def _explicit_splits(spec: SplitSpec, names: list[str], model_dir: Path) -> dict[str, str]:
    """Split of each model image under ``spec``; images it leaves out are dropped (logged)."""
    if callable(spec):
        chosen = {n: spec(n) for n in names}
    else:
        missing = sorted(set(spec) - set(names))
        if missing:
            raise ValueError(f"{len(missing)} image(s) given a split are not registered in the "
                             f"COLMAP model {model_dir}, e.g. {missing[:3]}")
        chosen = {n: spec.get(n) for n in names}
    out = {n: s for n, s in chosen.items() if s is not None}
    bad = sorted({s for s in out.values() if s not in SPLITS})
    if bad:
        raise ValueError(f"unknown split(s) {bad}; expected one of {SPLITS}")
    dropped = len(names) - len(out)
    if dropped:
        logger.info("leaving out %d image(s) of %s that belong to no split", dropped, model_dir)
    return out


def read_colmap(
    root: str | os.PathLike,
    images_dir: str | os.PathLike | None = None,
    sparse_dir: str | os.PathLike | None = None,
    *,
    depths_dir: str | os.PathLike | None = None,
    check_images: bool = True,
    undistort_dir: str | os.PathLike | None = None,
    splits: SplitSpec | None = None,
) -> Scene:
    """Read a COLMAP dataset into :class:`~stdloc.data.frames.Frame` records.

    Args:
        root: dataset root (split lists ``train.txt``/``test.txt`` are looked up here).
        images_dir: image folder (default ``root/images``; relative to ``root``).
        sparse_dir: model folder (default: ``root/sparse/0``, ``root/sparse`` or ``root``).
        depths_dir: depth folder (default ``root/depths``): image ``a/b.png`` gets
            ``depth_path = depths_dir/a/b.npy`` when that file exists.
        check_images: raise ``FileNotFoundError`` if an image file is missing.
        undistort_dir: where to undistort a model with distorted cameras (see
            :func:`undistort_colmap`; relative paths are relative to the current directory).
            The frames then point to the undistorted images and PINHOLE intrinsics there, and
            carry no depth (depth maps belong to the distorted images). Unused when every camera
            is already a pinhole camera. Without it a distorted camera is an error.
        splits: explicit split per image name instead of the split lists: a mapping (every
            name in it must be in the model) or a function returning ``"train"``, ``"test"``
            or None; model images given no split are left out.

    Returns:
        A :class:`Scene`: frames sorted by name, K at each camera's native resolution, ``w2c``
        from ``cam_from_world``; points3D as the point cloud (None if there are none).

    Raises:
        FileNotFoundError: a model file or image is missing (the message names the path).
        ValueError: an unsupported (distorted) camera model without ``undistort_dir``, or
            split lists that disagree with the model.
    """
    root = Path(root).absolute()
    model_dir, fmt = find_model_dir(root, sparse_dir)
    images_root = root / images_dir if images_dir is not None else root / "images"
    depths_root: Path | None = root / depths_dir if depths_dir is not None else root / "depths"
    rec = load_reconstruction(model_dir, fmt)
    undistorted_from = None
    distorted = sorted(cid for cid, cam in rec.cameras.items() if not is_pinhole(cam))
    if distorted and undistort_dir is not None:
        logger.info("COLMAP model %s has %d distorted camera(s) (%s); undistorting into %s",
                    model_dir, len(distorted),
                    ", ".join(sorted({rec.cameras[c].model.name for c in distorted})),
                    undistort_dir)
        out = undistort_colmap(model_dir, images_root, undistort_dir)
        undistorted_from = str(model_dir)
        model_dir, fmt, images_root, depths_root = out / "sparse", "binary", out / "images", None
        rec = load_reconstruction(model_dir, fmt)
    elif undistort_dir is not None:
        logger.info("COLMAP model %s has no distortion; undistort_dir %s is not used",
                    model_dir, undistort_dir)

    images = sorted(rec.images.values(), key=lambda im: im.name)
    unposed = [im.name for im in images if not im.has_pose]
    if unposed:
        logger.warning("skipping %d unregistered image(s) without a pose in %s, e.g. %s",
                       len(unposed), model_dir, unposed[:3])
    images = [im for im in images if im.has_pose]
    names = [im.name for im in images]
    split_of = (_assign_splits(root, names) if splits is None
                else _explicit_splits(splits, names, model_dir))
    images = [im for im in images if im.name in split_of]
    intrinsics: dict[int, tuple[float, float, float, float]] = {}
    frames = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in intrinsics:
            intrinsics[im.camera_id] = pinhole_intrinsics(cam, model_dir)
        w2c = np.eye(4)
        w2c[:3, :] = im.cam_from_world().matrix()
        camera = Camera.from_params(*intrinsics[im.camera_id], cam.width, cam.height, w2c)
        image_path = images_root / im.name
        if check_images and not image_path.is_file():
            raise FileNotFoundError(f"image {im.name!r} of the COLMAP model {model_dir} not "
                                    f"found: expected {image_path}")
        depth_path = (depths_root / Path(im.name).with_suffix(".npy")
                      if depths_root is not None else None)
        frames.append(Frame(im.name, image_path, camera, split_of[im.name],
                            depth_path if depth_path is not None and depth_path.is_file()
                            else None))
    points = _read_points(rec)
    info = {"format": "colmap", "model_dir": str(model_dir), "model_format": fmt,
            "num_points3D": 0 if points is None else len(points), "unposed_images": unposed,
            "undistorted_from": undistorted_from}
    logger.info("read COLMAP model %s: %s; %d points", model_dir, describe_frames(frames),
                info["num_points3D"])
    return Scene(root, frames, points, info)


def _model_digest(model_dir: Path) -> str:
    """SHA-256 over the model files of ``model_dir`` (names and bytes, sorted by name)."""
    h = hashlib.sha256()
    files = sorted(p for p in model_dir.iterdir()
                   if p.is_file() and p.suffix in (".bin", ".txt") and p.stem in
                   (*MODEL_FILES, "rigs", "frames"))
    for p in files:
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _undistort_complete(out_dir: Path, meta: dict) -> bool:
    """Whether ``out_dir`` holds a finished undistortion described by ``meta``."""
    try:
        have = json.loads((out_dir / UNDISTORT_MARKER).read_text())
    except (OSError, ValueError):
        return False
    return have == meta and _model_format(out_dir / "sparse") == "binary"


def undistort_colmap(
    model_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    max_image_size: int = -1,
) -> Path:
    """Undistort a COLMAP model and its images with ``pycolmap.undistort_images`` (resumable).

    Every camera becomes ``PINHOLE`` (COLMAP chooses the new size and focal length so that no
    blank pixels appear); poses and points3D are unchanged. The work is done in a temporary
    sibling of ``out_dir`` that is renamed into place with the marker file
    :data:`UNDISTORT_MARKER` (source model digest, images folder, options): a later call with
    the same inputs returns at once, a call with other inputs replaces the output.

    Args:
        model_dir: the distorted model (binary or text).
        images_dir: folder of the images named in the model.
        out_dir: output folder: ``out_dir/images/<name>``, ``out_dir/sparse/`` (binary
            model) and COLMAP's ``stereo/`` scaffolding.
        max_image_size: passed to COLMAP (-1 = keep the size).

    Returns:
        ``out_dir`` as an absolute path.

    Raises:
        FileNotFoundError: an image of the model is missing.
        FileExistsError: ``out_dir`` is a non-empty folder this function did not write.
    """
    model_dir, images_dir = Path(model_dir).absolute(), Path(images_dir).absolute()
    out_dir = Path(out_dir).absolute()
    fmt = _model_format(model_dir)
    if fmt is None:
        find_model_dir(model_dir, ".")  # raises naming the missing files
    meta = {"format": _UNDISTORT_FORMAT, "version": _UNDISTORT_VERSION,
            "model_sha256": _model_digest(model_dir), "images_dir": str(images_dir),
            "max_image_size": int(max_image_size)}
    if _undistort_complete(out_dir, meta):
        logger.info("undistorted model in %s is up to date; reusing it", out_dir)
        return out_dir
    if out_dir.exists() and not (out_dir / UNDISTORT_MARKER).is_file() and (
            not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"{out_dir} exists and was not written by undistort_colmap "
                              f"(no {UNDISTORT_MARKER}); refusing to overwrite it")
    rec = load_reconstruction(model_dir, fmt)
    for im in rec.images.values():
        if not (images_dir / im.name).is_file():
            raise FileNotFoundError(f"image {im.name!r} of the COLMAP model {model_dir} not "
                                    f"found: expected {images_dir / im.name}")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        options = pycolmap.UndistortCameraOptions()
        options.max_image_size = int(max_image_size)
        pycolmap.undistort_images(str(tmp), str(model_dir), str(images_dir),
                                  undistort_options=options)
        atomic_write_json(tmp / UNDISTORT_MARKER, meta)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            os.rename(out_dir, old)
            os.rename(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("undistorted %d image(s) of %s into %s", rec.num_images(), model_dir, out_dir)
    return out_dir


def _intrinsics_key(camera: Camera) -> tuple[float, ...]:
    K = camera.K
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        raise ValueError(f"COLMAP's PINHOLE model cannot store K={K.tolist()} (skew or a "
                         "non-standard last row)")
    return (camera.fx, camera.fy, camera.cx, camera.cy, float(camera.width),
            float(camera.height))


def write_reconstruction(rec: pycolmap.Reconstruction, out_dir: str | os.PathLike,
                         *, text: bool = False) -> Path:
    """Write a pycolmap model into ``out_dir`` (binary, or text with ``text=True``).

    The model is written into a temporary sibling directory and each file is then renamed
    into ``out_dir``, so no file is ever seen half-written.

    Returns:
        ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (rec.write_text if text else rec.write_binary)(str(tmp))
        for path in sorted(tmp.iterdir()):
            os.replace(path, out_dir / path.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def write_colmap(out_dir: str | os.PathLike, frames: Sequence[Frame],
                 points: PointCloud | None = None, *, text: bool = False) -> Path:
    """Write frames (and points) as a COLMAP model (binary by default) through ``pycolmap``.

    One ``PINHOLE`` camera per distinct intrinsics + resolution (ids from 1 in first-use
    order), image ids from 1 in ``frames`` order, ``cam_from_world = w2c``; points3D get empty
    tracks and colours ``round(255 * rgb)``. The model is written into a temporary sibling
    directory and each file is then renamed into ``out_dir``.

    Args:
        out_dir: the model directory (e.g. ``dataset/sparse/0``), created if needed.
        frames: the posed images; names must be unique.
        points: optional point cloud.
        text: write the text format (``cameras.txt`` ...) instead of binary.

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
    write_reconstruction(rec, out_dir, text=text)
    logger.info("wrote COLMAP model with %d camera(s), %d images, %d points to %s",
                len(camera_ids), len(frames), 0 if points is None else len(points), out_dir)
    return out_dir
