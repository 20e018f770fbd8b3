"""Validation of what a client sends: image bytes, intrinsics, camera lines, pose priors.

Every function raises :class:`InputError` with the HTTP status, a stable machine-readable
``code`` and a message that names the field and what was expected; the service turns it into
``{"error": {"code", "message"}}``. Nothing here touches the network or the map, so the same
rules are tested without a server.

Images (:func:`decode_image`): JPEG or PNG; the header's size is checked against
``max_pixels`` *before* any pixel is decoded (decompression bombs); EXIF orientation is
applied (the intrinsics describe the image as displayed); grayscale, palette and 16-bit
images are converted to RGB in [0, 1]; an alpha channel is dropped (not composited).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from stdloc.cameras import Camera, implausible_intrinsics
from stdloc.data.intrinsics import parse_camera_line
from stdloc.geometry import quat_to_rotmat
from stdloc.imageio import open_unoriented, orient

__all__ = ["ACCEPTED_FORMATS", "InputError", "decode_image", "parse_camera", "parse_prior"]

#: Image container formats the service decodes (PIL's names).
ACCEPTED_FORMATS = ("JPEG", "PNG")
_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")


class InputError(Exception):
    """A client mistake: HTTP ``status`` (4xx), stable ``code`` and a specific ``message``."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


def decode_image(data: bytes, *, max_pixels: int, min_side: int = 8,
                 field: str = "image") -> np.ndarray:
    """Decode an uploaded JPEG/PNG to float32 RGB in [0, 1], EXIF orientation applied.

    Args:
        data: the file's bytes.
        max_pixels: largest accepted ``width * height`` (checked from the header first).
        min_side: smallest accepted width and height.
        field: the form field's name, for messages.

    Returns:
        The image as displayed. # [H, W, 3] float32

    Raises:
        InputError: 400 ``invalid_image`` (empty, not an image, corrupt or truncated), 415
            ``unsupported_image_format`` (not JPEG/PNG, or an unsupported pixel mode), 413
            ``image_too_large``, 422 ``image_too_small``.
    """
    if not data:
        raise InputError(400, "invalid_image", f"field {field!r} is an empty file")
    try:
        im = open_unoriented(data, bomb_check=False)
    except Image.DecompressionBombError as err:
        raise InputError(413, "image_too_large", f"field {field!r}: {err}") from err
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise InputError(400, "invalid_image", f"field {field!r} is not a readable image "
                         f"({type(err).__name__}); send a JPEG or PNG file") from err
    with im:
        if im.format not in ACCEPTED_FORMATS:
            raise InputError(415, "unsupported_image_format",
                             f"field {field!r} is {im.format}; accepted: "
                             f"{', '.join(ACCEPTED_FORMATS)}")
        width, height = im.size
        if width * height > max_pixels:
            raise InputError(413, "image_too_large",
                             f"field {field!r} is {width}x{height} = {width * height} pixels; "
                             f"the limit is {max_pixels}")
        try:
            rgb = _to_rgb(orient(im), field)
        except InputError:
            raise
        except (OSError, ValueError, SyntaxError) as err:
            raise InputError(400, "invalid_image", f"field {field!r} could not be decoded "
                             f"(corrupt or truncated {im.format}: {err})") from err
    if min(rgb.shape[:2]) < min_side:
        raise InputError(422, "image_too_small", f"field {field!r} is {rgb.shape[1]}x"
                         f"{rgb.shape[0]} pixels; both sides must be at least {min_side}")
    return rgb


def _to_rgb(im: Image.Image, field: str) -> np.ndarray:
    """A decoded PIL image -> float32 RGB in [0, 1]. # [H, W, 3]"""
    if im.mode in _SIXTEEN_BIT_MODES:
        gray = np.asarray(im, dtype=np.float32) / 65535.0
        return np.repeat(np.clip(gray, 0.0, 1.0)[..., None], 3, axis=2)
    if im.mode == "F":
        raise InputError(415, "unsupported_image_format",
                         f"field {field!r} has floating-point pixels (mode F)")
    return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0


