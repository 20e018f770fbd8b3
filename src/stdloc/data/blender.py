"""Blender (NeRF synthetic) and nerfstudio ``transforms*.json`` datasets.

Two layouts are read:

* **Blender**: ``transforms_train.json`` (mapping) and ``transforms_test.json`` (queries;
  ``transforms_val.json`` when there is no test file), each with ``camera_angle_x`` and frames
  whose ``file_path`` may omit the extension (``./train/r_0`` -> ``train/r_0.png``).
* **nerfstudio**: one ``transforms.json``. Splits come from its ``train_filenames`` /
  ``test_filenames`` (or ``val_filenames``) lists when present; otherwise every
  :data:`TEST_EVERY`-th frame (sorted by file path, starting with the first) is a query, as
  the 3DGS/mip-NeRF 360 evaluations hold out every 8th image (a single frame stays a mapping
  frame).

Intrinsics may be given at the top level or per frame (per-frame values win): ``fl_x`` /
``fl_y`` / ``cx`` / ``cy`` / ``w`` / ``h`` (nerfstudio), or ``camera_angle_x`` (and optionally
``camera_angle_y``) with ``fx = W / (2 tan(angle_x / 2))``, ``fy = fx`` unless
``camera_angle_y`` or ``fl_y`` is given, and the principal point at the image centre by
default. ``W, H`` are the image file's size; when ``w``/``h`` are given and the image is a
uniformly scaled copy, K is rescaled to it (:meth:`Camera.rescaled`), any other mismatch is an
error. Distortion (``k1 k2 k3 k4 p1 p2`` nonzero) and non-pinhole ``camera_model``\\ s
(``OPENCV_FISHEYE``, ``EQUIRECTANGULAR``) are rejected.

Poses: ``transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up, z
backwards); it is converted to OpenCV axes (``c2w @ diag(1, -1, -1, 1)``) and inverted to
``w2c``.

Images with an alpha channel are composited on ``background`` (white by default,
``rgb * a + background * (1 - a)``) and written as RGB PNGs into a cache folder
(:func:`stdloc.data.preprocess.cached_image_transform`) in the user cache, never in the
dataset folder; frames point to those files.

Initial points: nerfstudio's ``ply_file_path`` when given (x, y, z and red, green, blue), else
:func:`random_frustum_points` — seeded random points in the volume the training cameras see
in common.

Errors name the JSON file and the line of the offending object (``file:line:``); JSON syntax
errors give line and column.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from stdloc.cameras import Camera
from stdloc.data.frames import Frame, PointCloud, Scene
from stdloc.data.preprocess import cached_image_transform
from stdloc.data.summary import log_scene
from stdloc.geometry import lift_pixels, project_points
from stdloc.imageio import has_alpha, image_size, read_image
from stdloc.paths import derived_cache_dir

__all__ = [
    "BLENDER_FILES",
    "NERFSTUDIO_FILE",
    "OPENGL_TO_OPENCV",
    "TEST_EVERY",
    "composite_rgba",
    "load_json",
    "random_frustum_points",
    "read_blender",
]

logger = logging.getLogger(__name__)

#: Per-split files of the Blender layout.
BLENDER_FILES = {"train": "transforms_train.json", "test": "transforms_test.json",
                 "val": "transforms_val.json"}
#: The single file of the nerfstudio layout.
NERFSTUDIO_FILE = "transforms.json"
#: Without split lists, every TEST_EVERY-th frame of a nerfstudio dataset is a query.
TEST_EVERY = 8
#: Right-multiply an OpenGL-axes camera-to-world matrix by this to get OpenCV axes.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = (None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
_MIN_ACCEPT = 0.01  # lower the required frustum share below this acceptance rate


def load_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: invalid JSON, as ``path:line:column: message``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}:{err.lineno}:{err.colno}: invalid JSON: {err.msg}") from None


class _Source:
    """A transforms file being read, to raise errors that name it and a line."""

    def __init__(self, path: Path, meta: dict) -> None:
        self.path, self.meta = path, meta

    def error(self, msg: str) -> ValueError:
        """An error naming the file; ``msg`` names the entry (e.g. ``frames[3]: ...``)."""
        return ValueError(f"{self.path}: {msg}")


def _number(src: _Source, obj: dict, key: str, what: str) -> float:
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        where = "top level" if obj is src.meta else what
        raise src.error(f"{where}: {key!r} must be a finite number, got {value!r}")
    return float(value)


def _get(src: _Source, frame: dict, key: str, what: str) -> float | None:
    """Per-frame value of ``key`` if present, else the file's top-level one, else None."""
    for obj in (frame, src.meta):
        if key in obj:
            return _number(src, obj, key, what)
    return None


