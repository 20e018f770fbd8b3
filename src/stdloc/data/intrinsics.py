"""Query intrinsics from a COLMAP ``cameras.txt`` (``stdloc localize --cameras``).

Only undistorted pinhole models are accepted (``PINHOLE``: fx fy cx cy; ``SIMPLE_PINHOLE``:
f cx cy), matching :mod:`stdloc.data.colmap`; COLMAP's principal point already uses the
pixel-centre-at-+0.5 convention of :mod:`stdloc.cameras`.
"""

from __future__ import annotations

import os
from pathlib import Path

from stdloc.cameras import Camera

__all__ = ["parse_camera_line", "read_cameras_text"]


def parse_camera_line(line: str, where: str = "camera") -> tuple[int, Camera]:
    """One COLMAP camera line ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` -> ``(id, camera)``.

    ``where`` prefixes every error message (e.g. ``"cameras.txt:3"``).

    Raises:
        ValueError: a malformed line, a wrong parameter count, or a model other than
            ``PINHOLE`` / ``SIMPLE_PINHOLE``.
    """
    line = line.strip()
    parts = line.split()
    if len(parts) < 5:
        raise ValueError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', "
                         f"got {line!r}")
    try:
        cam_id, width, height = int(parts[0]), int(parts[2]), int(parts[3])
        params = [float(v) for v in parts[4:]]
    except ValueError as err:
        raise ValueError(f"{where}: not a camera line ({err}): {line!r}") from err
    model = parts[1]
    if model == "PINHOLE" and len(params) == 4:
        fx, fy, cx, cy = params
    elif model == "SIMPLE_PINHOLE" and len(params) == 3:
        fx, cx, cy = params
        fy = fx
    elif model in ("PINHOLE", "SIMPLE_PINHOLE"):
        raise ValueError(f"{where}: {model} needs {4 if model == 'PINHOLE' else 3} "
                         f"parameters, got {len(params)}")
    else:
        raise ValueError(f"{where}: camera model {model} is not supported for queries; "
                         "undistort the images first (PINHOLE or SIMPLE_PINHOLE)")
    try:
        return cam_id, Camera.from_params(fx, fy, cx, cy, width, height)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err


def _parse(path: Path) -> dict[int, Camera]:
    cameras: dict[int, Camera] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.strip().startswith("#"):
            continue
        cam_id, camera = parse_camera_line(line, f"{path}:{lineno}")
        cameras[cam_id] = camera
    return cameras


def read_cameras_text(path: str | os.PathLike[str], camera_id: int | None = None) -> Camera:
    """The camera ``camera_id`` of a COLMAP ``cameras.txt`` (or its only camera).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a malformed line (file and line named), an unsupported model, or
            ``camera_id`` missing / ambiguous.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: cameras file not found")
    cameras = _parse(path)
    if not cameras:
        raise ValueError(f"{path}: no cameras")
    if camera_id is None:
        if len(cameras) > 1:
            raise ValueError(f"{path}: {len(cameras)} cameras (ids {sorted(cameras)}); choose "
                             "one with --camera-id")
        return next(iter(cameras.values()))
    if camera_id not in cameras:
        raise ValueError(f"{path}: no camera with id {camera_id} (ids: {sorted(cameras)})")
    return cameras[camera_id]