def _load_json(text: str, field: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(422, "invalid_json", f"field {field!r} is not valid JSON ({err})"
                         ) from err


def _number(obj: Mapping[str, Any], key: str, field: str) -> float:
    if key not in obj:
        raise InputError(422, "invalid_intrinsics",
                         f"field {field!r} misses {key!r}; expected {{\"fx\", \"fy\", \"cx\", "
                         "\"cy\"}} in pixels of the image")
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(422, "invalid_intrinsics",
                         f"field {field!r}: {key!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise InputError(422, "invalid_intrinsics",
                         f"field {field!r}: {key!r} must be finite, got {value!r}")
    return float(value)


def _check_plausible(camera: Camera, field: str) -> Camera:
    """Refuse principal points outside the image and aspect ratios far from 1."""
    for message in implausible_intrinsics(camera).values():
        raise InputError(422, "invalid_intrinsics", f"field {field!r}: {message}")
    return camera


def parse_camera(width: int, height: int, intrinsics: str | None = None,
                 camera: str | None = None) -> Camera:
    """The query camera from the form's ``intrinsics`` JSON or COLMAP ``camera`` line.

    Args:
        width, height: the decoded image's size (after EXIF orientation).
        intrinsics: ``{"fx", "fy", "cx", "cy"}`` in pixels of that image (optional
            ``"width"``, ``"height"`` must then equal the image's).
        camera: a COLMAP camera line ``ID PINHOLE|SIMPLE_PINHOLE W H params...``.

    Raises:
        InputError: 422 ``missing_field`` (neither given), ``ambiguous_camera`` (both),
            ``invalid_json``, ``invalid_intrinsics`` or ``camera_size_mismatch``.
    """
    if intrinsics is None and camera is None:
        raise InputError(422, "missing_field", "send the field 'intrinsics' (JSON {\"fx\", "
                         "\"fy\", \"cx\", \"cy\"}) or 'camera' (a COLMAP camera line)")
    if intrinsics is not None and camera is not None:
        raise InputError(422, "ambiguous_camera",
                         "send either 'intrinsics' or 'camera', not both")
    if camera is not None:
        try:
            _, cam = parse_camera_line(camera, "field 'camera'")
        except ValueError as err:
            raise InputError(422, "invalid_intrinsics", str(err)) from err
        field = "camera"
    else:
        obj = _load_json(intrinsics, "intrinsics")
        if not isinstance(obj, dict):
            raise InputError(422, "invalid_intrinsics", "field 'intrinsics' must be a JSON "
                             f"object {{\"fx\", \"fy\", \"cx\", \"cy\"}}, got {type(obj).__name__}")
        fx, fy, cx, cy = (_number(obj, k, "intrinsics") for k in ("fx", "fy", "cx", "cy"))
        if fx <= 0 or fy <= 0:
            raise InputError(422, "invalid_intrinsics",
                             f"field 'intrinsics': focal lengths must be positive, got fx={fx:g}, "
                             f"fy={fy:g}")
        size = (int(_number(obj, "width", "intrinsics")) if "width" in obj else width,
                int(_number(obj, "height", "intrinsics")) if "height" in obj else height)
        cam = Camera.from_params(fx, fy, cx, cy, *size)
        field = "intrinsics"
    if (cam.width, cam.height) != (width, height):
        raise InputError(422, "camera_size_mismatch",
                         f"field {field!r} describes a {cam.width}x{cam.height} image but the "
                         f"image is {width}x{height} (after EXIF orientation)")
    return _check_plausible(cam, field)


def parse_prior(text: str) -> np.ndarray:
    """A pose prior: a JSON 4x4 world-to-camera matrix, or ``{"quaternion_wxyz": [4],
    "translation": [3]}`` (COLMAP convention). -> # [4, 4] float64

    Raises:
        InputError: 422 ``invalid_prior`` (wrong shape, not finite, not a rigid transform).
    """
    obj = _load_json(text, "prior_w2c")
    try:
        if isinstance(obj, dict):
            q = np.asarray(obj["quaternion_wxyz"], dtype=np.float64)
            t = np.asarray(obj["translation"], dtype=np.float64)
            if q.shape != (4,) or t.shape != (3,) or not np.isfinite(q).all():
                raise ValueError("quaternion_wxyz needs 4 and translation 3 finite numbers")
            w2c = np.eye(4)
            w2c[:3, :3] = quat_to_rotmat(q / np.linalg.norm(q))
            w2c[:3, 3] = t
        else:
            w2c = np.asarray(obj, dtype=np.float64)
        Camera.from_params(1.0, 1.0, 0.5, 0.5, 1, 1, w2c)  # shape, finiteness, rigidity
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(422, "invalid_prior", "field 'prior_w2c' must be a rigid 4x4 "
                         "world-to-camera matrix or {\"quaternion_wxyz\", \"translation\"} "
                         f"({err})") from err
    return w2c