def _resolve_image(src: _Source, frame: dict, root: Path, what: str) -> tuple[str, Path]:
    if "file_path" not in frame or not isinstance(frame["file_path"], str):
        raise src.error(f"{what}: missing 'file_path' (a string)")
    rel = PurePosixPath(frame["file_path"].replace("\\", "/"))
    rel = PurePosixPath(*[p for p in rel.parts if p != "."])
    candidates = [rel] if rel.suffix else [rel.with_suffix(s) for s in _IMAGE_SUFFIXES]
    for cand in candidates:
        if (root / cand).is_file():
            return str(cand), root / cand
    raise FileNotFoundError(f"{src.path}: {what}: image "
                            f"{frame['file_path']!r} not found (looked for "
                            f"{', '.join(str(root / c) for c in candidates)})")


def _camera(src: _Source, frame: dict, size: tuple[int, int], what: str) -> Camera:
    """Intrinsics (at the image's size) and OpenCV ``w2c`` of one frame."""
    model = frame.get("camera_model", src.meta.get("camera_model"))
    if model not in _PINHOLE_MODELS:
        raise src.error(f"{what}: camera_model {model!r} is not a pinhole model "
                        f"(supported: {', '.join(str(m) for m in _PINHOLE_MODELS[1:])})")
    dist = {k: v for k in _DISTORTION_KEYS if (v := _get(src, frame, k, what))}
    if dist:
        raise src.error(f"{what}: lens distortion {dist} is not supported; undistort "
                        "the images first (e.g. COLMAP image_undistorter) and use "
                        "format 'colmap'")
    W, H = size
    w, h = _get(src, frame, "w", what), _get(src, frame, "h", what)
    ref_w, ref_h = int(w) if w is not None else W, int(h) if h is not None else H
    fx, fy = _get(src, frame, "fl_x", what), _get(src, frame, "fl_y", what)
    if fx is None:
        angle = _get(src, frame, "camera_angle_x", what)
        if angle is None:
            raise src.error(f"{what}: no focal length: expected 'fl_x' or "
                            "'camera_angle_x' in the frame or at the top level")
        fx = 0.5 * ref_w / math.tan(0.5 * angle)
    if fy is None:
        angle_y = _get(src, frame, "camera_angle_y", what)
        fy = 0.5 * ref_h / math.tan(0.5 * angle_y) if angle_y is not None else fx
    cx, cy = _get(src, frame, "cx", what), _get(src, frame, "cy", what)
    cx = ref_w / 2.0 if cx is None else cx
    cy = ref_h / 2.0 if cy is None else cy
    if "transform_matrix" not in frame:
        raise src.error(f"{what}: missing 'transform_matrix'")
    try:
        c2w = np.array(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        c2w = np.zeros(0)
    if c2w.shape not in ((4, 4), (3, 4)) or not np.isfinite(c2w).all():
        raise src.error(f"{what}: 'transform_matrix' must be a 4x4 (or 3x4) matrix of "
                        "finite numbers")
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
    c2w = c2w @ OPENGL_TO_OPENCV
    R = c2w[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0 or not np.allclose(
            c2w[3], [0.0, 0.0, 0.0, 1.0]):
        raise src.error(f"{what}: 'transform_matrix' is not a rigid camera-to-world "
                        "transform (rotation block not orthonormal, or last row not "
                        "[0, 0, 0, 1])")
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ c2w[:3, 3]
    try:
        camera = Camera.from_params(fx, fy, cx, cy, ref_w, ref_h, w2c)
    except ValueError as err:
        raise src.error(f"{what}: {err}") from None
    if (ref_w, ref_h) != (W, H):
        if abs(ref_w * H - ref_h * W) > max(ref_w, ref_h):  # aspect differs by > 1 pixel
            raise src.error(f"{what}: the image is {W}x{H} but the intrinsics are for "
                            f"{ref_w}x{ref_h} (another aspect ratio)")
        camera = camera.rescaled(W, H)
    return camera


def composite_rgba(path: Path, background: Sequence[float]) -> np.ndarray:
    """An RGBA image composited on ``background`` (RGB in [0, 1]) as uint8 RGB # [H, W, 3]."""
    rgba = read_image(path, "RGBA") / 255.0
    a = rgba[..., 3:]
    out = rgba[..., :3] * a + np.asarray(background, dtype=np.float64) * (1.0 - a)
    return np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)


def random_frustum_points(
    cameras: Sequence[Camera],
    num: int,
    *,
    seed: int = 0,
    min_fraction: float = 0.5,
    near: float | None = None,
    far: float | None = None,
) -> PointCloud:
    """Seeded random points in the volume that the cameras' frusta share.

    Candidates are drawn by picking a camera at random, a pixel uniformly in its image and a
    depth in ``[near, far]`` with density proportional to ``z^2`` (uniform in the frustum's
    volume); a candidate is kept when it lies inside at least ``ceil(min_fraction * n)`` of the
    ``n`` frusta (depth in ``[near, far]``, projection inside the image). So the density is
    proportional to how many frusta contain a point, within their common volume. If fewer than
    1% of the candidates pass (frusta that share little, e.g. outward-looking cameras), the
    required count is halved (logged) until enough pass, down to a single frustum. ``far``
    defaults to twice the largest distance between camera centres (1 without a baseline),
    ``near`` to ``far / 100``. Colours are mid grey (0.5): the images decide them during
    training.

    Args:
        cameras: the mapping cameras.
        num: number of points.
        seed: seed of the one generator used.
        min_fraction: share of the frusta a point must lie in.
        near: nearest depth (scene units).
        far: farthest depth (scene units).

    Returns:
        ``num`` points.
    """
    if not cameras:
        raise ValueError("random_frustum_points needs at least one camera")
    if num < 0 or not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"need num >= 0 and 0 < min_fraction <= 1, got {num}, {min_fraction}")
    rng = np.random.default_rng(seed)
    centers = np.stack([c.center for c in cameras])
    span = float(np.max(np.linalg.norm(centers[:, None] - centers[None], axis=-1)))
    far = float(far) if far is not None else (2.0 * span if span > 0 else 1.0)
    near = float(near) if near is not None else far / 100.0
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    n = len(cameras)
    need = max(1, math.ceil(min_fraction * n))
    kept: list[np.ndarray] = []
    have, batch = 0, min(max(4 * num, 1024), 200_000)
    while have < num:
        idx = rng.integers(0, n, size=batch)
        uv = rng.random((batch, 2))
        z = (near ** 3 + rng.random(batch) * (far ** 3 - near ** 3)) ** (1.0 / 3.0)
        pts = np.empty((batch, 3))
        for i in np.unique(idx):
            sel = idx == i
            cam = cameras[i]
            pts[sel] = lift_pixels(uv[sel] * [cam.width, cam.height], z[sel], cam.K, cam.w2c)
        count = np.zeros(batch, dtype=np.int64)
        for cam in cameras:
            p, d = project_points(pts, cam.K, cam.w2c)
            count += ((d >= near) & (d <= far) & (p[:, 0] >= 0) & (p[:, 0] < cam.width)
                      & (p[:, 1] >= 0) & (p[:, 1] < cam.height))
        # every candidate lies in its own frustum, so need == 1 always accepts
        while need > 1 and np.mean(count >= need) < _MIN_ACCEPT:
            need = max(1, need // 2)
            logger.warning("the cameras' frusta share little volume; keeping points inside at "
                           "least %d of %d frusta", need, n)
        good = pts[count >= need]
        kept.append(good)
        have += len(good)
    xyz = np.concatenate(kept)[:num] if kept else np.zeros((0, 3))
    return PointCloud(xyz, np.full_like(xyz, 0.5))


def _read_ply_points(path: Path, src: _Source) -> PointCloud:
    import plyfile

    if not path.is_file():
        raise FileNotFoundError(f"{src.path}: ply_file_path {path} does "
                                "not exist")
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    names = vertex.data.dtype.names
    xyz = np.stack([vertex[k] for k in ("x", "y", "z")], 1).astype(np.float64)
    if all(k in names for k in ("red", "green", "blue")):
        rgb = np.stack([vertex[k] for k in ("red", "green", "blue")], 1).astype(np.float64)
        rgb = rgb / 255.0 if vertex["red"].dtype == np.uint8 else rgb
    else:
        rgb = np.full_like(xyz, 0.5)
    return PointCloud(xyz, rgb)


def _frames_of(src: _Source) -> list:
    frames = src.meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise src.error("expected a non-empty 'frames' list")
    for i, f in enumerate(frames):
        if not isinstance(f, dict):
            raise src.error(f"frames[{i}] is not an object")
    return frames


def _split_lists(src: _Source, root: Path) -> dict[str, set[str]] | None:
    """nerfstudio's ``{train,test,val}_filenames`` as normalised relative paths, if any."""
    out = {}
    for split in ("train", "test", "val"):
        key = f"{split}_filenames"
        if key in src.meta:
            names = src.meta[key]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise src.error(f"{key!r} must be a list of file paths")
            out[split] = {str(PurePosixPath(*[p for p in PurePosixPath(n).parts if p != "."]))
                          for n in names}
    if not out:
        return None
    if "train" not in out:
        raise src.error("'train_filenames' is missing while other split lists exist")
    if "test" not in out and "val" in out:
        out["test"] = out.pop("val")
    out.pop("val", None)
    return out


def read_blender(
    root: str | os.PathLike,
    *,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    cache_dir: str | os.PathLike | None = None,
    num_random_points: int = 100_000,
    seed: int = 0,
    min_fraction: float = 0.5,
    test_every: int = TEST_EVERY,
) -> Scene:
    """Read a Blender or nerfstudio dataset (see the module docstring).

    Args:
        root: folder with ``transforms_train.json`` (+ test/val) or ``transforms.json``.
        background: RGB in [0, 1] that RGBA images are composited on.
        cache_dir: where composited images go (default: this dataset's folder in the user
            cache, :func:`stdloc.paths.derived_cache_dir`; ``root`` is only read); they are
            in ``cache_dir/composited_<r>_<g>_<b>/``.
        num_random_points: size of the random initial point cloud (no ``ply_file_path``).
        seed: seed of the random points.
        min_fraction: see :func:`random_frustum_points`.
        test_every: nerfstudio hold-out period when there are no split lists.

    Returns:
        A :class:`Scene` (frames in file order, train first), ``info["format"] == "blender"``.

    Raises:
        FileNotFoundError: no transforms file, or a missing image (named with file:line).
        ValueError: malformed JSON or a frame without a usable pose/intrinsics (file:line).
    """
    root = Path(root).absolute()
    bg = tuple(float(v) for v in background)
    if len(bg) != 3 or not all(0.0 <= v <= 1.0 for v in bg):
        raise ValueError(f"background must be three values in [0, 1], got {background}")
    sources: list[tuple[str | None, _Source]] = []
    if (root / BLENDER_FILES["train"]).is_file():
        layout = "blender"
        query = "test" if (root / BLENDER_FILES["test"]).is_file() else "val"
        if query == "test" and (root / BLENDER_FILES["val"]).is_file():
            logger.info("%s: using %s as queries; %s is not read", root, BLENDER_FILES["test"],
                        BLENDER_FILES["val"])
        for split, key in (("train", "train"), ("test", query)):
            path = root / BLENDER_FILES[key]
            if path.is_file():
                sources.append((split, _Source(path, load_json(path))))
    elif (root / NERFSTUDIO_FILE).is_file():
        layout = "nerfstudio"
        path = root / NERFSTUDIO_FILE
        sources.append((None, _Source(path, load_json(path))))
    else:
        raise FileNotFoundError(f"no Blender/nerfstudio dataset in {root}: expected "
                                f"{root / BLENDER_FILES['train']} or {root / NERFSTUDIO_FILE}")
    for _, src in sources:
        if not isinstance(src.meta, dict):
            raise ValueError(f"{src.path}:1: expected a JSON object at the top level")

    frames: list[Frame] = []
    for split, src in sources:
        entries = []
        for i, fr in enumerate(_frames_of(src)):
            what = f"frames[{i}]"
            name, path = _resolve_image(src, fr, root, what)
            size = image_size(path)
            entries.append((name, path, _camera(src, fr, size, what), what))
        if split is None:  # nerfstudio: split lists, or every test_every-th frame
            lists = _split_lists(src, root)
            if lists is None:
                order = sorted(range(len(entries)), key=lambda k: entries[k][0])
                held = {entries[k][0] for j, k in enumerate(order) if j % test_every == 0}
                if len(held) == len(entries):  # a single frame: keep it for mapping
                    held = set()
                split_of = {e[0]: "test" if e[0] in held else "train" for e in entries}
                logger.info("%s has no split lists: every %d-th frame (%d) is a query", src.path,
                            test_every, len(held))
            else:
                split_of = {}
                for name, _, _, what in entries:
                    s = [k for k, names in lists.items() if name in names]
                    if len(s) != 1:
                        raise src.error(f"{what}: image {name!r} is in "
                                        f"{'both' if s else 'neither'} of the split lists")
                    split_of[name] = s[0]
            entries.sort(key=lambda e: split_of[e[0]] != "train")
        for name, path, cam, _ in entries:
            frames.append(Frame(name, path, cam, split or split_of[name]))
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"{root}: image(s) {dup[:3]} appear in more than one frame")

    if not any(f.split == "train" for f in frames):
        files = ", ".join(str(src.path) for _, src in sources)
        raise ValueError(f"{root}: no training frames in {files}")
    alpha = {f.name for f in frames if has_alpha(f.image_path)}
    if alpha:
        cache = Path(cache_dir) if cache_dir is not None else derived_cache_dir(root)
        out = cache / "composited_{:g}_{:g}_{:g}".format(*bg)
        frames = cached_image_transform(
            frames, out, lambda p: composite_rgba(p, bg), f"composite:bg={bg!r}",
            select=lambda f: f.name in alpha, desc="compositing RGBA")

    meta_src = sources[0][1]
    if layout == "nerfstudio" and "ply_file_path" in meta_src.meta:
        points = _read_ply_points(root / meta_src.meta["ply_file_path"], meta_src)
        init = "ply"
    else:
        train_cams = [f.camera for f in frames if f.split == "train"]
        points = random_frustum_points(train_cams, num_random_points, seed=seed,
                                       min_fraction=min_fraction)
        init = "random"
    info = {"format": "blender", "layout": layout, "background": list(bg),
            "composited": len(alpha), "points": init,
            "files": [str(s.path) for _, s in sources]}
    scene = Scene(root, frames, points, info)
    log_scene(logger, scene, f"{layout} dataset {root} (initial points: {init})")
    return scene
